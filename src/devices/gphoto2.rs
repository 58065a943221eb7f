//! The `gphoto2` camera backend: a real camera through the gphoto2 command line. Every
//! frame sets the shutter, reads back the shutter speed the camera really took (cameras
//! silently keep another one when a mode dial or a lens refuses the request), captures
//! and downloads the frame: the camera's RAW file (decoded by `raw`, its EXIF exposure
//! time checked against the request, its ISO and aperture against the session's first
//! frame), or a 16-bit PNG or TIFF.
//!
//! One `gphoto2 --shell` session stays open for the whole capture, because opening the
//! camera's USB session costs about a second per run of the program. A gphoto2 without
//! a shell is run once per frame instead; a shell that stops answering is reopened at the
//! next frame.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::process::{Child, ChildStdin, ChildStdout};

use super::camera::{check_exif_exposure, check_exposure, Camera, CameraError, Frame, Readout};
use crate::rig::ImageFormat;

/// gphoto2's way of writing a shutter speed: `1/250` below a second, else seconds.
pub fn shutter_text(seconds: f64) -> String {
    let inverse = 1.0 / seconds;
    if seconds < 1.0 && (inverse - inverse.round()).abs() < 1e-6 * inverse {
        format!("1/{}", inverse.round())
    } else {
        format!("{seconds}")
    }
}

/// `1/250`, `0.5`, `2`, `30s` → seconds; `None` for anything that is not a positive,
/// finite time (`0/0` would otherwise pass every exposure check as NaN).
pub fn parse_shutter(text: &str) -> Option<f64> {
    let text = text.trim().trim_end_matches('s');
    let seconds = match text.split_once('/') {
        Some((a, b)) => a.trim().parse::<f64>().ok()? / b.trim().parse::<f64>().ok()?,
        None => text.parse().ok()?,
    };
    (seconds.is_finite() && seconds > 0.0).then_some(seconds)
}

/// The shutter speed in gphoto2's `--get-config shutterspeed` output.
fn current_shutter(program: &str, output: &str) -> Result<f64, CameraError> {
    output
        .lines()
        .find_map(|l| l.strip_prefix("Current:"))
        .and_then(parse_shutter)
        .ok_or_else(|| CameraError::Failed(format!("{program} did not report the shutter speed it used")))
}

/// gphoto2's error text as a camera error: `-110` (I/O in progress) means busy.
fn gphoto2_error(program: &str, text: &str) -> CameraError {
    if text.contains("-110") || text.contains("I/O in progress") || text.contains("busy") {
        CameraError::Busy
    } else {
        CameraError::Failed(format!("{program} failed: {}", text.trim()))
    }
}

/// The suffix gphoto2 is told to give a download: `%C` is its placeholder for the
/// camera's own (`cr3`, `nef`, …), which a RAW file keeps.
fn suffix(format: ImageFormat) -> &'static str {
    match format {
        ImageFormat::Raw => "%C",
        ImageFormat::Tiff => "tif",
        ImageFormat::Png => "png",
    }
}

/// The files a download to `pattern` (a name ending in `.%C` or a fixed suffix) may
/// have become.
fn downloads(pattern: &Path) -> Vec<PathBuf> {
    let Some(name) = pattern.file_name().and_then(|n| n.to_str()) else { return Vec::new() };
    let Some(stem) = name.strip_suffix("%C") else { return vec![pattern.to_path_buf()] };
    let dir = pattern.parent().unwrap_or(Path::new("."));
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(stem) && n.len() > stem.len()))
        .collect()
}

/// Removes what an earlier download to `pattern` left.
fn clear_downloads(pattern: &Path) {
    for file in downloads(pattern) {
        let _ = std::fs::remove_file(file);
    }
}

