//! Multilevel B-splines (Lee, Wolberg and Shin 1997) on the paraboloid map (paper §4).
//!
//! Level 0 fits a uniform cubic B-spline with 2 × 2 patches to the samples by B-spline
//! approximation (each sample proposes the control values that would make the spline pass
//! through it; each control takes the w²-weighted mean of the proposals); each next level,
//! with twice the patches per side, fits what the previous levels left over. The levels'
//! control lattices are collapsed into one by B-spline refinement, so R is a single C2
//! cubic spline with 64 × 64 patches after 6 levels.
//!
//! B-spline approximation does not reproduce a constant (a lone sample proposes controls
//! in proportion to its weights), and the levels only shrink that error where samples
//! are; so the samples' mean is taken out first and added back, which makes a constant
//! exact and lets R tend to the mean beyond the samples' reach (as in LWS97's practice).
//!
//! Every step is linear in the sample values with weights fixed by the directions, so the
//! operator is the level-by-level sequence of sparse steps, applied to all pixels at once.

use super::operator::{axpy, Operator, Sparse};
use super::{ReconError, Reconstruction, Target};
use reflectrig_core::sphere::paraboloid;

#[derive(Debug, Clone, Copy)]
pub struct Multilevel {
    /// Patches per side at level 0.
    pub start: usize,
    /// Number of levels; the finest has `start · 2^(levels−1)` patches per side.
    pub levels: usize,
}

impl Multilevel {
    /// The paper's: 2 × 2 patches to start, 6 levels, 64 × 64 at the finest.
    pub const PAPER: Multilevel = Multilevel { start: 2, levels: 6 };
}

/// The control lattices of a fit, level by level (1-based: level `l` has
/// `start · 2^(l−1)` patches per side over [−extent, extent]² of the paraboloid disk). A
/// field whose pixels keep a lattice instead of wavelet coefficients records these, so
/// that relighting can evaluate each control's B-spline on the grid.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lattices {
    pub start: usize,
    pub levels: usize,
    pub extent: f64,
}

impl Lattices {
    /// The most levels a field may hold (level 8 has 259² controls).
    pub const MAX_LEVELS: usize = 8;

    /// Whether the geometry is one a fit makes: a start of 1 to 16 patches, 1 to
    /// [`Self::MAX_LEVELS`] levels, and an extent that holds the unit disk.
    pub fn is_valid(&self) -> bool {
        (1..=16).contains(&self.start) && (1..=Self::MAX_LEVELS).contains(&self.levels) && self.extent.is_finite() && (1.0..=4.0).contains(&self.extent)
    }

    fn lattice(&self, level: usize) -> Lattice {
        Lattice { patches: self.start << (level - 1), extent: self.extent }
    }

    /// Controls of level `level` (1-based).
    pub fn controls(&self, level: usize) -> usize {
        self.lattice(level).len()
    }

    /// Where level `level`'s controls start among all levels' (level 1 at 0).
    pub fn offset(&self, level: usize) -> usize {
        (1..level).map(|l| self.controls(l)).sum()
    }

    /// Controls of every level together.
    pub fn total(&self) -> usize {
        self.offset(self.levels + 1)
    }

    /// The level whose controls hold position `k` of [`Self::total`].
    pub fn level_of(&self, k: usize) -> Option<usize> {
        (1..=self.levels).find(|&l| k < self.offset(l + 1))
    }

    /// The 16 (control, weight) pairs of level `level`'s spline in direction `d`; the
    /// weights sum to 1 (a constant added to every control adds it to the spline).
    pub fn weights(&self, level: usize, d: [f64; 3]) -> [(usize, f64); 16] {
        self.lattice(level).weights(paraboloid::to_disk(d))
    }
}

/// The uniform cubic B-spline basis at fraction `s` of a patch.
fn basis(s: f64) -> [f64; 4] {
    let s2 = s * s;
    let s3 = s2 * s;
    [(1.0 - s).powi(3) / 6.0, (3.0 * s3 - 6.0 * s2 + 4.0) / 6.0, (-3.0 * s3 + 3.0 * s2 + 3.0 * s + 1.0) / 6.0, s3 / 6.0]
}

/// A control lattice of `patches` × `patches` over the square [−extent, extent]².
#[derive(Debug, Clone, Copy)]
struct Lattice {
    patches: usize,
    extent: f64,
}

