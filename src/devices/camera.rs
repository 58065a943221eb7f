//! The camera: one trait, two backends. `gphoto2` (in `gphoto2.rs`) drives a real camera
//! through the gphoto2 command line; a dry run's camera (`capture::dry_run`) asks the
//! simulator's world in-process.
//!
//! A frame is two events: its exposure ends (the lights may change), then it is read
//! out. Keeping them apart lets the rig switch lights and move while the sensor reads.

use std::future::Future;
use std::time::Duration;

/// One frame: 16-bit sensor values, row-major, laid out as [`Layout`] says.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// The exposure the camera says it took.
    pub exposure_s: f64,
    pub data: Vec<u16>,
    pub layout: Layout,
}

impl Frame {
    /// A frame of RGB triples, as a dry run's camera and a PNG or TIFF download give.
    pub fn rgb(width: usize, height: usize, exposure_s: f64, data: Vec<u16>) -> Frame {
        Frame { width, height, exposure_s, data, layout: Layout::Rgb }
    }

    /// The RAW file's facts when the frame is a mosaic.
    pub fn mosaic(&self) -> Option<&Mosaic> {
        match &self.layout {
            Layout::Rgb => None,
            Layout::Mosaic(m) => Some(m),
        }
    }

    /// Values per pixel: 3 for RGB, 1 for a mosaic.
    pub fn values_per_pixel(&self) -> usize {
        match self.layout {
            Layout::Rgb => 3,
            Layout::Mosaic(_) => 1,
        }
    }
}

/// How a frame's values are laid out.
#[derive(Debug, Clone, PartialEq)]
pub enum Layout {
    /// Linear RGB triples, the black level of the config in them.
    Rgb,
    /// One value per photosite of a 2 × 2 colour filter array: a RAW file's sensor data.
    Mosaic(Box<Mosaic>),
}

/// What a RAW file says about its mosaic.
#[derive(Debug, Clone, PartialEq)]
pub struct Mosaic {
    /// The colour (0 red, 1 green, 2 blue) of the photosite at `(row, col)`:
    /// `cfa[2 * (row % 2) + col % 2]`.
    pub cfa: [u8; 4],
    /// The black level at each of the pattern's four positions, in DN.
    pub black: [f64; 4],
    /// The value at which a photosite is clipped.
    pub white: f64,
    /// The file's colour matrix, XYZ to camera, row-major (D65 where it has several).
    pub camera_from_xyz: Option<[f64; 9]>,
    pub iso: Option<u32>,
    pub f_number: Option<f64>,
    /// The file as the camera wrote it, for `keep_raw`.
    pub file: Option<RawFile>,
}

impl Mosaic {
    /// The black level of the photosite at `(row, col)`.
    pub fn black_at(&self, row: usize, col: usize) -> f64 {
        self.black[2 * (row % 2) + col % 2]
    }
}

