//! Directions on the sphere and the two parameterisations the processing uses: the lat-long
//! grid (wavelets, relighting) and the paraboloid map (multilevel B-splines, previews).
//!
//! Directions are unit `[f64; 3]` in the object frame, +z up (DESIGN.md, conventions).

pub mod camera;
pub mod latlong;
pub mod paraboloid;

pub use camera::CameraFrame;
pub use latlong::LatLong;

/// Unit vector at azimuth `az` (from +x toward +y) and elevation `el` above the xy-plane,
/// both in radians.
pub fn direction_from_az_el(az: f64, el: f64) -> [f64; 3] {
    [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
}

/// Unit vector at azimuth `phi` and zenith angle `theta` (from +z), in radians.
pub fn direction_from_theta_phi(theta: f64, phi: f64) -> [f64; 3] {
    [theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()]
}

/// Azimuth in [0, 2π) and zenith angle in [0, π] of a unit vector.
pub fn theta_phi(d: [f64; 3]) -> (f64, f64) {
    let theta = d[2].clamp(-1.0, 1.0).acos();
    let phi = d[1].atan2(d[0]).rem_euclid(std::f64::consts::TAU);
    (theta, phi)
}

/// The unit vector along `d`, or `None` when `d` has no direction (zero, or not finite).
/// Scaled first by its largest component, so that huge and tiny finite vectors normalise
/// without overflow or underflow.
pub fn unit(d: [f64; 3]) -> Option<[f64; 3]> {
    let scale = d.iter().fold(0f64, |m, c| m.max(c.abs()));
    if !scale.is_finite() || scale == 0.0 || d.iter().any(|c| !c.is_finite()) {
        return None;
    }
    // Scaled only where squaring would overflow or underflow, so that ordinary vectors
    // normalise exactly as d / |d|.
    let s = if (1e-150..1e150).contains(&scale) { d } else { d.map(|c| c / scale) };
    let norm = dot(s, s).sqrt();
    Some(s.map(|c| c / norm))
}

pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Angle between two unit vectors, accurate for tiny and near-π angles alike.
pub fn angle_between(a: [f64; 3], b: [f64; 3]) -> f64 {
    let cross = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    dot(cross, cross).sqrt().atan2(dot(a, b))
}

/// `d` turned by `angle` radians about +z.
pub fn rotate_z(d: [f64; 3], angle: f64) -> [f64; 3] {
    let (s, c) = angle.sin_cos();
    [c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn az_el_and_theta_phi_agree() {
        let d = direction_from_az_el(0.3, 0.4);
        let (theta, phi) = theta_phi(d);
        assert!((theta - (std::f64::consts::FRAC_PI_2 - 0.4)).abs() < 1e-12);
        assert!((phi - 0.3).abs() < 1e-12);
        let e = direction_from_theta_phi(theta, phi);
        assert!(angle_between(d, e) < 1e-12);
    }

    #[test]
    fn unit_normalises_huge_and_tiny_vectors_and_refuses_none() {
        for d in [[1e308, 1e308, 1e308], [1e-320, 1e-320, 1e-320], [3.0, 0.0, 4.0]] {
            let u = unit(d).unwrap();
            assert!((dot(u, u) - 1.0).abs() < 1e-12, "{d:?}: {u:?}");
            assert!(u.iter().all(|c| *c > 0.0 || d.contains(&0.0)), "{d:?}: {u:?}");
        }
        for d in [[0.0; 3], [f64::NAN, 0.0, 1.0], [f64::INFINITY, 0.0, 0.0]] {
            assert_eq!(unit(d), None, "{d:?}");
        }
    }

    #[test]
    fn angle_between_is_accurate_for_tiny_angles() {
        let a = direction_from_az_el(0.0, 0.5);
        let b = direction_from_az_el(1e-9, 0.5);
        let expected = 1e-9 * 0.5f64.cos();
        assert!((angle_between(a, b) - expected).abs() < 1e-18);
    }
}