impl Lattice {
    fn side(&self) -> usize {
        self.patches + 3
    }

    fn len(&self) -> usize {
        self.side() * self.side()
    }

    /// The 16 (control, weight) pairs of the spline at disk point `uv`.
    fn weights(&self, uv: [f64; 2]) -> [(usize, f64); 16] {
        let h = 2.0 * self.extent / self.patches as f64;
        let axis = |x: f64| {
            let t = ((x + self.extent) / h).clamp(0.0, self.patches as f64);
            let i = (t.floor() as usize).min(self.patches - 1);
            (i, basis(t - i as f64))
        };
        let ((iu, bu), (iv, bv)) = (axis(uv[0]), axis(uv[1]));
        let mut out = [(0, 0.0); 16];
        for a in 0..4 {
            for b in 0..4 {
                out[a * 4 + b] = ((iu + a) * self.side() + iv + b, bu[a] * bv[b]);
            }
        }
        out
    }
}

/// One level: the B-spline approximation (controls × samples) and, but for the last
/// level, the spline's values at the samples (samples × controls) for the residual.
struct Level {
    lattice: Lattice,
    approximate: Sparse,
    at_samples: Option<Sparse>,
}

pub struct MbaOperator {
    inputs: usize,
    lattices: Lattices,
    levels: Vec<Level>,
    evaluate: Sparse,
}

/// B-spline approximation of samples at `points` on `lattice` (LWS97, eqs. 3 and 5).
fn approximation(lattice: Lattice, points: &[[f64; 2]]) -> Sparse {
    let mut numer: Vec<Vec<(usize, f64)>> = vec![Vec::new(); lattice.len()];
    let mut denom = vec![0f64; lattice.len()];
    for (c, &p) in points.iter().enumerate() {
        let w = lattice.weights(p);
        let sum2: f64 = w.iter().map(|(_, x)| x * x).sum();
        for &(k, x) in &w {
            numer[k].push((c, x * x * x / sum2));
            denom[k] += x * x;
        }
    }
    let rows = numer.into_iter().zip(denom).map(|(row, d)| if d > 0.0 { row.into_iter().map(|(c, x)| (c, x / d)).collect() } else { Vec::new() });
    Sparse::from_rows(points.len(), rows.collect::<Vec<_>>())
}

/// Refines a control lattice of `patches` per side (as `side² × lanes`) to twice the
/// patches, representing the same spline (cubic B-spline subdivision).
#[cfg(test)]
fn refine(coarse: &[f32], patches: usize, lanes: usize) -> Vec<f32> {
    let (mut half, mut fine) = (Vec::new(), Vec::new());
    refine_into(coarse, patches, lanes, &mut half, &mut fine);
    fine
}

/// The first `len` values of a reused buffer, grown (with zeros) if it is shorter. A
/// buffer that only ever grows is not filled again each time a finer level needs it.
fn at_least(buffer: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
    &mut buffer[..len]
}

/// [`refine`] into the first `(2·patches + 3)² · lanes` values of `fine`, through
/// `half`: buffers a caller reuses, grown when they are short and never shrunk. Every
/// value is written by its first tap (`0 + w · x`, the bits of adding it to a zeroed
/// buffer), so the buffers are not cleared first. Compiled for the SIMD widths the CPU
/// may have, as the operators are (the same bits from each).
#[multiversion::multiversion(targets("x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn refine_into(coarse: &[f32], patches: usize, lanes: usize, half: &mut Vec<f32>, fine: &mut Vec<f32>) {
    let (cs, fs) = (patches + 3, 2 * patches + 3);
    // Fine node K from coarse nodes: odd K = 2k−1 → (c[k−1] + 6c[k] + c[k+1]) / 8;
    // even K = 2k → (c[k] + c[k+1]) / 2.
    let stencil = |k_fine: usize| -> ([(usize, f32); 3], usize) {
        if k_fine % 2 == 1 {
            let k = k_fine.div_ceil(2);
            ([(k - 1, 0.125), (k, 0.75), (k + 1, 0.125)], 3)
        } else {
            let k = k_fine / 2;
            ([(k, 0.5), (k + 1, 0.5), (0, 0.0)], 2)
        }
    };
    // `out = Σ w · from[node k]` over the stencil's taps, in their order.
    #[inline(always)]
    fn taps(out: &mut [f32], stencil: &[(usize, f32)], node: impl Fn(usize) -> std::ops::Range<usize>, from: &[f32]) {
        let ((k, w), rest) = stencil.split_first().expect("a stencil has taps");
        for (o, &v) in out.iter_mut().zip(&from[node(*k)]) {
            *o = 0.0 + w * v;
        }
        for &(k, w) in rest {
            axpy(out, w, &from[node(k)]);
        }
    }
    // Along the first index: rows of cs·lanes values.
    let half = at_least(half, fs * cs * lanes);
    let row = cs * lanes;
    for kf in 0..fs {
        let (stencil, n) = stencil(kf);
        taps(&mut half[kf * row..(kf + 1) * row], &stencil[..n], |k| k * row..(k + 1) * row, coarse);
    }
    // Along the second index, within each row.
    let fine = at_least(fine, fs * fs * lanes);
    for r in 0..fs {
        for kf in 0..fs {
            let (stencil, n) = stencil(kf);
            let out = &mut fine[(r * fs + kf) * lanes..(r * fs + kf + 1) * lanes];
            taps(out, &stencil[..n], |k| (r * cs + k) * lanes..(r * cs + k + 1) * lanes, half);
        }
    }
}

