//! The compressed reflectance field (paper §5.2): each pixel's R on the lat-long grid,
//! transformed to a wavelet basis, keeps only the coefficients that matter.
//!
//! Selection ranks coefficient i by its L2 contribution |cᵢ| ‖ψᵢ‖ (‖ψᵢ‖: the solid-angle
//! weighted norm of its synthesis function). Colour: the three channels share one set of
//! indices per pixel, ranked by √(Σ_c cᵢ,c²) ‖ψᵢ‖, and each kept index stores all three
//! values; one index list instead of three costs little, since a highlight or a shadow
//! moves all channels together. `--coeffs K` keeps the K largest; `--threshold T` keeps
//! the fewest largest whose dropped contributions, summed in squares, stay under T² times
//! the total (an estimate of the relative L2 error: exact for an orthogonal basis, close
//! for the biorthogonal ones; `study compression` measures the true one). With
//! `--denoise S` ([`noise`]), the coefficients the samples' noise explains are dropped
//! first, and the rule chooses from the rest.

pub mod by_coefficient;
pub mod file;
pub mod lobes;
pub mod mapped;
pub mod merge;
pub mod noise;

use rayon::prelude::*;

use crate::dataset::read::TILE_PIXELS;
use crate::wavelet::{grid, Kernel};
use reflectrig_core::sphere::LatLong;

/// Which coefficients a pixel keeps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// The K largest.
    Coeffs(usize),
    /// The fewest largest that keep the estimated relative L2 error under this fraction.
    Threshold(f64),
}

/// Why `--coeffs` / `--threshold` (or `[processing]`) name no rule.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum RuleError {
    /// K is 0 or more than the grid has cells (`cells`).
    #[error("--coeffs {k}: keep from 1 to {cells} coefficients per pixel (the grid's cells)")]
    Coeffs { k: usize, cells: usize },
    /// T is not a fraction in (0, 1).
    #[error("--threshold {0:?}: a fraction between 0 and 1 (0.002 is 0.2 %)")]
    Threshold(f64),
    /// Both were given.
    #[error("give one of --coeffs K or --threshold T, not both")]
    Both,
    /// Neither was given.
    #[error("give one of --coeffs K or --threshold T")]
    Neither,
}

impl std::fmt::Display for Rule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rule::Coeffs(k) => write!(f, "{k} coefficients per pixel"),
            Rule::Threshold(t) => write!(f, "relative L2 error under {} %", t * 100.0),
        }
    }
}

impl Rule {
    /// The rule of a K or a T, for a grid of `cells` cells.
    pub fn from_options(coeffs: Option<usize>, threshold: Option<f64>, cells: usize) -> Result<Rule, RuleError> {
        match (coeffs, threshold) {
            (Some(k), None) if (1..=cells).contains(&k) => Ok(Rule::Coeffs(k)),
            (Some(k), None) => Err(RuleError::Coeffs { k, cells }),
            (None, Some(t)) if t.is_finite() && t > 0.0 && t < 1.0 => Ok(Rule::Threshold(t)),
            (None, Some(t)) => Err(RuleError::Threshold(t)),
            (Some(_), Some(_)) => Err(RuleError::Both),
            (None, None) => Err(RuleError::Neither),
        }
    }

    /// `coeffs` or `threshold`, and the value, as files and reports name them.
    pub fn describe(&self) -> (&'static str, f64) {
        match *self {
            Rule::Coeffs(k) => ("coeffs", k as f64),
            Rule::Threshold(t) => ("threshold", t),
        }
    }
}

/// One pixel's kept coefficients: indices ascending, values RGB interleaved.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sparse {
    pub indices: Vec<u16>,
    pub values: Vec<f32>,
}

/// A pixel's coefficients by contribution: indices, largest first, and their squared
/// contributions in the same order.
pub struct Ranking {
    pub order: Vec<usize>,
    pub energy: Vec<f64>,
}

/// Contribution bins of the threshold rule: a positive f32's bits without the last 19 (its
/// exponent and 4 bits of mantissa), which order the bins as the values are ordered.
const BIN_SHIFT: u32 = 19;
const BINS: usize = 1 << (31 - BIN_SHIFT);

/// Coefficient i's squared L2 contribution, `norm` being ‖ψᵢ‖²: the same arithmetic as
/// [`Compressor::rank`]'s, and 0 for what is not finite.
#[inline]
fn contribution(r: f32, g: f32, b: f32, norm: f64) -> f64 {
    let (r, g, b) = (f64::from(r), f64::from(g), f64::from(b));
    let e = (r * r + g * g + b * b) * norm;
    if e.is_finite() {
        e
    } else {
        0.0
    }
}

/// The first of `bins` (sums of contributions, smallest first) that would take `dropped`
/// past `allowed`, with every bin before it added to `dropped`; `bins.len()` if none would
/// (then the caller's cut is past every bin).
fn straddling(bins: &[f64], dropped: &mut f64, allowed: f64) -> usize {
    for (b, &sum) in bins.iter().enumerate() {
        if *dropped + sum > allowed {
            return b;
        }
        *dropped += sum;
    }
    bins.len()
}

