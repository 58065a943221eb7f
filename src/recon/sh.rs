//! Spherical harmonics up to `bands` bands (n² functions; paper §4), the samples mirrored
//! to the lower hemisphere.
//!
//! Mirroring makes R even in z, so every harmonic with l + m odd (odd in z) has a zero
//! coefficient: fitting the mirrored data is exactly fitting the l + m even harmonics to
//! the upper-hemisphere samples, which is what is done (n(n+1)/2 unknowns of the n²).
//! The associated Legendre functions come from the stable recurrence on normalised values,
//! never from factorials, which overflow long before band 25. The fit is a least-squares
//! solve by SVD with an optional Tikhonov term; on the grid the synthesis is factored into
//! a Legendre step per row and a Fourier step per row.
//!
//! With more harmonics than the samples can tell apart (25 bands from the 320 subset:
//! 325 unknowns, and azimuths above the subset's Nyquist limit) the solution is not
//! unique. The norm minimised among the solutions (and the Tikhonov term) weighs each
//! coefficient by 1 + l(l+1), the eigenvalue of the Laplacian, so the smoothest of the
//! functions that fit is taken: a constant stays a constant.

use std::f64::consts::PI;

use super::linalg::pseudo_inverse;
use super::operator::{BlockDiagonal, Chain, Dense, Operator, Sparse};
use super::{ReconError, Reconstruction, Target};
use reflectrig_core::sphere::theta_phi;

pub const MAX_BANDS: usize = 25;

/// The default Tikhonov λ, relative to the largest singular value. Measured on a
/// `sim-small` capture (`reflectrig eval … --methods sh5,sh15,sh25` with `sh25:0`, …):
/// it changes E_avg at 5 and 15 bands by under 0.05 points and keeps 25 bands from 320
/// samples (more unknowns than samples) at 14.8 % instead of 420 %.
pub const DEFAULT_TIKHONOV: f64 = 1e-3;

pub struct SphericalHarmonics {
    pub bands: usize,
    /// λ of the Tikhonov term (λ σ₁)² ‖c‖², relative to the largest singular value σ₁
    /// (0: plain least squares).
    pub tikhonov: f64,
}

/// The (l, m) of the fitted harmonics: l < bands, |m| ≤ l, l + |m| even; m < 0 is the
/// sin(|m| φ) harmonic.
pub fn fitted(bands: usize) -> Vec<(usize, i64)> {
    let mut out = Vec::new();
    for l in 0..bands {
        for m in -(l as i64)..=(l as i64) {
            if (l + m.unsigned_abs() as usize).is_multiple_of(2) {
                out.push((l, m));
            }
        }
    }
    out
}

/// Normalised associated Legendre values P̄ₗᵐ(cos θ) for l, m < bands, indexed
/// `[l * bands + m]`, such that P̄ₗᵐ(cos θ) · {1, √2 cos mφ, √2 sin mφ} is orthonormal on
/// the sphere.
pub fn legendre(bands: usize, theta: f64) -> Vec<f64> {
    let (x, s) = (theta.cos(), theta.sin());
    let mut p = vec![0f64; bands * bands];
    let at = |l: usize, m: usize| l * bands + m;
    let mut pmm = (1.0 / (4.0 * PI)).sqrt();
    for m in 0..bands {
        if m > 0 {
            pmm *= ((2 * m + 1) as f64 / (2 * m) as f64).sqrt() * s;
        }
        p[at(m, m)] = pmm;
        if m + 1 < bands {
            p[at(m + 1, m)] = ((2 * m + 3) as f64).sqrt() * x * pmm;
        }
        for l in m + 2..bands {
            let (lf, mf) = (l as f64, m as f64);
            let a = ((4.0 * lf * lf - 1.0) / (lf * lf - mf * mf)).sqrt();
            let b = (((lf - 1.0) * (lf - 1.0) - mf * mf) / (4.0 * (lf - 1.0) * (lf - 1.0) - 1.0)).sqrt();
            p[at(l, m)] = a * (x * p[at(l - 1, m)] - b * p[at(l - 2, m)]);
        }
    }
    p
}

