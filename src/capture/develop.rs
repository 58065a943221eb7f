//! From a RAW file's camera colours to the scene's linear RGB: the colour matrix and a
//! white balance fixed for the rig, never the camera's per-shot auto white balance.
//!
//! With `M` the camera's response to linear RGB (the file's XYZ-to-camera matrix times
//! XYZ-from-sRGB) and `n = M·(1, 1, 1)` its response to white, the rows of `M` divided by
//! `n` give a camera that sees white as equal values; white balance multipliers `w` make
//! the raw values so, and `rgb = (diag(1/n)·M)⁻¹ · diag(w) · camera`. The default
//! `w = 1/n` reduces this to `M⁻¹`: white light of the matrix's illuminant comes back white,
//! at the camera's own scale, so `[camera] gain` keeps its meaning.

use nalgebra::{Matrix3, Vector3};
use reflectrig_core::colour;

use super::demosaic::Demosaic;

/// How RAW frames become RGB: `[camera] demosaic`, `color_matrix`, `white_balance`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Develop {
    pub demosaic: Demosaic,
    /// XYZ to camera, row-major, instead of the file's own.
    pub color_matrix: Option<[f64; 9]>,
    /// Multipliers of the camera's red, green and blue values, instead of those that
    /// make the matrix's white equal.
    pub white_balance: Option<[f64; 3]>,
}

impl Default for Develop {
    fn default() -> Self {
        Develop { demosaic: Demosaic::Malvar, color_matrix: None, white_balance: None }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DevelopError {
    /// Neither the RAW file nor the config gives a colour matrix.
    #[error("the RAW files carry no colour matrix: give one as [camera] color_matrix (XYZ to camera, 9 numbers, as in the camera's DNG)")]
    NoMatrix,
    /// The matrix cannot be inverted without amplifying noise beyond use.
    #[error("the colour matrix {0:?} is singular or too ill-conditioned to invert; check [camera] color_matrix")]
    Singular([f64; 9]),
    /// The matrix says the camera does not respond to white in some channel.
    #[error("the colour matrix {0:?} gives a camera channel no response to white; check [camera] color_matrix")]
    NoWhite([f64; 9]),
}

impl Develop {
    /// The matrix from camera values to linear RGB for RAW files whose own colour matrix
    /// is `file_matrix` (the config's wins).
    pub fn rgb_from_camera(&self, file_matrix: Option<[f64; 9]>) -> Result<Matrix3<f64>, DevelopError> {
        let values = self.color_matrix.or(file_matrix).ok_or(DevelopError::NoMatrix)?;
        let camera_from_rgb = colour::from_rows(&values) * colour::xyz_from_linear_srgb();
        let white = camera_from_rgb * Vector3::new(1.0, 1.0, 1.0);
        if !white.iter().all(|&v| v.is_finite() && v > 0.0) {
            return Err(DevelopError::NoWhite(values));
        }
        let balanced = Matrix3::from_diagonal(&white.map(|v| 1.0 / v)) * camera_from_rgb;
        let rgb_from_balanced = colour::inverse(&balanced).ok_or(DevelopError::Singular(values))?;
        let multipliers = self.white_balance.map_or_else(|| white.map(|v| 1.0 / v), Vector3::from);
        Ok(rgb_from_balanced * Matrix3::from_diagonal(&multipliers))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_white_balance_inverts_the_cameras_response_exactly() {
        let camera_from_rgb = colour::from_rows(&[0.45, 0.08, 0.02, 0.10, 0.80, 0.10, 0.02, 0.13, 0.55]);
        let camera_from_xyz = camera_from_rgb * colour::inverse(&colour::xyz_from_linear_srgb()).unwrap();
        let a = Develop::default().rgb_from_camera(Some(colour::rows(&camera_from_xyz))).unwrap();
        let rgb = Vector3::new(0.3, 0.6, 0.2);
        assert!((a * (camera_from_rgb * rgb) - rgb).abs().max() < 1e-12);
    }

    #[test]
    fn a_configured_white_balance_scales_the_camera_channels_before_the_matrix() {
        let m = Some(colour::rows(&colour::inverse(&colour::xyz_from_linear_srgb()).unwrap()));
        // An identity camera: white is equal already, so multipliers show through.
        let develop = Develop { white_balance: Some([2.0, 1.0, 0.5]), ..Develop::default() };
        let a = develop.rgb_from_camera(m).unwrap();
        assert!((a * Vector3::new(1.0, 1.0, 1.0) - Vector3::new(2.0, 1.0, 0.5)).abs().max() < 1e-9);
    }

    #[test]
    fn no_matrix_a_singular_one_or_a_blind_channel_is_refused() {
        assert_eq!(Develop::default().rgb_from_camera(None), Err(DevelopError::NoMatrix));
        let singular = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0];
        assert!(matches!(Develop::default().rgb_from_camera(Some(singular)), Err(DevelopError::Singular(_))));
        let blind = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        assert!(matches!(Develop::default().rgb_from_camera(Some(blind)), Err(DevelopError::NoWhite(_))));
    }
}