/// The contributions ([`contribution`]) of the first `pixels` pixels of a transformed tile
/// (`lanes` lanes, three a pixel, cell after cell) into `weights`, pixel after pixel
/// ([`pixel_stride`] apart).
#[multiversion::multiversion(targets("x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn contributions_by_pixel(data: &[f32], lanes: usize, pixels: usize, norms: &[f32], weights: &mut [f64]) {
    for (i, (row, &norm)) in data.chunks_exact(lanes).zip(norms).enumerate() {
        let norm = f64::from(norm).powi(2);
        for (j, rgb) in row[..3 * pixels].chunks_exact(3).enumerate() {
            weights[j * pixel_stride(norms.len()) + i] = contribution(rgb[0], rgb[1], rgb[2], norm);
        }
    }
}

/// [`contributions_by_pixel`] of the first `pixels` pixels with the noise-aware rule's drop
/// folded in: a contribution is zero where the pixel's coefficient does not stand clear
/// of its noise. Cell by cell for the tile's pixels at once, as the contributions are:
/// one pixel's coefficients lie a whole cell of lanes apart.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn denoised_contributions_by_pixel<'a>(data: &[f32], lanes: usize, pixels: usize, norms: &[f32], noise: &noise::TileNoise<'a>, weights: &mut [f64]) {
    // A group of pixels at a time, its lanes squared in vectors (the sums over a pixel's
    // three lanes in the same order as `contribution`'s).
    const GROUP: usize = 16;
    let stride = pixel_stride(norms.len());
    let inverse = noise.inverse();
    let (mut squares, mut scaled) = ([0f64; 3 * GROUP], [0f64; 3 * GROUP]);
    for (i, (row, &norm)) in data.chunks_exact(lanes).zip(norms).enumerate() {
        let (norm, inverse_square) = (f64::from(norm).powi(2), noise.inverse_square(i));
        for first in (0..pixels).step_by(GROUP) {
            let n = GROUP.min(pixels - first);
            let (values, inverse) = (&row[3 * first..3 * (first + n)], &inverse[3 * first..3 * (first + n)]);
            for ((q, z), (&v, &s)) in squares.iter_mut().zip(&mut scaled).zip(values.iter().zip(inverse)) {
                let v = f64::from(v);
                *q = v * v;
                *z = (v * s) * (v * s);
            }
            // Pixel j's contribution, and (sure, clear) by the product form.
            let decide = |j: usize| {
                let e = (squares[3 * j] + squares[3 * j + 1] + squares[3 * j + 2]) * norm;
                let w = if e.is_finite() { e } else { 0.0 };
                (w, noise.clear_if_sure((scaled[3 * j] + scaled[3 * j + 1] + scaled[3 * j + 2]) * inverse_square))
            };
            // Without a branch per coefficient; the few the product form is unsure of
            // (none, or a pixel's every one where a channel has no noise) are decided after.
            let mut unsure = false;
            for j in 0..n {
                let (w, (sure, clear)) = decide(j);
                weights[(first + j) * stride + i] = if clear { w } else { 0.0 };
                unsure |= !sure & (w > 0.0);
            }
            if unsure {
                for j in 0..n {
                    let (w, (sure, _)) = decide(j);
                    if w > 0.0 && !sure {
                        let rgb = [values[3 * j], values[3 * j + 1], values[3 * j + 2]];
                        weights[(first + j) * stride + i] = if noise.clear(i, first + j, rgb) { w } else { 0.0 };
                    }
                }
            }
        }
    }
}

/// Bytes of a field tile of `pixels` in a field file of `precision`, padded to 8 as the
/// file lays it out (0 for a tile that cannot be laid out, which selection never makes).
pub fn tile_size(pixels: &[Sparse], precision: file::Precision) -> usize {
    by_coefficient::encode(pixels, precision).map_or(0, |b| b.len().next_multiple_of(8))
}

/// How far apart each pixel's `n` contributions lie in [`contributions_by_pixel`]'s buffer:
/// a cache line (8 values) more than `n`, since at a power-of-two stride every pixel's
/// store of a cell went to the same cache set.
fn pixel_stride(n: usize) -> usize {
    n + 8
}

/// Appends to `above` the indices whose key is above `cut`, and to `at` those of positive
/// weight whose key is `cut`, ascending. Keys are compared 32 at a time into bit masks
/// (vector compares): the kept coefficients lie among the dropped with no pattern, and a
/// branch per key was mispredicted often. A key above any cut is of a positive weight
/// (a zero weight's key is 0), so only the key at the cut needs its weight checked.
fn split_at_cut(key: &[u16], weight: &[f64], cut: usize, above: &mut Vec<usize>, at: &mut Vec<usize>) {
    const WIDTH: usize = 32;
    // Keys are below BINS, and a cut at most BINS, so both fit in u16.
    let cut = cut.min(BINS) as u16;
    let mut push = |mut bits: u32, first: usize| {
        while bits != 0 {
            above.push(first + bits.trailing_zeros() as usize);
            bits &= bits - 1;
        }
    };
    let chunks = key.chunks_exact(WIDTH);
    let rest = chunks.remainder();
    for (n, keys) in chunks.enumerate() {
        let (mut greater, mut equal) = (0u32, 0u32);
        for (j, &k) in keys.iter().enumerate() {
            greater |= u32::from(k > cut) << j;
            equal |= u32::from(k == cut) << j;
        }
        push(greater, n * WIDTH);
        while equal != 0 {
            let i = n * WIDTH + equal.trailing_zeros() as usize;
            if weight[i] > 0.0 {
                at.push(i);
            }
            equal &= equal - 1;
        }
    }
    let first = key.len() - rest.len();
    for (i, &k) in (first..).zip(rest) {
        if k > cut {
            above.push(i);
        } else if k == cut && weight[i] > 0.0 {
            at.push(i);
        }
    }
}