/// Reads a downloaded frame (taken at `used` s, for `requested` s) and removes the file.
async fn read_frame(pattern: &Path, format: ImageFormat, keep: bool, requested: f64, used: f64) -> Result<Frame, CameraError> {
    let mut files = downloads(pattern);
    // A camera set to RAW+JPEG downloads both: the RAW file first.
    files.sort_by_key(|f| (f.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("jpeg")), f.clone()));
    let Some(file) = files.into_iter().find(|f| f.is_file()) else {
        return Err(CameraError::Failed(format!("the camera downloaded no file to {}", pattern.display())));
    };
    let path = file.clone();
    let frame = tokio::task::spawn_blocking(move || -> Result<Frame, CameraError> {
        if format == ImageFormat::Raw {
            let bytes = std::fs::read(&path).map_err(|e| CameraError::Failed(format!("cannot read {}: {e}", path.display())))?;
            let mut frame = super::raw::decode(std::sync::Arc::new(bytes), &path)?;
            check_exif_exposure(requested, frame.exposure_s)?;
            if let (false, super::camera::Layout::Mosaic(m)) = (keep, &mut frame.layout) {
                m.file = None;
            }
            Ok(frame)
        } else {
            let image = image::open(&path).map_err(|e| CameraError::Failed(format!("cannot read {}: {e}", path.display())))?;
            let rgb = image.to_rgb16();
            Ok(Frame::rgb(rgb.width() as usize, rgb.height() as usize, used, rgb.into_raw()))
        }
    })
    .await
    .map_err(|e| CameraError::Failed(e.to_string()));
    let _ = std::fs::remove_file(&file);
    frame?
}

/// An open `gphoto2 --shell`: commands in, replies up to the next prompt out.
struct Shell {
    _child: Child,
    stdin: ChildStdin,
    stdout: ChildStdout,
    /// Output read past the last prompt.
    pending: Vec<u8>,
}

impl Shell {
    async fn open(program: &str, args: &[String], file: &Path, timeout: Duration) -> Result<Shell, CameraError> {
        let mut child = tokio::process::Command::new(program)
            .args(args)
            .args(["--shell", "--force-overwrite", "--filename"])
            .arg(file)
            // The prompt and error texts are matched: no translations.
            .env("LC_ALL", "C")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .map_err(|e| CameraError::Failed(format!("cannot run {program}: {e}")))?;
        let (Some(stdin), Some(stdout)) = (child.stdin.take(), child.stdout.take()) else {
            return Err(CameraError::Failed(format!("{program} --shell: no pipes")));
        };
        let mut shell = Shell { _child: child, stdin, stdout, pending: Vec::new() };
        shell.reply(program, timeout).await?;
        Ok(shell)
    }

    /// Everything up to the next prompt (`gphoto2: {…} …> `, with no newline after it).
    async fn reply(&mut self, program: &str, timeout: Duration) -> Result<String, CameraError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let text = String::from_utf8_lossy(&self.pending);
            let last_line = text.rfind('\n').map_or(0, |i| i + 1);
            if text.ends_with("> ") && text[last_line..].starts_with("gphoto2: {") {
                let reply = text[..last_line].to_string();
                self.pending.clear();
                return Ok(reply);
            }
            let mut chunk = [0u8; 4096];
            let n = tokio::time::timeout_at(deadline, self.stdout.read(&mut chunk))
                .await
                .map_err(|_| CameraError::Timeout(timeout))?
                .map_err(|e| CameraError::Failed(format!("{program} --shell: {e}")))?;
            if n == 0 {
                return Err(CameraError::Failed(format!("{program} --shell exited: {}", text.trim())));
            }
            self.pending.extend_from_slice(&chunk[..n]);
        }
    }

    /// Runs one command; its output without the echoed command, or gphoto2's error.
    async fn run(&mut self, program: &str, command: &str, timeout: Duration) -> Result<String, CameraError> {
        let io = |e: std::io::Error| CameraError::Failed(format!("{program} --shell: {e}"));
        self.stdin.write_all(format!("{command}\n").as_bytes()).await.map_err(io)?;
        self.stdin.flush().await.map_err(io)?;
        let reply = self.reply(program, timeout).await?;
        let output = reply.strip_prefix(command).map(|r| r.trim_start_matches('\n')).unwrap_or(&reply);
        match output.lines().find(|l| l.starts_with("*** Error")) {
            Some(error) => Err(gphoto2_error(program, error)),
            None => Ok(output.to_string()),
        }
    }
}

