//! Wavelet interpolation in the lat-long parameterisation (paper §4): the samples, on the
//! rig's regular lattice of azimuths × elevations, are the low band of a finer lattice;
//! inserting zero detail coefficients and running the inverse transform level by level
//! doubles the lattice each time, periodic across φ and mirrored across θ. The 5/3 wavelet
//! gives linear interpolation between the samples; the 9/7 a smooth, cubic-like one.
//!
//! The 9/7 synthesis does not keep the coarse values at the coarse nodes, so the samples
//! are first prefiltered (solved for the low-band values whose synthesis passes through
//! them), which makes both kernels interpolating. The upsampling is separable, so the
//! operator is a Kronecker product of two small matrices (φ and θ) after the samples are
//! put in lattice order; R between the finest nodes is linear.

use std::f64::consts::{FRAC_PI_2, TAU};

use super::linalg::pseudo_inverse;
use super::operator::{Chain, Dense, Gather, Kronecker, Operator, Sparse};
use super::{ReconError, Reconstruction, Target};
use crate::wavelet::{inverse, Boundary, Kernel};
use reflectrig_core::sphere::theta_phi;

pub struct WaveletInterpolation {
    pub kernel: Kernel,
}

/// Coarse nodes added beyond each end before upsampling; the synthesis of a node reaches
/// under 4 coarse spacings, so the margin's own end never touches the lattice.
const MARGIN: usize = 8;
/// Angles closer than this (radians) are the same lattice position.
const SAME: f64 = 1e-6;
/// Weights under this are dropped: the 9/7 prefilter decays geometrically away from a
/// node, and its far tail changes no f32 result.
const NEGLIGIBLE: f64 = 1e-7;

/// The rig's lattice: sample index of every (elevation row, azimuth column).
struct Lattice {
    phi0: f64,
    n_phi: usize,
    theta0: f64,
    d_theta: f64,
    n_theta: usize,
    /// `index[row * n_phi + col]`: the sample at zenith angle row `row`, azimuth `col`.
    index: Vec<usize>,
}

fn lattice(method: &str, samples: &[[f64; 3]]) -> Result<Lattice, ReconError> {
    let irregular = |why: String| ReconError::Irregular { method: method.to_string(), why };
    let angles: Vec<(f64, f64)> = samples.iter().map(|&d| theta_phi(d)).collect();
    let distinct = |values: Vec<f64>, period: Option<f64>| -> Vec<f64> {
        let mut v = values;
        v.sort_by(f64::total_cmp);
        let mut out: Vec<f64> = Vec::new();
        for x in v {
            if out.last().is_none_or(|&l| x - l > SAME) {
                out.push(x);
            }
        }
        if let (Some(p), Some(&first), Some(&last)) = (period, out.first(), out.last()) {
            if out.len() > 1 && first + p - last < SAME {
                out.pop();
            }
        }
        out
    };
    let thetas = distinct(angles.iter().map(|a| a.0).collect(), None);
    let phis = distinct(angles.iter().map(|a| a.1).collect(), Some(TAU));
    let (n_theta, n_phi) = (thetas.len(), phis.len());
    if n_theta < 2 || n_phi < 2 || n_theta * n_phi != samples.len() {
        return Err(irregular(format!("{} samples on {n_phi} distinct azimuths × {n_theta} distinct zenith angles", samples.len())));
    }
    let d_phi = TAU / n_phi as f64;
    if phis.iter().enumerate().any(|(i, &p)| (p - phis[0] - i as f64 * d_phi).abs() > 1e-5) {
        return Err(irregular(format!("the {n_phi} azimuths are not evenly spaced around the circle")));
    }
    let d_theta = (thetas[n_theta - 1] - thetas[0]) / (n_theta - 1) as f64;
    if thetas.iter().enumerate().any(|(i, &t)| (t - thetas[0] - i as f64 * d_theta).abs() > 1e-5) {
        return Err(irregular(format!("the {n_theta} elevations are not evenly spaced")));
    }
    let mut index = vec![usize::MAX; n_theta * n_phi];
    for (s, &(t, p)) in angles.iter().enumerate() {
        let row = ((t - thetas[0]) / d_theta).round() as usize;
        let col = ((p - phis[0]).rem_euclid(TAU) / d_phi).round() as usize % n_phi;
        let slot = &mut index[row.min(n_theta - 1) * n_phi + col];
        if *slot != usize::MAX {
            return Err(irregular(format!("two samples share the lattice position of sample {s}")));
        }
        *slot = s;
    }
    Ok(Lattice { phi0: phis[0], n_phi, theta0: thetas[0], d_theta, n_theta, index })
}

