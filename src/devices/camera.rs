//! The camera: one trait, two backends. `gphoto2` (in `gphoto2.rs`) drives a real camera
//! through the gphoto2 command line; a dry run's camera (`capture::dry_run`) asks the
//! simulator's world in-process.
//!
//! A frame is two events: its exposure ends (the lights may change), then it is read
//! out. Keeping them apart lets the rig switch lights and move while the sensor reads.

use std::future::Future;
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
    /// The frame is not of the size the dataset's frames are (or its data does not fill it).
    #[error("camera gave a {width} × {height} frame of {values} values where {expected_width} × {expected_height} RGB was expected")]
    WrongSize { width: usize, height: usize, values: usize, expected_width: usize, expected_height: usize },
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

/// Checks that a frame is `width` × `height` RGB, data and all.
pub fn check_size(frame: &Frame, (width, height): (usize, usize)) -> Result<(), CameraError> {
    if (frame.width, frame.height) != (width, height) || frame.data.len() != width * height * 3 {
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
}