/// How frames are taken.
enum Mode {
    /// Through one shell; `None` until it is (re)opened.
    Shell(Option<Box<Shell>>),
    /// One run of gphoto2 per frame: its shell would not start.
    PerFrame,
}

/// A camera behind the gphoto2 command line.
pub struct Gphoto2Camera {
    program: String,
    args: Vec<String>,
    format: ImageFormat,
    /// Whether frames carry their RAW file's bytes on to the dataset (`keep_raw`).
    keep_raw: bool,
    /// The session's first RAW frame's ISO and aperture, which every later one must keep.
    first_settings: Option<(Option<u32>, Option<f64>)>,
    dir: PathBuf,
    timeout: Duration,
    frames: u64,
    mode: Mode,
    /// Whether a shell ever opened: then one that fails is a fault to retry, not a
    /// gphoto2 without a shell.
    shell_opened: bool,
}

impl Gphoto2Camera {
    /// `command` is the program and any fixed arguments, split on whitespace
    /// (`gphoto2 --port usb:001,004`). Frames are downloaded into `dir`.
    pub fn new(command: &str, format: ImageFormat, dir: PathBuf, timeout: Duration) -> Gphoto2Camera {
        let mut words = command.split_whitespace().map(str::to_string);
        let program = words.next().unwrap_or_else(|| "gphoto2".into());
        Gphoto2Camera {
            program,
            args: words.collect(),
            format,
            keep_raw: false,
            first_settings: None,
            dir,
            timeout,
            frames: 0,
            mode: Mode::Shell(None),
            shell_opened: false,
        }
    }

    /// Hands each RAW frame's file on with it, for the dataset's `raw/`.
    pub fn keep_raw(mut self, keep: bool) -> Gphoto2Camera {
        self.keep_raw = keep;
        self
    }

    /// Where the shell downloads its frames (one name for the session, overwritten).
    fn shell_file(&self) -> PathBuf {
        self.dir.join(format!("reflectrig-gphoto2-{}.{}", std::process::id(), suffix(self.format)))
    }

    /// Refuses a RAW frame whose ISO or aperture is not the session's first frame's.
    fn check_settings(&mut self, frame: &Frame) -> Result<(), CameraError> {
        let Some(m) = frame.mosaic() else { return Ok(()) };
        let now = (m.iso, m.f_number);
        let first = *self.first_settings.get_or_insert(now);
        let text = |v: Option<String>| v.unwrap_or_else(|| "unknown".into());
        if first.0 != now.0 {
            return Err(CameraError::SettingChanged { setting: "ISO", first: text(first.0.map(|v| v.to_string())), now: text(now.0.map(|v| v.to_string())) });
        }
        if first.1.map(f64::to_bits) != now.1.map(f64::to_bits) {
            let f = |v: Option<f64>| text(v.map(|v| format!("f/{v}")));
            return Err(CameraError::SettingChanged { setting: "aperture", first: f(first.1), now: f(now.1) });
        }
        Ok(())
    }