/// One axis of the lattice: `n` coarse nodes at `t0 + j·step`, continued periodically or by
/// mirroring about 0 and `mirror_end`.
struct Axis {
    t0: f64,
    step: f64,
    n: usize,
    periodic: bool,
    mirror_end: f64,
}

impl Axis {
    /// Weights on the coarse nodes of the value at position `t` of the extended axis:
    /// a node inside, or for a mirrored axis the linear interpolation at the mirror image.
    fn extension(&self, t: f64) -> Vec<(usize, f64)> {
        if self.periodic {
            let j = ((t - self.t0) / self.step).round() as i64;
            return vec![(j.rem_euclid(self.n as i64) as usize, 1.0)];
        }
        let mut t = t;
        for _ in 0..8 {
            if t < 0.0 {
                t = -t;
            } else if t > self.mirror_end {
                t = 2.0 * self.mirror_end - t;
            } else {
                break;
            }
        }
        let x = ((t - self.t0) / self.step).clamp(0.0, (self.n - 1) as f64);
        let j = (x.floor() as usize).min(self.n.saturating_sub(2));
        let f = x - j as f64;
        vec![(j, 1.0 - f), (j + 1, f)]
    }

    /// The matrix from the n coarse values to the values at `positions`: extend, upsample
    /// `levels` times with zero details, prefilter so the coarse nodes keep their values,
    /// and interpolate linearly between the finest nodes.
    fn upsampling(&self, kernel: Kernel, levels: usize, positions: &[f64]) -> Result<Vec<Vec<f64>>, String> {
        let ext = self.n + 2 * MARGIN;
        let scale = 1usize << levels;
        // fine[c][f]: node f of the finest extended lattice for a unit impulse at coarse c.
        let fine: Vec<Vec<f64>> = (0..self.n)
            .map(|c| {
                let mut x: Vec<f64> = (0..ext)
                    .map(|e| {
                        let t = self.t0 + (e as f64 - MARGIN as f64) * self.step;
                        self.extension(t).iter().filter(|(j, _)| *j == c).map(|(_, w)| w).sum()
                    })
                    .collect();
                for _ in 0..levels {
                    x = inverse(kernel, Boundary::Symmetric, &x, &vec![0.0; x.len()]);
                }
                x
            })
            .collect();
        let at = |c: usize, t: f64| -> f64 {
            let mut x = ((t - self.t0) / self.step + MARGIN as f64) * scale as f64;
            if self.periodic {
                let period = (self.n * scale) as f64;
                x = (x - MARGIN as f64 * scale as f64).rem_euclid(period) + MARGIN as f64 * scale as f64;
            }
            let x = x.clamp(0.0, (fine[c].len() - 1) as f64);
            let f0 = (x.floor() as usize).min(fine[c].len() - 2);
            let w = x - f0 as f64;
            (1.0 - w) * fine[c][f0] + w * fine[c][f0 + 1]
        };
        // H[j][c]: the synthesis of coarse c at coarse node j; its inverse is the prefilter
        // (the identity for 5/3, whose synthesis already interpolates).
        let nodes: Vec<f64> = (0..self.n).map(|j| self.t0 + j as f64 * self.step).collect();
        let h: Vec<f64> = nodes.iter().flat_map(|&t| (0..self.n).map(move |c| (c, t))).map(|(c, t)| at(c, t)).collect();
        let h_inv = pseudo_inverse(&h, self.n, self.n, 0.0)?;
        Ok(positions
            .iter()
            .map(|&t| {
                let u: Vec<f64> = (0..self.n).map(|c| at(c, t)).collect();
                (0..self.n).map(|k| (0..self.n).map(|c| u[c] * h_inv[c * self.n + k]).sum::<f64>()).collect::<Vec<f64>>()
            })
            .map(|row: Vec<f64>| row.into_iter().map(|w| if w.abs() < NEGLIGIBLE { 0.0 } else { w }).collect())
            .collect())
    }
}