/// Merges `extra` into `kept`, both ascending and disjoint, in place from the back: the
/// straddling bin's few indices join thousands already in order, which a sort would
/// compare again.
fn merge_ascending(kept: &mut Vec<usize>, extra: &[usize]) {
    let (mut a, mut b) = (kept.len(), extra.len());
    kept.resize(a + b, 0);
    while b > 0 {
        if a > 0 && kept[a - 1] > extra[b - 1] {
            kept[a + b - 1] = kept[a - 1];
            a -= 1;
        } else {
            kept[a + b - 1] = extra[b - 1];
            b -= 1;
        }
    }
}

/// Buffers reused from pixel to pixel by [`Compressor::select_lanes`].
#[derive(Default)]
pub struct Selection {
    block: Vec<f64>,
    key: Vec<u16>,
    bins: Vec<f64>,
    boundary: Vec<usize>,
    /// Indices joining `kept` from the straddling bin, ascending.
    extra: Vec<usize>,
    noise: noise::NoiseScratch,
}

/// Turns R on the grid into kept wavelet coefficients.
pub struct Compressor {
    pub kernel: Kernel,
    pub grid: LatLong,
    pub rule: Rule,
    norms: Vec<f32>,
    /// The noise-aware rule's gains and S, if it applies.
    denoise: Option<(noise::NoiseGain, f64)>,
}

impl Compressor {
    pub fn new(kernel: Kernel, grid: LatLong, rule: Rule) -> Compressor {
        Compressor { kernel, grid, rule, norms: grid::synthesis_norms(kernel, &grid), denoise: None }
    }

    /// This compressor, dropping first every coefficient within `sigmas` of the noise
    /// that `gain` (measured for this compressor's transform) predicts.
    pub fn denoising(self, gain: noise::NoiseGain, sigmas: f64) -> Compressor {
        Compressor { denoise: Some((gain, sigmas)), ..self }
    }

    /// The full coefficients of R given per channel (`rgb[c]` on the grid, row-major).
    pub fn transform(&self, mut rgb: [Vec<f32>; 3]) -> [Vec<f32>; 3] {
        for ch in &mut rgb {
            grid::forward_2d(self.kernel, &self.grid, ch);
        }
        rgb
    }

    /// [`Compressor::transform`] of a whole tile in place: `data` holds `lanes` functions
    /// side by side (cell i of lane l at `i · lanes + l`, three lanes per pixel), as the
    /// reconstruction writes them.
    pub fn transform_lanes(&self, data: &mut [f32], lanes: usize) {
        grid::forward_2d_lanes(self.kernel, &self.grid, data, grid::Lanes { stride: lanes, first: 0, lanes });
    }

    /// The coefficients that carry anything, largest contribution first, with the squared
    /// contributions: what every rule selects from.
    pub fn rank(&self, coeffs: &[Vec<f32>; 3]) -> Ranking {
        let n = self.grid.len();
        let weight: Vec<f64> = (0..n)
            .map(|i| {
                let e: f64 = coeffs.iter().map(|c| f64::from(c[i]).powi(2)).sum::<f64>() * f64::from(self.norms[i]).powi(2);
                if e.is_finite() {
                    e
                } else {
                    0.0
                }
            })
            .collect();
        let mut order: Vec<usize> = (0..n).filter(|&i| weight[i] > 0.0).collect();
        // A total order (ties by index), so the unstable sort is deterministic.
        order.sort_unstable_by(|&a, &b| weight[b].total_cmp(&weight[a]).then(a.cmp(&b)));
        let energy = order.iter().map(|&i| weight[i]).collect();
        Ranking { order, energy }
    }

    /// Selects from full coefficients by this compressor's rule.
    pub fn select(&self, coeffs: &[Vec<f32>; 3]) -> Sparse {
        self.select_beyond(coeffs, 0.0)
    }

    /// Selects the coefficients of the first `pixels` pixels of a transformed tile (`lanes`
    /// lanes, three per pixel, as [`Compressor::transform_lanes`] has them; any lanes
    /// beyond are padding). The contributions are computed in one pass over the tile, cell
    /// by cell, which keeps its reads sequential. `beyond[j]` (if given) is energy of pixel
    /// j's function that these coefficients do not hold — its specular lobes' — which a
    /// threshold's allowance counts too (see [`Compressor::compress_beyond`]).
    /// `loosened[j]` (if given) is a threshold pixel j may take where it is looser than the
    /// rule's (`auto`'s, by the pixel's held-out error); a rule of K coefficients keeps K.
    pub fn select_lanes(&self, data: &[f32], lanes: usize, pixels: usize, scratch: &mut Selection, beyond: &[f64], loosened: &[f64]) -> Vec<Sparse> {
        let n = self.grid.len();
        debug_assert!(3 * pixels <= lanes);
        let mut weights = std::mem::take(&mut scratch.block);
        weights.resize(pixel_stride(n) * pixels, 0.0);
        match &self.denoise {
            None => contributions_by_pixel(data, lanes, pixels, &self.norms, &mut weights),
            Some((gain, sigmas)) => {
                let noise = gain.of_tile(data, lanes, pixels, *sigmas, &mut scratch.noise);
                denoised_contributions_by_pixel(data, lanes, pixels, &self.norms, &noise, &mut weights);
            }
        }
        let out = (0..pixels)
            .map(|j| {
                let value = |i: usize, c: usize| data[i * lanes + 3 * j + c];
                self.choose(
                    &weights[j * pixel_stride(n)..][..n],
                    value,
                    scratch,
                    beyond.get(j).copied().unwrap_or(0.0),
                    loosened.get(j).copied().unwrap_or(0.0),
                )
            })
            .collect();
        scratch.block = weights;
        out
    }

