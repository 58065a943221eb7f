//! The camera as a device on a Unix socket, for `reflectrig-sim gphoto2`: the controller's
//! gphoto2 backend runs a program, that program talks to the running world here.
//!
//! One request a line, one reply a line:
//! `SET shutterspeed <seconds>` → `OK <seconds in force>`; `GET shutterspeed` →
//! `OK <seconds>`; `CAPTURE <png|tiff> <path>` → `OK <seconds used>` once the 16-bit
//! frame (black level in, linear, RGB: what a camera that converts its RAW files gives)
//! is written to `path`; `CAPTURE dng <path>` writes the RAW file instead, a Bayer mosaic
//! with its levels, colour matrix and EXIF; any failure → `ERR <reason>`.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crate::sensor::Frame;
use crate::world::World;

/// Writes a frame as a 16-bit RGB PNG or TIFF, by `format`.
pub fn write_frame(frame: &Frame, format: &str, path: &Path) -> Result<(), String> {
    let image = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_raw(frame.width as u32, frame.height as u32, frame.data.clone())
        .ok_or("frame size does not match its data")?;
    let format = match format {
        "png" => image::ImageFormat::Png,
        "tiff" => image::ImageFormat::Tiff,
        other => return Err(format!("unknown image format {other:?}: png or tiff")),
    };
    reflectrig_core::image_io::save_image(path, &image, format).map_err(|e| e.to_string())
}

/// Takes a mosaic frame and writes it as a DNG whose EXIF says what the camera took (or,
/// at a fault's captures, something else); the shutter used.
fn capture_dng(world: &World, path: &Path) -> Result<f64, String> {
    let (frame, number) = world.capture_mosaic_at_shutter().map_err(|e| e.to_string())?;
    let config = &world.config;
    let faults = &config.faults;
    let exif_s = if faults.exif_exposure_wrong_at_capture.contains(&number) { 2.0 * frame.exposure_s } else { frame.exposure_s };
    let meta = crate::dng::RawMeta {
        black_level: config.black_level,
        white_level: config.saturation_level,
        exposure_s: exif_s,
        iso: if faults.iso_changed_at_capture.contains(&number) { 200 } else { 100 },
        f_number: 8.0,
    };
    let bytes = crate::dng::encode(&frame, &meta)?;
    std::fs::write(path, bytes).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    Ok(frame.exposure_s)
}

fn handle(world: &World, line: &str) -> String {
    let words: Vec<&str> = line.split_whitespace().collect();
    match words.as_slice() {
        ["SET", "shutterspeed", v] => match v.parse::<f64>() {
            Ok(t) => match world.set_shutter(t) {
                Ok(used) => format!("OK {used}"),
                Err(e) => format!("ERR {e}"),
            },
            Err(_) => format!("ERR not a number of seconds: {v}"),
        },
        ["GET", "shutterspeed"] => format!("OK {}", world.shutter()),
        ["CAPTURE", "dng", path] => match capture_dng(world, Path::new(path)) {
            Ok(used) => format!("OK {used}"),
            Err(e) => format!("ERR {e}"),
        },
        ["CAPTURE", format, path] => match world.capture_at_shutter() {
            Ok(frame) => match write_frame(&frame, format, Path::new(path)) {
                Ok(()) => format!("OK {}", frame.exposure_s),
                Err(e) => format!("ERR {e}"),
            },
            Err(e) => format!("ERR {e}"),
        },
        _ => format!("ERR unknown request: {line}"),
    }
}

/// The socket's server thread.
pub struct CameraSocket {
    pub path: PathBuf,
    thread: Option<JoinHandle<()>>,
}

impl CameraSocket {
    pub fn spawn(world: Arc<World>, path: PathBuf, stop: Arc<AtomicBool>) -> std::io::Result<CameraSocket> {
        let _ = std::fs::remove_file(&path);
        let listener = UnixListener::bind(&path)?;
        listener.set_nonblocking(true)?;
        let thread = std::thread::Builder::new().name("sim-camera".into()).spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((stream, _)) => {
                        let world = world.clone();
                        let _ = std::thread::Builder::new().name("sim-camera-client".into()).spawn(move || serve_client(&world, stream));
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
        })?;
        Ok(CameraSocket { path, thread: Some(thread) })
    }

    pub fn join(&mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.path);
    }
}

fn serve_client(world: &World, stream: UnixStream) {
    let _ = stream.set_nonblocking(false);
    let Ok(mut writer) = stream.try_clone() else { return };
    for line in BufReader::new(stream).lines() {
        let Ok(line) = line else { return };
        let reply = handle(world, line.trim());
        if writeln!(writer, "{reply}").is_err() {
            return;
        }
    }
}

/// A client of the camera socket: one request, one reply.
pub struct CameraClient {
    reader: BufReader<UnixStream>,
    writer: UnixStream,
}

impl CameraClient {
    pub fn connect(path: &Path) -> std::io::Result<CameraClient> {
        let stream = UnixStream::connect(path)?;
        Ok(CameraClient { writer: stream.try_clone()?, reader: BufReader::new(stream) })
    }

    /// Sends one request; `Ok(value)` for `OK value`, `Err(reason)` for `ERR reason`.
    pub fn request(&mut self, line: &str) -> Result<String, String> {
        writeln!(self.writer, "{line}").map_err(|e| format!("camera socket: {e}"))?;
        let mut reply = String::new();
        self.reader.read_line(&mut reply).map_err(|e| format!("camera socket: {e}"))?;
        let reply = reply.trim_end();
        if let Some(v) = reply.strip_prefix("OK") {
            Ok(v.trim().to_string())
        } else if let Some(e) = reply.strip_prefix("ERR ") {
            Err(e.to_string())
        } else {
            Err(format!("camera socket closed or answered {reply:?}"))
        }
    }
}