/// Levels so that the finest spacing is at most half of `spacing`.
fn levels_for(coarse: f64, spacing: f64) -> usize {
    let mut l = 0;
    while coarse / (1u64 << l) as f64 > spacing / 2.0 + 1e-12 && l < 12 {
        l += 1;
    }
    l
}

impl Reconstruction for WaveletInterpolation {
    fn name(&self) -> String {
        match self.kernel {
            Kernel::LeGall53 => "wavelet53".into(),
            Kernel::Cdf97 => "wavelet97".into(),
            Kernel::Haar => "wavelethaar".into(),
        }
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        let lat = lattice(&self.name(), samples)?;
        let phi_axis = Axis { t0: lat.phi0, step: TAU / lat.n_phi as f64, n: lat.n_phi, periodic: true, mirror_end: 0.0 };
        let theta_axis = Axis { t0: lat.theta0, step: lat.d_theta, n: lat.n_theta, periodic: false, mirror_end: FRAC_PI_2 };
        let fail = |what: String| ReconError::Factorisation { method: self.name(), what };
        let gather = Gather(lat.index.clone(), samples.len());
        match target {
            Target::Grid(grid) => {
                let lp = levels_for(phi_axis.step, grid.delta_phi());
                let lt = levels_for(theta_axis.step, grid.delta_theta());
                let phis: Vec<f64> = (0..grid.cols).map(|c| grid.phi(c)).collect();
                let thetas: Vec<f64> = (0..grid.rows).map(|r| grid.theta(r)).collect();
                let a_phi = phi_axis.upsampling(self.kernel, lp, &phis).map_err(fail)?;
                let a_theta = theta_axis.upsampling(self.kernel, lt, &thetas).map_err(fail)?;
                let left = Dense::from_fn(grid.rows, lat.n_theta, |r, j| a_theta[r][j]);
                let right = Dense::from_fn(grid.cols, lat.n_phi, |c, i| a_phi[c][i]);
                Ok(Box::new(Chain(vec![Box::new(gather), Box::new(Kronecker { left, right })])))
            }
            Target::Points(points) => {
                // The finest spacing of the rig grid, whatever the points.
                let lp = levels_for(phi_axis.step, reflectrig_core::sphere::LatLong::RIG.delta_phi());
                let lt = levels_for(theta_axis.step, reflectrig_core::sphere::LatLong::RIG.delta_theta());
                let angles: Vec<(f64, f64)> = points.iter().map(|&d| theta_phi(d)).collect();
                let a_phi = phi_axis.upsampling(self.kernel, lp, &angles.iter().map(|a| a.1).collect::<Vec<_>>()).map_err(fail)?;
                let a_theta = theta_axis.upsampling(self.kernel, lt, &angles.iter().map(|a| a.0).collect::<Vec<_>>()).map_err(fail)?;
                let rows = (0..points.len()).map(|q| {
                    let mut row = Vec::new();
                    for (j, &wt) in a_theta[q].iter().enumerate() {
                        if wt == 0.0 {
                            continue;
                        }
                        for (i, &wp) in a_phi[q].iter().enumerate() {
                            if wp != 0.0 {
                                row.push((lat.index[j * lat.n_phi + i], wt * wp));
                            }
                        }
                    }
                    row
                });
                Ok(Box::new(Sparse::from_rows(samples.len(), rows.collect::<Vec<_>>())))
            }
        }
    }
}
