//! Hemispherical harmonics (HSH), the basis of universal RTI files and of the web viewers
//! (RTIViewer's `hsh.cpp`, OpenLIME, relight): 4 or 9 terms over the hemisphere in front
//! of the camera, in the camera's frame. Not one of the paper's methods; `eval` runs it
//! beside them so that RTI's common basis is measured on the same samples.
//!
//! The basis is the viewers' own (`../shared/rti-formats.md`): the same function fits the
//! samples and evaluates the file, so what a viewer shows is what was fitted. Lights
//! behind the image plane have no place in it: the fit leaves them out.

use reflectrig_core::sphere::CameraFrame;

use super::linalg::pseudo_inverse;
use super::operator::{Chain, Dense, Operator, Sparse};
use super::{ReconError, Reconstruction, Target};

/// The most terms any common viewer evaluates.
pub const MAX_TERMS: usize = 9;

/// The term counts a file may have: RTIViewer and relight read 4 or 9.
pub const TERM_COUNTS: [usize; 2] = [4, 9];

/// RTIViewer's margin below the horizon: θ is clamped to π/2 − this, in radians.
const HORIZON_MARGIN: f64 = 0.04;

/// The nine basis functions H0…H8 at `l`, a unit direction in the camera's frame (x image
/// right, y image up, z toward the camera), as the viewers evaluate them.
pub fn basis(l: [f64; 3]) -> [f64; MAX_TERMS] {
    let phi = l[1].atan2(l[0]).rem_euclid(std::f64::consts::TAU);
    let theta = l[2].clamp(-1.0, 1.0).acos().min(std::f64::consts::FRAC_PI_2 - HORIZON_MARGIN);
    basis_at(theta, phi)
}

/// The nine basis functions at zenith angle `theta` and azimuth `phi`, unclamped.
fn basis_at(theta: f64, phi: f64) -> [f64; MAX_TERMS] {
    use std::f64::consts::PI;
    let c = theta.cos();
    let s = (c - c * c).sqrt();
    let (sin1, cos1) = phi.sin_cos();
    let (sin2, cos2) = (2.0 * phi).sin_cos();
    [
        1.0 / (2.0 * PI).sqrt(),
        (6.0 / PI).sqrt() * cos1 * s,
        (3.0 / (2.0 * PI)).sqrt() * (2.0 * c - 1.0),
        (6.0 / PI).sqrt() * sin1 * s,
        (30.0 / PI).sqrt() * cos2 * (c * c - c),
        (30.0 / PI).sqrt() * cos1 * (2.0 * c - 1.0) * s,
        (5.0 / (2.0 * PI)).sqrt() * (6.0 * c * c - 6.0 * c + 1.0),
        (30.0 / PI).sqrt() * sin1 * (2.0 * c - 1.0) * s,
        (30.0 / PI).sqrt() * sin2 * (c * c - c),
    ]
}

/// Whether a light at camera-frame direction `l` is in front of the image plane, where an
/// RTI file can hold it.
pub fn in_front(l: [f64; 3]) -> bool {
    l[2] > 0.0
}

/// HSH of `terms` terms (4 or 9), fitted by least squares in the frame of `camera`.
pub struct Hsh {
    pub terms: usize,
    pub camera: CameraFrame,
}

impl Reconstruction for Hsh {
    fn name(&self) -> String {
        format!("hsh{}", self.terms)
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        let t = self.terms;
        let front: Vec<usize> = (0..samples.len()).filter(|&s| in_front(self.camera.camera_from_object(samples[s]))).collect();
        if front.len() < t {
            return Err(ReconError::TooFewSamples { method: self.name(), needed: t, got: front.len() });
        }
        // The samples in front of the image plane only; the rest get no weight.
        let pick = Sparse::from_rows(samples.len(), front.iter().map(|&s| vec![(s, 1.0)]));
        let a: Vec<f64> = front.iter().flat_map(|&s| basis(self.camera.camera_from_object(samples[s]))[..t].to_vec()).collect();
        let p = pseudo_inverse(&a, front.len(), t, 0.0).map_err(|what| ReconError::Factorisation { method: self.name(), what })?;
        let n = front.len();
        super::linalg::check_determined(self, t, n, |k, s| p[k * n + s], |d| basis(self.camera.camera_from_object(d))[..t].to_vec())?;
        let project = Dense::from_fn(t, front.len(), |r, c| p[r * front.len() + c]);
        let queries = target.directions();
        let synthesise = Dense::from_fn(queries.len(), t, |r, c| basis(self.camera.camera_from_object(queries[r]))[c]);
        Ok(Box::new(Chain(vec![Box::new(pick), Box::new(project), Box::new(synthesise)])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ∫ H_i H_j dω over the hemisphere by a fine midpoint rule.
    #[test]
    fn the_nine_terms_are_orthonormal_over_the_hemisphere() {
        let (rows, cols) = (400, 400);
        let half = std::f64::consts::FRAC_PI_2;
        let mut gram = [[0f64; MAX_TERMS]; MAX_TERMS];
        for r in 0..rows {
            let theta = (r as f64 + 0.5) / rows as f64 * half;
            let w = theta.sin() * half / rows as f64 * std::f64::consts::TAU / cols as f64;
            for c in 0..cols {
                let h = basis_at(theta, (c as f64 + 0.5) / cols as f64 * std::f64::consts::TAU);
                for (row, hi) in gram.iter_mut().zip(h) {
                    for (g, hj) in row.iter_mut().zip(h) {
                        *g += w * hi * hj;
                    }
                }
            }
        }
        for (i, row) in gram.iter().enumerate() {
            for (j, g) in row.iter().enumerate() {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((g - want).abs() < 1e-4, "⟨H{i}, H{j}⟩ = {g}");
            }
        }
    }

    #[test]
    fn lights_behind_the_image_plane_get_no_weight_in_the_fit() {
        let samples = Target::Grid(reflectrig_core::sphere::LatLong { cols: 16, rows: 8 }).directions();
        let frame = CameraFrame::looking_from([1.0, 0.0, 0.0]);
        let op = Hsh { terms: 9, camera: frame }.operator(&samples, &Target::Points(vec![[1.0, 0.0, 0.0]])).unwrap();
        // A value only behind the image plane changes nothing.
        let behind: Vec<f32> = samples.iter().map(|d| if d[0] <= 0.0 { 1.0 } else { 0.0 }).collect();
        let mut out = [0f32];
        op.apply(&behind, 1, &mut out);
        assert_eq!(out[0], 0.0);
        // A constant in front is fitted exactly.
        let constant = vec![0.5f32; samples.len()];
        op.apply(&constant, 1, &mut out);
        assert!((out[0] - 0.5).abs() < 1e-5, "{}", out[0]);
    }
}