impl Reconstruction for Multilevel {
    fn name(&self) -> String {
        if self.start == Self::PAPER.start && self.levels == Self::PAPER.levels {
            "mba".into()
        } else {
            format!("mba{}x{}", self.start, self.levels)
        }
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        Ok(Box::new(self.fitter(samples, target)?))
    }
}

impl Multilevel {
    /// The operator with its levels exposed ([`MbaOperator::fit`]), for `auto`.
    pub fn fitter(&self, samples: &[[f64; 3]], target: &Target) -> Result<MbaOperator, ReconError> {
        if samples.is_empty() {
            return Err(ReconError::TooFewSamples { method: self.name(), needed: 1, got: 0 });
        }
        let points: Vec<[f64; 2]> = samples.iter().map(|&d| paraboloid::to_disk(d)).collect();
        // The unit disk holds the hemisphere; a calibrated light just below the horizon
        // lands a little outside it.
        let extent = points.iter().flat_map(|p| [p[0].abs(), p[1].abs()]).fold(1.0, f64::max) * (1.0 + 1e-9);
        let lattices = Lattices { start: self.start, levels: self.levels, extent };
        let mut levels = Vec::with_capacity(self.levels);
        for l in 0..self.levels {
            let lattice = lattices.lattice(l + 1);
            let approximate = approximation(lattice, &points);
            let at_samples = (l + 1 < self.levels).then(|| Sparse::from_rows(lattice.len(), points.iter().map(|&p| lattice.weights(p).to_vec())));
            levels.push(Level { lattice, approximate, at_samples });
        }
        let evaluate = lattices.evaluation(self.levels, &target.directions());
        Ok(MbaOperator { inputs: samples.len(), lattices, levels, evaluate })
    }
}

impl Lattices {
    /// Level `level`'s spline at `directions`: (directions × controls).
    pub fn evaluation(&self, level: usize, directions: &[[f64; 3]]) -> Sparse {
        Sparse::from_rows(self.controls(level), directions.iter().map(|&d| self.weights(level, d).to_vec()).collect::<Vec<_>>())
    }
}

impl MbaOperator {
    /// The lattices this fit makes.
    pub fn lattices(&self) -> Lattices {
        self.lattices
    }