    /// The rule applied to one pixel's contributions `weight` (coefficient values from
    /// `value(index, channel)`), `beyond` the energy of the pixel's function outside them,
    /// without sorting every coefficient: the same choice as [`Compressor::select_ranked`]
    /// on [`Compressor::rank`] (which the studies use, to try several rules on one
    /// ranking), in time linear in the grid. For a threshold, the contributions are binned
    /// by magnitude (monotone bins: the top bits of their f32 form), whole bins are dropped
    /// from the smallest up while they fit the allowance, and only the bin that straddles it
    /// is sorted. Each bin sums in index order and the total sums the bins, not all in rank
    /// order, so a pixel whose cut falls within rounding of the allowance (about 1e-15 of
    /// its energy) may keep one coefficient more or less than the sorted rule. `loosened`
    /// replaces a threshold that is tighter.
    fn choose(&self, weight: &[f64], value: impl Fn(usize, usize) -> f32, scratch: &mut Selection, beyond: f64, loosened: f64) -> Sparse {
        let n = self.grid.len();
        let Selection { key, bins, boundary, extra, .. } = scratch;
        let kept: Vec<usize> = match self.rule {
            Rule::Coeffs(k) => {
                let mut order: Vec<usize> = (0..n).filter(|&i| weight[i] > 0.0).collect();
                if k < order.len() {
                    order.select_nth_unstable_by(k, |&a, &b| weight[b].total_cmp(&weight[a]).then(a.cmp(&b)));
                    order.truncate(k);
                }
                order.sort_unstable();
                order
            }
            Rule::Threshold(t) => {
                // `bins` is all zeros between pixels: only the bins used are cleared after.
                bins.resize(BINS, 0.0);
                key.clear();
                key.extend(weight.iter().map(|&w| ((w as f32).to_bits() >> BIN_SHIFT) as u16));
                let (mut lo, mut hi) = (BINS, 0);
                for (&w, &k) in weight.iter().zip(key.iter()) {
                    if w > 0.0 {
                        let k = usize::from(k);
                        bins[k] += w;
                        (lo, hi) = (lo.min(k), hi.max(k));
                    }
                }
                // The total from the bins: a sum in the loop above was one chain of
                // additions through every coefficient, which set that loop's pace.
                let total: f64 = if lo <= hi { bins[lo..=hi].iter().sum() } else { 0.0 };
                let t = if loosened < 1.0 { t.max(loosened) } else { t };
                let allowed = t * t * (total + beyond.max(0.0));
                let mut dropped = 0.0;
                let cut = if lo <= hi { lo + straddling(&bins[lo..=hi], &mut dropped, allowed) } else { BINS };
                if lo <= hi {
                    bins[lo..=hi].fill(0.0);
                }
                let mut kept = Vec::new();
                boundary.clear();
                split_at_cut(key, weight, cut, &mut kept, boundary);
                // A crowded straddling bin (the noise floor often is) is binned again by
                // the next bits, so that only the sub-bin that straddles is sorted.
                if boundary.len() > 64 {
                    bins[..BINS].fill(0.0);
                    let sub = |i: usize| (((weight[i] as f32).to_bits() >> (BIN_SHIFT - 12)) & 0xFFF) as usize;
                    for &i in boundary.iter() {
                        bins[sub(i)] += weight[i];
                    }
                    let sub_cut = straddling(bins, &mut dropped, allowed);
                    bins[..BINS].fill(0.0);
                    extra.clear();
                    extra.extend(boundary.iter().copied().filter(|&i| sub(i) > sub_cut));
                    merge_ascending(&mut kept, extra);
                    boundary.retain(|&i| sub(i) == sub_cut);
                }
                // The straddling bin, smallest first (ties: the larger index goes first, as
                // the ranking drops them), dropped one by one while the allowance holds.
                boundary.sort_unstable_by(|&a, &b| weight[a].total_cmp(&weight[b]).then(b.cmp(&a)));
                let mut first_kept = boundary.len();
                for (j, &i) in boundary.iter().enumerate() {
                    if dropped + weight[i] > allowed {
                        first_kept = j;
                        break;
                    }
                    dropped += weight[i];
                }
                if first_kept < boundary.len() {
                    extra.clear();
                    extra.extend_from_slice(&boundary[first_kept..]);
                    extra.sort_unstable();
                    merge_ascending(&mut kept, extra);
                }
                kept
            }
        };
        Sparse { indices: kept.iter().map(|&i| i as u16).collect(), values: kept.iter().flat_map(|&i| [value(i, 0), value(i, 1), value(i, 2)]).collect() }
    }

