//! The paraboloid map of Heidrich and Seidel: the upper hemisphere onto the unit disk by
//! (u, v) = (x, y) / (1 + z). The zenith goes to the centre, the horizon to the unit circle.
//! It is smooth and nearly area-preserving over the hemisphere, which is why the multilevel
//! B-splines are fitted on it.

/// Disk coordinates of a direction. Defined for every direction but the nadir; the lower
/// hemisphere lands outside the unit disk.
pub fn to_disk(d: [f64; 3]) -> [f64; 2] {
    let s = 1.0 + d[2];
    [d[0] / s, d[1] / s]
}

/// The direction at disk coordinates `(u, v)`; inside the unit disk it is in the upper
/// hemisphere, on the unit circle it is on the horizon.
pub fn from_disk(uv: [f64; 2]) -> [f64; 3] {
    let r2 = uv[0] * uv[0] + uv[1] * uv[1];
    let s = 1.0 + r2;
    [2.0 * uv[0] / s, 2.0 * uv[1] / s, (1.0 - r2) / s]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sphere::{direction_from_theta_phi, dot};
    use std::f64::consts::{FRAC_PI_2, TAU};

    fn hemisphere() -> impl Iterator<Item = [f64; 3]> {
        // Pole and horizon included: theta from 0 to π/2 inclusive.
        (0..=90).flat_map(|t| (0..73).map(move |p| direction_from_theta_phi(t as f64 / 90.0 * FRAC_PI_2, p as f64 / 73.0 * TAU)))
    }

    #[test]
    fn disk_then_direction_is_identity_over_the_hemisphere() {
        for d in hemisphere() {
            let e = from_disk(to_disk(d));
            for k in 0..3 {
                assert!((d[k] - e[k]).abs() < 1e-12, "{d:?} -> {e:?}");
            }
        }
    }

    #[test]
    fn direction_then_disk_is_identity_over_the_disk() {
        for i in 0..=40 {
            for j in 0..=40 {
                let uv = [i as f64 / 20.0 - 1.0, j as f64 / 20.0 - 1.0];
                if uv[0] * uv[0] + uv[1] * uv[1] > 1.0 {
                    continue;
                }
                let back = to_disk(from_disk(uv));
                assert!((back[0] - uv[0]).abs() < 1e-12 && (back[1] - uv[1]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn the_hemisphere_fills_the_unit_disk() {
        assert_eq!(to_disk([0.0, 0.0, 1.0]), [0.0, 0.0]);
        let h = to_disk([0.6, 0.8, 0.0]);
        assert!((h[0] * h[0] + h[1] * h[1] - 1.0).abs() < 1e-15);
        for d in hemisphere() {
            let uv = to_disk(d);
            assert!(uv[0] * uv[0] + uv[1] * uv[1] <= 1.0 + 1e-12);
            assert!((dot(d, d) - 1.0).abs() < 1e-12);
        }
    }
}