    /// Fits `input` (samples × `lanes`) level by level, and after each of the first
    /// `upto` levels hands `visit` the level (1-based), the collapsed control lattice of
    /// the levels so far (controls × lanes), each lane's mean, which the spline is relative
    /// to (R = mean + spline(control)), and what R leaves of the samples (samples × lanes)
    /// at every level the next one fits from (None after the last).
    pub fn fit(&self, input: &[f32], lanes: usize, upto: usize, mut visit: impl FnMut(usize, &[f32], &[f32], Option<&[f32]>)) {
        // The working lattices of this thread, reused from tile to tile.
        thread_local! {
            static BUFFERS: std::cell::RefCell<[Vec<f32>; 5]> = const { std::cell::RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new()]) };
        }
        let mut mean = vec![0f32; lanes];
        for row in input.chunks_exact(lanes) {
            axpy(&mut mean, 1.0 / self.inputs as f32, row);
        }
        let mut residual = input.to_vec();
        for row in residual.chunks_exact_mut(lanes) {
            row.iter_mut().zip(&mean).for_each(|(r, m)| *r -= m);
        }
        // The buffers only grow (see `at_least`), so each level works on their first
        // values.
        BUFFERS.with_borrow_mut(|[control, next, half, phi, scratch]| {
            let scratch = at_least(scratch, self.inputs * lanes);
            for (l, level) in self.levels.iter().enumerate().take(upto) {
                let n = level.lattice.len() * lanes;
                let phi = at_least(phi, n);
                level.approximate.apply(&residual, lanes, phi);
                if l == 0 {
                    at_least(control, n).copy_from_slice(phi);
                } else {
                    refine_into(control, self.levels[l - 1].lattice.patches, lanes, half, next);
                    std::mem::swap(control, next);
                    control[..n].iter_mut().zip(phi.iter()).for_each(|(c, p)| *c += p);
                }
                let mut left = None;
                if l + 1 < upto {
                    if let Some(at) = &level.at_samples {
                        at.apply(phi, lanes, scratch);
                        residual.iter_mut().zip(scratch.iter()).for_each(|(r, s)| *r -= s);
                        left = Some(residual.as_slice());
                    }
                }
                visit(l + 1, &control[..n], &mean, left);
            }
        });
    }
}

impl Operator for MbaOperator {
    fn inputs(&self) -> usize {
        self.inputs
    }

    fn outputs(&self) -> usize {
        self.evaluate.outputs()
    }

    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        let levels = self.levels.len();
        self.fit(input, lanes, levels, |level, control, mean, _| {
            if level == levels {
                self.evaluate.apply(control, lanes, out);
                for row in out.chunks_exact_mut(lanes) {
                    row.iter_mut().zip(mean).for_each(|(o, m)| *o += m);
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refinement_keeps_the_spline() {
        let coarse_lattice = Lattice { patches: 3, extent: 1.0 };
        let fine_lattice = Lattice { patches: 6, extent: 1.0 };
        let coarse: Vec<f32> = (0..coarse_lattice.len()).map(|i| ((i * 37) % 11) as f32 - 5.0).collect();
        let fine = refine(&coarse, 3, 1);
        for &(u, v) in &[(0.1, -0.3), (-0.99, 0.99), (0.5, 0.5), (0.0, 0.0), (0.77, -0.2)] {
            let at = |lat: Lattice, c: &[f32]| -> f64 { lat.weights([u, v]).iter().map(|&(k, w)| w * f64::from(c[k])).sum() };
            let (a, b) = (at(coarse_lattice, &coarse), at(fine_lattice, &fine));
            assert!((a - b).abs() < 1e-5, "({u}, {v}): {a} vs {b}");
        }
    }

    /// A thread's lattices are reused from fit to fit, grown but never cleared: what a
    /// wider fit left in them must not reach the next one.
    #[test]
    fn a_fit_gives_the_same_bits_whatever_the_fits_before_it_on_its_thread() {
        let directions = crate::rig::DirectionSet::nominal(8, 10).directions().to_vec();
        let target = Target::Points(crate::rig::DirectionSet::nominal(5, 7).directions().to_vec());
        let op = Multilevel::PAPER.fitter(&directions, &target).expect("operator");
        let samples =
            |lanes: usize, seed: usize| -> Vec<f32> { (0..directions.len() * lanes).map(|i| ((i * 7919 + seed) % 211) as f32 / 50.0 - 2.0).collect() };
        let apply = |input: &[f32], lanes: usize| {
            let mut out = vec![0f32; target.len() * lanes];
            op.apply(input, lanes, &mut out);
            out
        };
        let (narrow, wide) = (samples(3, 1), samples(48, 2));
        let alone = std::thread::scope(|s| s.spawn(|| apply(&narrow, 3)).join().expect("thread"));
        let after_wide = std::thread::scope(|s| {
            s.spawn(|| {
                apply(&wide, 48);
                apply(&narrow, 3)
            })
            .join()
            .expect("thread")
        });
        assert!(alone.iter().zip(&after_wide).all(|(a, b)| a.to_bits() == b.to_bits()));
        assert!(alone.iter().any(|v| *v != 0.0));
    }

    #[test]
    fn basis_is_a_partition_of_unity() {
        for s in [0.0, 0.25, 0.5, 0.999, 1.0] {
            assert!((basis(s).iter().sum::<f64>() - 1.0).abs() < 1e-15);
        }
    }
}