/// A RAW file's bytes and its suffix (`dng`, `cr3`, …).
#[derive(Debug, Clone, PartialEq)]
pub struct RawFile {
    pub bytes: std::sync::Arc<Vec<u8>>,
    pub extension: String,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// The camera is busy with the last frame: try again.
    #[error("camera busy")]
    Busy,
    /// The camera took another exposure than the one asked for.
    #[error("camera took {got} s when {requested} s was asked for (check its mode dial: it must be in M)")]
    WrongExposure { requested: f64, got: f64 },
    /// The frame is not of the size the dataset's frames are (or its data does not fill it).
    #[error("camera gave a {width} × {height} frame of {values} values where {expected_width} × {expected_height} was expected")]
    WrongSize { width: usize, height: usize, values: usize, expected_width: usize, expected_height: usize },
    /// No frame within the capture timeout.
    #[error("no frame within {0:?}")]
    Timeout(Duration),
    /// The frame's RAW file could not be used (not RAW, truncated, an unsupported sensor).
    #[error("{0}")]
    Raw(#[from] super::raw::RawError),
    /// A setting that must hold for the whole capture changed from the first frame's
    /// (someone turned a dial: the samples would not be comparable).
    #[error("the camera's {setting} changed from {first} to {now} since the session's first frame; set it back to {first}")]
    SettingChanged { setting: &'static str, first: String, now: String },
    /// Anything else: the camera program failed, the frame could not be read.
    #[error("{0}")]
    Failed(String),
}

/// Relative tolerance on the exposure read back: shutter speeds are rounded in the
/// camera's own steps (1/250 for 1/256, 2.4 %), while its steps are a third of a stop
/// (26 %) apart.
pub const EXPOSURE_TOLERANCE: f64 = 0.03;

/// How far a RAW file's EXIF exposure time may be from the requested one, in stops: half
/// of a camera's smallest shutter step (1/3 EV), so that the nearest step passes and the
/// next one does not.
pub const EXIF_TOLERANCE_EV: f64 = 1.0 / 6.0;

/// A frame whose exposure has ended: the frame itself comes once the sensor is read out.
pub struct Readout(Reading);

enum Reading {
    Done(Frame),
    Pending(tokio::sync::oneshot::Receiver<Result<Frame, CameraError>>),
}

impl Readout {
    /// A frame already in hand.
    pub fn done(frame: Frame) -> Readout {
        Readout(Reading::Done(frame))
    }

    /// A frame that a readout under way will send.
    pub fn pending(rx: tokio::sync::oneshot::Receiver<Result<Frame, CameraError>>) -> Readout {
        Readout(Reading::Pending(rx))
    }

    /// Waits for the readout.
    pub async fn frame(self) -> Result<Frame, CameraError> {
        match self.0 {
            Reading::Done(frame) => Ok(frame),
            Reading::Pending(rx) => rx.await.unwrap_or_else(|_| Err(CameraError::Failed("the camera's readout stopped".into()))),
        }
    }
}

pub trait Camera: Send {
    /// Exposes one frame of `exposure_s` seconds and resolves once the exposure has
    /// ended: from then on the lights may change without touching the frame, which the
    /// [`Readout`] delivers. A backend that cannot tell when its exposure ends resolves
    /// only once it holds the frame. The next exposure waits for this one's readout.
    fn expose(&mut self, exposure_s: f64) -> impl Future<Output = Result<Readout, CameraError>> + Send;

    /// Takes one frame, readout included.
    fn capture(&mut self, exposure_s: f64) -> impl Future<Output = Result<Frame, CameraError>> + Send {
        async move { self.expose(exposure_s).await?.frame().await }
    }
}

/// Checks that a frame is `width` × `height`, data and all.
pub fn check_size(frame: &Frame, (width, height): (usize, usize)) -> Result<(), CameraError> {
    if (frame.width, frame.height) != (width, height) || frame.data.len() != width * height * frame.values_per_pixel() {
        return Err(CameraError::WrongSize {
            width: frame.width,
            height: frame.height,
            values: frame.data.len(),
            expected_width: width,
            expected_height: height,
        });
    }
    Ok(())
}

/// Checks a RAW file's EXIF exposure time against the requested one.
pub(crate) fn check_exif_exposure(requested: f64, exif: f64) -> Result<(), CameraError> {
    let stops = (exif / requested).log2().abs();
    // NaN (a zero or missing time) is off too.
    if stops.is_nan() || stops > EXIF_TOLERANCE_EV {
        return Err(CameraError::WrongExposure { requested, got: exif });
    }
    Ok(())
}

pub(crate) fn check_exposure(requested: f64, got: f64) -> Result<(), CameraError> {
    if (got - requested).abs() > EXPOSURE_TOLERANCE * requested {
        return Err(CameraError::WrongExposure { requested, got });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_exposure_off_by_more_than_the_tolerance_is_refused() {
        assert!(check_exposure(0.004, 0.0039).is_ok());
        assert!(matches!(check_exposure(0.004, 0.008), Err(CameraError::WrongExposure { .. })));
    }

    #[test]
    fn an_exif_exposure_a_third_of_a_stop_off_is_refused_and_the_nearest_step_passes() {
        // 1/250 s for 1/256 s is the camera's nearest step; 1/200 s is the next one.
        assert!(check_exif_exposure(1.0 / 256.0, 1.0 / 250.0).is_ok());
        assert!(check_exif_exposure(1.0 / 256.0, 1.0 / 200.0).is_err());
        assert!(check_exif_exposure(0.032, 0.064).is_err());
        assert!(check_exif_exposure(0.032, f64::NAN).is_err());
    }
}