    /// Selects by `rule` from coefficients already ranked.
    pub fn select_ranked(&self, coeffs: &[Vec<f32>; 3], ranking: &Ranking, rule: Rule) -> Sparse {
        let Ranking { order, energy } = ranking;
        let keep = match rule {
            Rule::Coeffs(k) => k.min(order.len()),
            Rule::Threshold(t) => {
                let total: f64 = energy.iter().sum();
                let allowed = t * t * total;
                // Drop from the smallest up while the dropped energy stays allowed.
                let mut dropped = 0.0;
                let mut keep = order.len();
                while keep > 0 && dropped + energy[keep - 1] <= allowed {
                    dropped += energy[keep - 1];
                    keep -= 1;
                }
                keep
            }
        };
        let mut kept: Vec<usize> = order[..keep].to_vec();
        kept.sort_unstable();
        Sparse { indices: kept.iter().map(|&i| i as u16).collect(), values: kept.iter().flat_map(|&i| [coeffs[0][i], coeffs[1][i], coeffs[2][i]]).collect() }
    }

    /// Transform and select.
    pub fn compress(&self, rgb: [Vec<f32>; 3]) -> Sparse {
        self.select(&self.transform(rgb))
    }

    /// [`Compressor::compress`] of the smooth part of a function whose specular lobes are
    /// kept apart and hold `beyond` more energy on the grid: a threshold's allowance is
    /// the rule's share of the whole function, lobes included, as it would be for the
    /// pixel without lobes. (Against the smooth part alone, a pixel whose lobe took its
    /// highlight would keep more coefficients for the same error in its relit frames.)
    pub fn compress_beyond(&self, rgb: [Vec<f32>; 3], beyond: f64) -> Sparse {
        self.select_beyond(&self.transform(rgb), beyond)
    }

    /// [`Compressor::select`] with `beyond` more energy kept apart, as
    /// [`Compressor::compress_beyond`] counts it.
    pub fn select_beyond(&self, coeffs: &[Vec<f32>; 3], beyond: f64) -> Sparse {
        // One pixel is a tile of three lanes: one way of selecting, the noise-aware rule's
        // product form included.
        let tile: Vec<f32> = (0..self.grid.len()).flat_map(|i| [coeffs[0][i], coeffs[1][i], coeffs[2][i]]).collect();
        self.select_lanes(&tile, 3, 1, &mut Selection::default(), &[beyond], &[]).pop().unwrap_or_default()
    }

    /// R on the grid from kept coefficients (for errors and tests).
    pub fn decompress(&self, sparse: &Sparse) -> [Vec<f32>; 3] {
        let mut out = [vec![0f32; self.grid.len()], vec![0f32; self.grid.len()], vec![0f32; self.grid.len()]];
        for (k, &i) in sparse.indices.iter().enumerate() {
            for (c, ch) in out.iter_mut().enumerate() {
                ch[i as usize] = sparse.values[3 * k + c];
            }
        }
        for ch in &mut out {
            grid::inverse_2d(self.kernel, &self.grid, ch);
        }
        out
    }
}

/// Kept coefficient values in memory, RGB interleaved: f16 (as files store them by
/// default; half the memory traffic of relighting), each pixel's against its scale as in
/// the file ([`file::f16_scaled`]), or f32.
#[derive(Debug, Clone)]
pub enum Values {
    F16 {
        values: Vec<half::f16>,
        /// One per pixel: a stored value times its pixel's scale is the coefficient.
        scales: Vec<f32>,
    },
    F32(Vec<f32>),
}

/// A whole field in memory, as relighting reads it: per pixel, a run of kept coefficients.
#[derive(Debug, Clone)]
pub struct Field {
    pub width: usize,
    pub height: usize,
    /// `offsets[p]..offsets[p+1]` are pixel p's entries.
    pub offsets: Vec<usize>,
    pub indices: Vec<u16>,
    /// Three per entry.
    pub values: Values,
    /// The specular lobes of a field with them (`process --lobes`): (image pixel, lobe),
    /// by pixel.
    pub lobes: Vec<(usize, crate::recon::lobe::Lobe)>,
}

impl Field {
    pub fn new(width: usize, height: usize, precision: file::Precision) -> Field {
        // q9 values are kept as the file's decode to (f16 could not hold every one).
        let values = match precision {
            file::Precision::F16 => Values::F16 { values: Vec::new(), scales: Vec::new() },
            file::Precision::F32 | file::Precision::Q9 => Values::F32(Vec::new()),
        };
        Field { width, height, offsets: vec![0], indices: Vec::new(), values, lobes: Vec::new() }
    }

    pub fn push(&mut self, pixel: &Sparse) {
        self.indices.extend_from_slice(&pixel.indices);
        match &mut self.values {
            Values::F16 { values, scales } => {
                let (scale, stored) = file::f16_scaled(&pixel.values);
                values.extend(stored);
                scales.push(scale);
            }
            Values::F32(v) => v.extend_from_slice(&pixel.values),
        }
        self.offsets.push(self.indices.len());
    }