    async fn through_shell(&mut self, exposure_s: f64) -> Result<Option<Frame>, CameraError> {
        let file = self.shell_file();
        let Mode::Shell(slot) = &mut self.mode else { return Ok(None) };
        if slot.is_none() {
            match Shell::open(&self.program, &self.args, &file, self.timeout).await {
                Ok(shell) => {
                    tracing::info!("{}: one --shell session for the capture", self.program);
                    self.shell_opened = true;
                    *slot = Some(Box::new(shell));
                }
                Err(e) if !self.shell_opened => {
                    tracing::warn!("{} --shell would not start ({e}); running {} once per frame", self.program, self.program);
                    self.mode = Mode::PerFrame;
                    return Ok(None);
                }
                Err(e) => return Err(e),
            }
        }
        let Some(shell) = slot.as_mut() else { return Ok(None) };
        let program = self.program.clone();
        clear_downloads(&file);
        let result = async {
            shell.run(&program, &format!("set-config shutterspeed={}", shutter_text(exposure_s)), self.timeout).await?;
            let used = current_shutter(&program, &shell.run(&program, "get-config shutterspeed", self.timeout).await?)?;
            shell.run(&program, "capture-image-and-download", self.timeout).await?;
            Ok(used)
        }
        .await;
        let used = match result {
            Ok(used) => used,
            Err(e) => {
                // A shell that timed out or exited is in an unknown state: a new one next time.
                if !matches!(e, CameraError::Busy) {
                    *slot = None;
                }
                return Err(e);
            }
        };
        check_exposure(exposure_s, used)?;
        read_frame(&file, self.format, self.keep_raw, exposure_s, used).await.map(Some)
    }

    async fn per_frame(&mut self, exposure_s: f64) -> Result<Frame, CameraError> {
        self.frames += 1;
        let file = self.dir.join(format!("gphoto2-frame-{}-{}.{}", std::process::id(), self.frames % 2, suffix(self.format)));
        clear_downloads(&file);
        let run = tokio::process::Command::new(&self.program)
            .args(&self.args)
            .arg("--set-config-value")
            .arg(format!("shutterspeed={}", shutter_text(exposure_s)))
            .args(["--get-config", "shutterspeed", "--capture-image-and-download", "--force-overwrite", "--filename"])
            .arg(&file)
            .env("LC_ALL", "C")
            .kill_on_drop(true)
            .output();
        let out = tokio::time::timeout(self.timeout, run)
            .await
            .map_err(|_| CameraError::Timeout(self.timeout))?
            .map_err(|e| CameraError::Failed(format!("cannot run {}: {e}", self.program)))?;
        if !out.status.success() {
            return Err(gphoto2_error(&self.program, &String::from_utf8_lossy(&out.stderr)));
        }
        let used = current_shutter(&self.program, &String::from_utf8_lossy(&out.stdout))?;
        check_exposure(exposure_s, used)?;
        read_frame(&file, self.format, self.keep_raw, exposure_s, used).await
    }
}

impl Camera for Gphoto2Camera {
    /// gphoto2 returns when the frame is downloaded; when its exposure ended is unknown.
    async fn expose(&mut self, exposure_s: f64) -> Result<Readout, CameraError> {
        let frame = match self.through_shell(exposure_s).await? {
            Some(frame) => frame,
            None => self.per_frame(exposure_s).await?,
        };
        self.check_settings(&frame)?;
        Ok(Readout::done(frame))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shutter_speeds_read_and_write_as_gphoto2_does() {
        assert_eq!(shutter_text(0.004), "1/250");
        assert_eq!(shutter_text(0.0005), "1/2000");
        assert_eq!(shutter_text(0.3), "0.3");
        assert_eq!(shutter_text(2.0), "2");
        assert_eq!(parse_shutter("1/250"), Some(0.004));
        assert_eq!(parse_shutter(" 30s"), Some(30.0));
        assert_eq!(parse_shutter("fast"), None);
    }

    #[test]
    fn gphoto2_errors_read_as_busy_or_failed() {
        assert_eq!(gphoto2_error("gphoto2", "*** Error (-110: 'I/O in progress') ***"), CameraError::Busy);
        assert!(matches!(gphoto2_error("gphoto2", "*** Error (-1: 'Unspecified error') ***"), CameraError::Failed(m) if m.contains("Unspecified")));
    }
}