fn azimuthal(m: i64, phi: f64) -> f64 {
    match m {
        0 => 1.0,
        m if m > 0 => std::f64::consts::SQRT_2 * (m as f64 * phi).cos(),
        m => std::f64::consts::SQRT_2 * (m.unsigned_abs() as f64 * phi).sin(),
    }
}

/// The fitted harmonics at direction `d`.
pub fn evaluate(bands: usize, harmonics: &[(usize, i64)], d: [f64; 3]) -> Vec<f64> {
    let (theta, phi) = theta_phi(d);
    let p = legendre(bands, theta);
    harmonics.iter().map(|&(l, m)| p[l * bands + m.unsigned_abs() as usize] * azimuthal(m, phi)).collect()
}

impl Reconstruction for SphericalHarmonics {
    fn name(&self) -> String {
        if self.tikhonov == DEFAULT_TIKHONOV {
            format!("sh{}", self.bands)
        } else {
            format!("sh{}:{}", self.bands, self.tikhonov)
        }
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        let harmonics = fitted(self.bands);
        let r = harmonics.len();
        if samples.is_empty() {
            return Err(ReconError::TooFewSamples { method: self.name(), needed: 1, got: 0 });
        }
        // Mirror: a sample below the horizon (a calibrated light) counts as its mirror image.
        // Columns scaled by 1 / (1 + l(l+1)): the solver's minimum norm is then the
        // smoothness norm.
        let roughness: Vec<f64> = harmonics.iter().map(|&(l, _)| 1.0 + (l * (l + 1)) as f64).collect();
        let a: Vec<f64> =
            samples.iter().flat_map(|&d| evaluate(self.bands, &harmonics, [d[0], d[1], d[2].abs()]).into_iter().zip(&roughness).map(|(y, w)| y / w)).collect();
        let p = pseudo_inverse(&a, samples.len(), r, self.tikhonov).map_err(|what| ReconError::Factorisation { method: self.name(), what })?;
        let n = samples.len();
        super::linalg::check_determined(self, r, n, |k, s| p[k * n + s] / roughness[k], |d| evaluate(self.bands, &harmonics, d))?;
        let project = Dense::from_fn(r, samples.len(), |i, j| p[i * samples.len() + j] / roughness[i]);
        let synthesise: Box<dyn Operator> = match target {
            Target::Grid(grid) => Box::new(grid_synthesis(self.bands, &harmonics, grid)),
            Target::Points(points) => {
                let rows: Vec<Vec<f64>> = points.iter().map(|&d| evaluate(self.bands, &harmonics, d)).collect();
                Box::new(Dense::from_fn(points.len(), r, |i, j| rows[i][j]))
            }
        };
        Ok(Box::new(Chain(vec![Box::new(project), synthesise])))
    }
}

/// Synthesis on a lat-long grid in two steps: per row, the coefficients of each azimuthal
/// frequency (a Legendre sum), then per row the same Fourier synthesis over the columns.
/// About 50 × fewer multiply-adds than the dense 16384 × 325 synthesis at 25 bands.
fn grid_synthesis(bands: usize, harmonics: &[(usize, i64)], grid: &reflectrig_core::sphere::LatLong) -> Chain {
    // Azimuthal channels: m = 0, then cos and sin of each m ≥ 1.
    let channels: Vec<i64> = std::iter::once(0).chain((1..bands as i64).flat_map(|m| [m, -m])).collect();
    let channel_of = |m: i64| channels.iter().position(|&c| c == m).unwrap_or(0);
    let nc = channels.len();
    let mut rows = vec![Vec::new(); grid.rows * nc];
    for row in 0..grid.rows {
        let p = legendre(bands, grid.theta(row));
        for (k, &(l, m)) in harmonics.iter().enumerate() {
            rows[row * nc + channel_of(m)].push((k, p[l * bands + m.unsigned_abs() as usize]));
        }
    }
    let legendre_step = Sparse::from_rows(harmonics.len(), rows);
    let fourier = Dense::from_fn(grid.cols, nc, |col, c| azimuthal(channels[c], grid.phi(col)));
    Chain(vec![Box::new(legendre_step), Box::new(BlockDiagonal { blocks: grid.rows, matrix: fourier })])
}
