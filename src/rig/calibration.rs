//! A light calibration file (`reflectrig calibrate` writes it, `[rig] calibration` names
//! it): each light's measured place on the brace, its irradiance relative to the brace's
//! mean and its colour, and the turntable's angle offset. Written as TOML a person can
//! read and correct by hand.
//!
//! The turntable offset and the lights' common azimuth cannot be told apart (turning
//! every light and the table's zero together changes no sample), so the offset is the
//! lights' mean azimuth error (weighted by how well each azimuth is seen, cos elevation)
//! and each light's azimuth is given without it: a light's world azimuth is
//! `azimuth_deg + turntable_offset_deg`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The largest calibration file read.
const MAX_BYTES: u64 = 1 << 20;

/// One light's calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightCalibration {
    pub index: u32,
    /// World azimuth without the turntable offset, degrees.
    pub azimuth_deg: f64,
    /// Elevation above the table, degrees.
    pub elevation_deg: f64,
    /// Irradiance relative to the brace's mean (1 = the config's `brace.irradiance`);
    /// absent when no grey target was measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub irradiance: Option<f64>,
    /// Each channel's irradiance relative to the light's own mean (R, G, B).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub colour: Option<[f64; 3]>,
    /// The light's fit: RMS angle between its samples' measured directions and the fitted
    /// one, and the samples it used.
    #[serde(default)]
    pub residual_deg: f64,
    #[serde(default)]
    pub samples: u32,
}

/// A calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// What it was measured from (the dataset), for people.
    #[serde(default)]
    pub measured_from: String,
    pub turntable_offset_deg: f64,
    pub light: Vec<LightCalibration>,
}

/// Why a calibration file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// The file cannot be read.
    #[error("cannot read the calibration {}: {message}", path.display())]
    Read { path: PathBuf, message: String },
    /// The file is not a calibration, or a value in it is out of range.
    #[error("{}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
}

impl Calibration {
    /// Reads and checks the calibration at `path` for a brace of `lights` lights.
    pub fn load(path: &Path, lights: u32) -> Result<Calibration, CalibrationError> {
        use reflectrig_core::text::read_bounded;
        let text = read_bounded(path, MAX_BYTES).map_err(|e| CalibrationError::Read { path: path.to_path_buf(), message: e.to_string() })?;
        let invalid = |message: String| CalibrationError::Invalid { path: path.to_path_buf(), message };
        let calibration: Calibration = toml::from_str(&text).map_err(|e| invalid(e.message().to_string()))?;
        calibration.check(lights).map_err(invalid)?;
        Ok(calibration)
    }

    fn check(&self, lights: u32) -> Result<(), String> {
        if !(self.turntable_offset_deg.is_finite() && self.turntable_offset_deg.abs() <= 180.0) {
            return Err(format!("turntable_offset_deg {}: an angle within ±180°", self.turntable_offset_deg));
        }
        let mut seen = vec![false; lights as usize];
        for (n, l) in self.light.iter().enumerate() {
            let at = format!("light[{n}] (index {})", l.index);
            if l.index >= lights || std::mem::replace(&mut seen[l.index as usize], true) {
                return Err(format!("{at}: each index below {lights} at most once"));
            }
            if !((-360.0..=360.0).contains(&l.azimuth_deg) && l.elevation_deg.is_finite() && l.elevation_deg > 0.0 && l.elevation_deg <= 90.0) {
                return Err(format!("{at}: azimuth {}°, elevation {}° (an azimuth within ±360°, an elevation in (0, 90])", l.azimuth_deg, l.elevation_deg));
            }
            if let Some(e) = l.irradiance {
                if !(e.is_finite() && e > 0.0 && e < 100.0) {
                    return Err(format!("{at}: relative irradiance {e}"));
                }
            }
            if let Some(c) = l.colour {
                if c.iter().any(|v| !(v.is_finite() && *v > 0.0 && *v < 100.0)) {
                    return Err(format!("{at}: colour {c:?}"));
                }
            }
        }
        Ok(())
    }

    /// The file's text: a comment saying what it is, then the values.
    pub fn to_toml(&self) -> String {
        let body = toml::to_string(self).unwrap_or_default();
        format!(
            "# reflectrig light calibration: name it in a rig config as [rig] calibration = \"FILE\".\n\
             # A light's world azimuth is azimuth_deg + turntable_offset_deg; irradiance is relative\n\
             # to the brace's mean, colour to the light's own mean.\n{body}"
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_calibration_reads_back_as_it_was_written() {
        let calibration = Calibration {
            measured_from: "/data/cal".into(),
            turntable_offset_deg: -0.25,
            light: vec![LightCalibration {
                index: 3,
                azimuth_deg: 0.5,
                elevation_deg: 15.75,
                irradiance: Some(1.01),
                colour: Some([1.0, 0.99, 1.01]),
                residual_deg: 0.05,
                samples: 30,
            }],
        };
        let back: Calibration = toml::from_str(&calibration.to_toml()).unwrap();
        assert_eq!(back, calibration);
        assert!(back.check(40).is_ok());
        assert!(back.check(3).unwrap_err().contains("below 3"));
    }
}