    pub fn pixels(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// Pixel p's kept coefficients (an f16 value times its pixel's scale).
    pub fn pixel(&self, p: usize) -> Sparse {
        let (a, b) = (self.offsets[p], self.offsets[p + 1]);
        let values = match &self.values {
            Values::F16 { values, scales } => values[3 * a..3 * b].iter().map(|v| v.to_f32() * scales[p]).collect(),
            Values::F32(v) => v[3 * a..3 * b].to_vec(),
        };
        Sparse { indices: self.indices[a..b].to_vec(), values }
    }

    /// Bytes per pixel of this field's tiles in a field file of its precision, each tile
    /// as the file lays it out (header and table aside: a few bytes per tile).
    pub fn bytes_per_pixel(&self) -> f64 {
        let precision = match self.values {
            Values::F16 { .. } => file::Precision::F16,
            Values::F32(_) => file::Precision::F32,
        };
        let tiles: Vec<usize> = (0..self.pixels()).step_by(TILE_PIXELS).collect();
        let bytes: usize = tiles
            .par_iter()
            .map(|&first| {
                let pixels: Vec<Sparse> = (first..(first + TILE_PIXELS).min(self.pixels())).map(|p| self.pixel(p)).collect();
                tile_size(&pixels, precision)
            })
            .sum();
        bytes as f64 / self.pixels().max(1) as f64
    }

    /// Average kept coefficients per pixel.
    pub fn average_coefficients(&self) -> f64 {
        self.indices.len() as f64 / self.pixels().max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lobe(grid: &LatLong) -> [Vec<f32>; 3] {
        let n = reflectrig_core::sphere::direction_from_az_el(0.7, 0.9);
        let v: Vec<f32> = (0..grid.len())
            .map(|i| {
                let d = grid.direction(i / grid.cols, i % grid.cols);
                (reflectrig_core::sphere::dot(d, n).max(0.0).powi(20) + 0.1 * d[2]) as f32
            })
            .collect();
        [v.clone(), v.iter().map(|x| 0.5 * x).collect(), v.iter().map(|x| 0.25 * x).collect()]
    }

    fn relative_l2(grid: &LatLong, a: &[f32], b: &[f32]) -> f64 {
        let (mut num, mut den) = (0.0, 0.0);
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            let w = grid.solid_angle(i / grid.cols);
            num += w * f64::from(x - y).powi(2);
            den += w * f64::from(*x).powi(2);
        }
        (num / den).sqrt()
    }

    proptest::proptest! {
        #[test]
        fn merging_two_disjoint_ascending_lists_gives_their_sorted_union(set in proptest::collection::btree_map(0usize..5000, proptest::bool::ANY, 0..300)) {
            let (mut kept, extra): (Vec<usize>, Vec<usize>) = {
                let (a, b): (Vec<_>, Vec<_>) = set.iter().partition(|(_, &to_kept)| to_kept);
                (a.into_iter().map(|(&i, _)| i).collect(), b.into_iter().map(|(&i, _)| i).collect())
            };
            merge_ascending(&mut kept, &extra);
            proptest::prop_assert_eq!(kept, set.keys().copied().collect::<Vec<_>>());
        }

        #[test]
        fn splitting_at_the_cut_finds_what_a_scan_of_every_key_finds(
            weights in proptest::collection::vec(proptest::prop_oneof![proptest::strategy::Just(0.0f64), 1e-300f64..1e-40, 1e-12f64..1e3], 0..200),
            cut in 0usize..=BINS,
            cut_at_a_key in proptest::arbitrary::any::<proptest::sample::Index>(),
        ) {
            // Lengths around the 32-key masks, zero weights (key 0), and weights too small
            // for f32 (positive, yet key 0 as well); the cut anywhere, or at a key.
            let key: Vec<u16> = weights.iter().map(|&w| ((w as f32).to_bits() >> BIN_SHIFT) as u16).collect();
            let cut = if cut % 2 == 0 && !key.is_empty() { usize::from(key[cut_at_a_key.index(key.len())]) } else { cut };
            let (mut above, mut at) = (Vec::new(), Vec::new());
            split_at_cut(&key, &weights, cut, &mut above, &mut at);
            let scan = |keep: &dyn Fn(usize) -> bool| (0..key.len()).filter(|&i| weights[i] > 0.0 && keep(i)).collect::<Vec<_>>();
            proptest::prop_assert_eq!(above, scan(&|i| usize::from(key[i]) > cut));
            proptest::prop_assert_eq!(at, scan(&|i| usize::from(key[i]) == cut));
        }
    }

    /// Magnitudes from subnormal to near f32's largest, and zero.
    fn magnitude() -> impl proptest::strategy::Strategy<Value = f32> {
        proptest::prop_oneof![proptest::strategy::Just(0.0f32), 1e-44f32..1e-36, 1e-3f32..1e3, 1e30f32..3e38]
    }

    proptest::proptest! {
        /// The product form and its margin: channels without noise, gains of zero, a tiny
        /// S, and S within rounding of a coefficient's z² (pixel 0's in cell `near`), all
        /// dropped as the divisions drop them.
        #[test]
        fn the_denoised_contributions_drop_what_the_divisions_drop(
            cells in proptest::collection::vec((magnitude(), proptest::collection::vec((magnitude(), proptest::bool::ANY), 9)), 1..40),
            sigma in proptest::collection::vec([magnitude(), magnitude(), magnitude()], 3),
            sigmas in proptest::prop_oneof![0.5f64..100.0, 1e-170f64..1e-95],
            near in proptest::option::of((proptest::arbitrary::any::<proptest::sample::Index>(), -4e-16f64..4e-16)),
        ) {
            let (pixels, lanes) = (3, 10);
            let gain = noise::NoiseGain::new(cells.iter().map(|c| c.0).collect(), Vec::new());
            let mut data = vec![0f32; cells.len() * lanes];
            for (k, (_, values)) in cells.iter().enumerate() {
                for (l, &(v, negative)) in values.iter().enumerate() {
                    data[k * lanes + l] = if negative { -v } else { v };
                }
            }
            let mut sigmas = sigmas;
            if let Some((cell, delta)) = near {
                let k = cell.index(cells.len());
                let z2: f64 = (0..3).map(|c| (f64::from(data[k * lanes + c]) / (f64::from(sigma[0][c]) * f64::from(cells[k].0))).powi(2)).sum();
                if z2.is_finite() && z2 > 0.0 {
                    sigmas = (z2 / 3.0).sqrt() * (1.0 + delta);
                }
            }
            let norms = vec![1f32; cells.len()];
            let mut weights = vec![f64::NAN; pixel_stride(cells.len()) * pixels];
            denoised_contributions_by_pixel(&data, lanes, pixels, &norms, &gain.tile_noise(sigma.clone(), sigmas), &mut weights);
            for k in 0..cells.len() {
                for j in 0..pixels {
                    let rgb = [data[k * lanes + 3 * j], data[k * lanes + 3 * j + 1], data[k * lanes + 3 * j + 2]];
                    let w = contribution(rgb[0], rgb[1], rgb[2], 1.0);
                    let want = if w > 0.0 && !gain.clear(k, rgb, sigma[j], sigmas) { 0.0 } else { w };
                    proptest::prop_assert_eq!(weights[j * pixel_stride(cells.len()) + k].to_bits(), want.to_bits(), "cell {} pixel {}: {:?}", k, j, rgb);
                }
            }
        }
    }

    #[test]
    fn the_error_falls_as_more_coefficients_are_kept_for_every_basis() {
        let grid = LatLong::RIG;
        let r = lobe(&grid);
        for kernel in Kernel::ALL {
            let mut last = f64::INFINITY;
            for k in [64, 128, 256, 512, 1024, 4096] {
                let c = Compressor::new(kernel, grid, Rule::Coeffs(k));
                let s = c.compress(r.clone());
                assert_eq!(s.indices.len(), k);
                let e = relative_l2(&grid, &r[0], &c.decompress(&s)[0]);
                assert!(e < last, "{kernel:?} K={k}: {e} after {last}");
                last = e;
            }
            let all = Compressor::new(kernel, grid, Rule::Coeffs(grid.len()));
            assert!(relative_l2(&grid, &r[0], &all.decompress(&all.compress(r.clone()))[0]) < 1e-5);
        }
    }

    #[test]
    fn energy_kept_apart_widens_a_thresholds_allowance_by_its_share_of_the_whole() {
        let grid = LatLong::RIG;
        let r = lobe(&grid);
        // In the solid-angle-weighted norm that the selection measures.
        let energy: f64 = r.iter().map(|ch| ch.iter().enumerate().map(|(i, &v)| grid.solid_angle(i / grid.cols) * f64::from(v).powi(2)).sum::<f64>()).sum();
        // Haar: orthogonal up to per-band scale, so the coefficients' energy is the grid's.
        let c = Compressor::new(Kernel::Haar, grid, Rule::Threshold(0.002));
        // Nothing apart: the same choice as compress.
        assert_eq!(c.compress_beyond(r.clone(), 0.0), c.compress(r.clone()));
        // Three times the energy apart: the allowance of a function twice as large in norm.
        let apart = c.compress_beyond(r.clone(), 3.0 * energy);
        let wider = Compressor::new(Kernel::Haar, grid, Rule::Threshold(0.004)).compress(r.clone());
        assert!(apart.indices.len() < c.compress(r.clone()).indices.len());
        assert!(apart.indices.len().abs_diff(wider.indices.len()) <= wider.indices.len() / 50, "{} against {}", apart.indices.len(), wider.indices.len());
        // A rule of a count ignores it.
        let k = Compressor::new(Kernel::Cdf97, grid, Rule::Coeffs(100));
        assert_eq!(k.compress_beyond(r.clone(), 3.0 * energy).indices.len(), 100);
    }

    #[test]
    fn the_threshold_rule_keeps_the_estimated_error_under_its_bound() {
        let grid = LatLong::RIG;
        let r = lobe(&grid);
        let haar = Compressor::new(Kernel::Haar, grid, Rule::Threshold(0.01));
        let s = haar.compress(r.clone());
        // Haar here is orthogonal up to per-band scale, so the estimate is close to exact.
        let e = relative_l2(&grid, &r[0], &haar.decompress(&s)[0]);
        assert!(e < 0.0105, "haar at 1 %: {e}");
        for kernel in Kernel::ALL {
            let loose = Compressor::new(kernel, grid, Rule::Threshold(0.05)).compress(r.clone()).indices.len();
            let tight = Compressor::new(kernel, grid, Rule::Threshold(0.002)).compress(r.clone()).indices.len();
            assert!(loose < tight, "{kernel:?}: {loose} at 5 %, {tight} at 0.2 %");
        }
    }

    #[test]
    fn the_binned_selection_keeps_what_the_sorted_ranking_keeps() {
        let grid = LatLong::RIG;
        let r = lobe(&grid);
        // A lobe, a noise floor of many near-equal tiny values, exact ties, and NaN.
        let mut noisy = r.clone();
        for (i, v) in noisy.iter_mut().flat_map(|c| c.iter_mut()).enumerate() {
            *v += 1e-4 * (((i * 7919) % 997) as f32 / 997.0 - 0.5);
        }
        let ties = [vec![1.0f32; grid.len()], vec![0.5; grid.len()], vec![0.25; grid.len()]];
        let mut nan = r.clone();
        nan[1][77] = f32::NAN;
        for input in [r, noisy, ties, nan] {
            for kernel in Kernel::ALL {
                for rule in [Rule::Threshold(0.002), Rule::Threshold(0.05), Rule::Threshold(0.3), Rule::Coeffs(1), Rule::Coeffs(481), Rule::Coeffs(grid.len())]
                {
                    let c = Compressor::new(kernel, grid, rule);
                    let coeffs = c.transform(input.clone());
                    let sorted = c.select_ranked(&coeffs, &c.rank(&coeffs), rule);
                    assert_eq!(c.select(&coeffs).indices, sorted.indices, "{kernel:?} {rule:?}");
                    // The tile form, with the pixel among others and a padding pixel after
                    // them (which is not selected), agrees too.
                    let lanes = 9;
                    let mut tile = vec![0f32; grid.len() * lanes];
                    for i in 0..grid.len() {
                        for ch in 0..3 {
                            tile[i * lanes + 3 + ch] = coeffs[ch][i];
                            tile[i * lanes + ch] = 0.5 * coeffs[ch][grid.len() - 1 - i];
                            tile[i * lanes + 6 + ch] = 2.0 * coeffs[ch][i];
                        }
                    }
                    let both = c.select_lanes(&tile, lanes, 2, &mut Selection::default(), &[], &[]);
                    assert_eq!(both.len(), 2, "{kernel:?} {rule:?}: the padding pixel was selected");
                    assert_eq!(both[1], c.select(&coeffs), "{kernel:?} {rule:?}: the tile's second pixel");
                }
            }
        }
    }

    #[test]
    fn a_loosened_threshold_replaces_only_a_tighter_rule_and_never_a_number_of_coefficients() {
        let grid = LatLong::RIG;
        let r = lobe(&grid);
        let lanes = 9;
        let tile_of = |c: &Compressor| {
            let coeffs = c.transform(r.clone());
            let mut tile = vec![0f32; grid.len() * lanes];
            for i in 0..grid.len() {
                for p in 0..3 {
                    for ch in 0..3 {
                        tile[i * lanes + 3 * p + ch] = coeffs[ch][i];
                    }
                }
            }
            (coeffs, tile)
        };
        let c = Compressor::new(Kernel::Cdf97, grid, Rule::Threshold(0.002));
        let (coeffs, tile) = tile_of(&c);
        // Pixel 0 as the rule has it, pixel 1 loosened to 5 %, pixel 2 "loosened" to less
        // than the rule, and NaN and 1 (which would drop everything) are ignored.
        let got = c.select_lanes(&tile, lanes, 3, &mut Selection::default(), &[], &[0.0, 0.05, 0.001]);
        let at = |t: f64| Compressor::new(Kernel::Cdf97, grid, Rule::Threshold(t)).select(&coeffs);
        assert_eq!((&got[0], &got[1], &got[2]), (&at(0.002), &at(0.05), &at(0.002)));
        assert!(got[1].indices.len() < got[0].indices.len());
        let ignored = c.select_lanes(&tile, lanes, 2, &mut Selection::default(), &[], &[f64::NAN, 1.0]);
        assert_eq!((&ignored[0], &ignored[1]), (&at(0.002), &at(0.002)));
        let k = Compressor::new(Kernel::Cdf97, grid, Rule::Coeffs(100));
        let (_, tile) = tile_of(&k);
        let kept = k.select_lanes(&tile, lanes, 1, &mut Selection::default(), &[], &[0.05]);
        assert_eq!(kept[0].indices.len(), 100);
    }

    #[test]
    fn the_lane_transform_gives_each_lane_the_bits_of_the_lone_transform() {
        let grid = LatLong::RIG;
        let r = lobe(&grid);
        for kernel in Kernel::ALL {
            let c = Compressor::new(kernel, grid, Rule::Coeffs(64));
            let alone = c.transform(r.clone());
            // 53 lanes: groups of 48, 4 and 1 all run.
            let lanes = 53;
            let mut tile = vec![0f32; grid.len() * lanes];
            for i in 0..grid.len() {
                for l in 0..lanes {
                    tile[i * lanes + l] = r[l % 3][i] * (1.0 + l as f32 / 3.0).floor();
                }
            }
            c.transform_lanes(&mut tile, lanes);
            for l in [0, 1, 2, 47, 48, 51, 52] {
                let scale = (1.0 + l as f32 / 3.0).floor();
                let mut lone = r[l % 3].iter().map(|v| v * scale).collect::<Vec<f32>>();
                grid::forward_2d(kernel, &grid, &mut lone);
                assert!((0..grid.len()).all(|i| tile[i * lanes + l].to_bits() == lone[i].to_bits()), "{kernel:?} lane {l}");
            }
            assert!((0..grid.len()).all(|i| tile[i * lanes].to_bits() == alone[0][i].to_bits()));
        }
    }

    #[test]
    fn a_zero_pixel_keeps_nothing_and_decompresses_to_zero() {
        let grid = LatLong::RIG;
        let c = Compressor::new(Kernel::Cdf97, grid, Rule::Threshold(0.001));
        let s = c.compress([vec![0.0; grid.len()], vec![0.0; grid.len()], vec![0.0; grid.len()]]);
        assert!(s.indices.is_empty());
        assert!(c.decompress(&s).iter().flatten().all(|&v| v == 0.0));
    }
}
