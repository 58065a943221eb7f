//! Colour spaces: the scene's linear RGB (sRGB primaries, D65 white) and CIE XYZ, as a
//! RAW file's colour matrix relates them to a camera's own channels.
//!
//! A DNG's `ColorMatrix` maps XYZ to camera values (`camera_from_xyz`); the simulated
//! camera writes one, and the controller inverts it. Both use the matrices here, so that
//! a simulated capture's colours come back exactly.

use nalgebra::Matrix3;

/// Linear sRGB (D65) to CIE XYZ, by IEC 61966-2-1's primaries.
pub fn xyz_from_linear_srgb() -> Matrix3<f64> {
    Matrix3::new(
        0.412_456_4,
        0.357_576_1,
        0.180_437_5, //
        0.212_672_9,
        0.715_152_2,
        0.072_175_0, //
        0.019_333_9,
        0.119_192_0,
        0.950_304_1,
    )
}

/// A row-major 3 × 3 matrix, as a RAW file or a config lists one.
pub fn from_rows(values: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::from_row_slice(values)
}

/// The row-major values of a 3 × 3 matrix.
pub fn rows(m: &Matrix3<f64>) -> [f64; 9] {
    let mut v = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            v[3 * r + c] = m[(r, c)];
        }
    }
    v
}

/// The largest condition number (in the 1-norm estimate) a colour matrix may have before
/// its inverse amplifies noise beyond use: real cameras' are under 10.
pub const MAX_CONDITION: f64 = 1e4;

/// `m`'s inverse when `m` is well enough conditioned to invert (see [`MAX_CONDITION`]).
pub fn inverse(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let inv = m.try_inverse()?;
    let norm1 = |a: &Matrix3<f64>| (0..3).map(|c| (0..3).map(|r| a[(r, c)].abs()).sum::<f64>()).fold(0.0, f64::max);
    let condition = norm1(m) * norm1(&inv);
    (condition.is_finite() && condition < MAX_CONDITION).then_some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn d65_white_is_xyz_with_unit_luminance() {
        let white = xyz_from_linear_srgb() * nalgebra::Vector3::new(1.0, 1.0, 1.0);
        assert!((white.y - 1.0).abs() < 1e-6);
        assert!((white.x - 0.950_47).abs() < 1e-4 && (white.z - 1.088_83).abs() < 1e-4);
    }

    #[test]
    fn a_singular_or_ill_conditioned_matrix_has_no_inverse() {
        assert!(inverse(&from_rows(&[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0])).is_none());
        assert!(inverse(&from_rows(&[1.0, 0.0, 0.0, 0.0, 1e-9, 0.0, 0.0, 0.0, 1.0])).is_none());
        let m = from_rows(&[0.8, 0.15, 0.05, 0.1, 0.8, 0.1, 0.03, 0.17, 0.8]);
        let back = inverse(&m).unwrap() * m;
        assert!((back - Matrix3::identity()).abs().max() < 1e-12);
    }
}
