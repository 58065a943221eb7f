//! The camera: one trait, two backends. `simulated` asks the simulator's world in-process;
//! `gphoto2` runs the gphoto2 command line for every frame and reads back the shutter
//! speed the camera really used, because cameras silently keep another one when a mode
//! dial or a lens refuses the request.

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// One raw frame: linear 16-bit sensor values, RGB interleaved, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// The exposure the camera says it took.
    pub exposure_s: f64,
    pub data: Vec<u16>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// The camera is busy with the last frame: try again.
    #[error("camera busy")]
    Busy,
    /// The camera took another exposure than the one asked for.
    #[error("camera took {got} s when {requested} s was asked for (check its mode dial: it must be in M)")]
    WrongExposure { requested: f64, got: f64 },
    /// No frame within the capture timeout.
    #[error("no frame within {0:?}")]
    Timeout(Duration),
    /// Anything else: the camera program failed, the frame could not be read.
    #[error("{0}")]
    Failed(String),
}

/// Relative tolerance on the exposure read back: shutter speeds are rounded in the
/// camera's own steps (1/250 for 1/256, 2.4 %), while its steps are a third of a stop
/// (26 %) apart.
pub const EXPOSURE_TOLERANCE: f64 = 0.03;

pub trait Camera: Send {
    /// Takes one frame of `exposure_s` seconds.
    fn capture(&mut self, exposure_s: f64) -> impl Future<Output = Result<Frame, CameraError>> + Send;
}

fn check_exposure(requested: f64, frame: Frame) -> Result<Frame, CameraError> {
    if (frame.exposure_s - requested).abs() > EXPOSURE_TOLERANCE * requested {
        return Err(CameraError::WrongExposure { requested, got: frame.exposure_s });
    }
    Ok(frame)
}

/// The simulator's camera, in-process. Captures block, so they run off the runtime.
pub struct SimulatedCamera {
    world: Arc<reflectrig_sim::world::World>,
}

impl SimulatedCamera {
    pub fn new(world: Arc<reflectrig_sim::world::World>) -> SimulatedCamera {
        SimulatedCamera { world }
    }
}

impl Camera for SimulatedCamera {
    async fn capture(&mut self, exposure_s: f64) -> Result<Frame, CameraError> {
        let world = self.world.clone();
        let frame = tokio::task::spawn_blocking(move || world.capture(exposure_s))
            .await
            .map_err(|e| CameraError::Failed(format!("camera task failed: {e}")))?
            .map_err(|e| match e {
                reflectrig_sim::world::CameraError::Busy => CameraError::Busy,
                other => CameraError::Failed(other.to_string()),
            })?;
        check_exposure(exposure_s, Frame { width: frame.width, height: frame.height, exposure_s: frame.exposure_s, data: frame.data })
    }
}

/// gphoto2's way of writing a shutter speed: `1/250` below a second, else seconds.
pub fn shutter_text(seconds: f64) -> String {
    let inverse = 1.0 / seconds;
    if seconds < 1.0 && (inverse - inverse.round()).abs() < 1e-6 * inverse {
        format!("1/{}", inverse.round())
    } else {
        format!("{seconds}")
    }
}

/// `1/250`, `0.5`, `2`, `30s` → seconds.
pub fn parse_shutter(text: &str) -> Option<f64> {
    let text = text.trim().trim_end_matches('s');
    match text.split_once('/') {
        Some((a, b)) => Some(a.trim().parse::<f64>().ok()? / b.trim().parse::<f64>().ok()?),
        None => text.parse().ok(),
    }
}

/// A camera behind the gphoto2 command line. Each frame is one run of the program:
/// set the shutter, read it back, capture and download a 16-bit PNG or TIFF.
pub struct Gphoto2Camera {
    program: String,
    args: Vec<String>,
    dir: PathBuf,
    timeout: Duration,
    frames: u64,
}

impl Gphoto2Camera {
    /// `command` is the program and any fixed arguments, split on whitespace
    /// (`gphoto2 --port usb:001,004`). Frames are downloaded into `dir`.
    pub fn new(command: &str, dir: PathBuf, timeout: Duration) -> Gphoto2Camera {
        let mut words = command.split_whitespace().map(str::to_string);
        let program = words.next().unwrap_or_else(|| "gphoto2".into());
        Gphoto2Camera { program, args: words.collect(), dir, timeout, frames: 0 }
    }
}

impl Camera for Gphoto2Camera {
    async fn capture(&mut self, exposure_s: f64) -> Result<Frame, CameraError> {
        self.frames += 1;
        let file = self.dir.join(format!("gphoto2-frame-{}.png", self.frames % 2));
        let _ = std::fs::remove_file(&file);
        let run = tokio::process::Command::new(&self.program)
            .args(&self.args)
            .arg("--set-config-value")
            .arg(format!("shutterspeed={}", shutter_text(exposure_s)))
            .args(["--get-config", "shutterspeed", "--capture-image-and-download", "--force-overwrite", "--filename"])
            .arg(&file)
            .kill_on_drop(true)
            .output();
        let out = tokio::time::timeout(self.timeout, run)
            .await
            .map_err(|_| CameraError::Timeout(self.timeout))?
            .map_err(|e| CameraError::Failed(format!("cannot run {}: {e}", self.program)))?;
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        if !out.status.success() {
            if stderr.contains("-110") || stderr.contains("I/O in progress") || stderr.contains("busy") {
                return Err(CameraError::Busy);
            }
            return Err(CameraError::Failed(format!("{} failed: {}", self.program, stderr.trim())));
        }
        let used = stdout
            .lines()
            .find_map(|l| l.strip_prefix("Current:"))
            .and_then(parse_shutter)
            .ok_or_else(|| CameraError::Failed(format!("{} did not report the shutter speed it used", self.program)))?;
        let path = file.clone();
        let image = tokio::task::spawn_blocking(move || image::open(&path))
            .await
            .map_err(|e| CameraError::Failed(e.to_string()))?
            .map_err(|e| CameraError::Failed(format!("cannot read {}: {e}", file.display())))?;
        let _ = std::fs::remove_file(&file);
        let rgb = image.to_rgb16();
        let frame = Frame { width: rgb.width() as usize, height: rgb.height() as usize, exposure_s: used, data: rgb.into_raw() };
        check_exposure(exposure_s, frame)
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
    fn an_exposure_off_by_more_than_the_tolerance_is_refused() {
        let frame = |t| Frame { width: 1, height: 1, exposure_s: t, data: vec![0; 3] };
        assert!(check_exposure(0.004, frame(0.0039)).is_ok());
        assert!(matches!(check_exposure(0.004, frame(0.008)), Err(CameraError::WrongExposure { .. })));
    }
}
