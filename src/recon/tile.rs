//! Applying a method to many pixels: the samples of a capture as one stack, split into
//! tiles of pixels, each tile through the shared operator in parallel (rayon).
//!
//! A pixel with a sample of its own to leave out (clipped in every exposure, NaN, infinite
//! or negative beyond noise) is reconstructed alone from its valid samples, so that a
//! highlight in one pixel does not change any other. Operators for those are built once per
//! distinct set of left-out samples within a tile. A method that needs every sample (the
//! wavelet lattice) gets the missing ones filled by linear interpolation of the valid ones.

use std::collections::HashMap;
use std::ops::Range;

use rayon::prelude::*;

use super::{linear::Linear, zoh::ZeroOrderHold, Operator, ReconError, Reconstruction, Target};

/// A negative sample counts as noise down to this fraction of the pixel's largest sample.
pub const NEGATIVE_NOISE: f32 = 0.05;

/// The samples of a set of pixels: `values[(sample · pixels + pixel) · 3 + channel]`.
#[derive(Debug, Clone)]
pub struct SampleStack {
    /// The direction of each sample (unit vectors, object frame).
    pub directions: Vec<[f64; 3]>,
    pub pixels: usize,
    pub values: Vec<f32>,
    /// `valid[sample · pixels + pixel]`.
    pub valid: Vec<bool>,
}

impl SampleStack {
    pub fn samples(&self) -> usize {
        self.directions.len()
    }

    pub fn rgb(&self, sample: usize, pixel: usize) -> [f32; 3] {
        let i = (sample * self.pixels + pixel) * 3;
        [self.values[i], self.values[i + 1], self.values[i + 2]]
    }

    /// Marks as invalid what no method may use: non-finite values, and negatives beyond
    /// noise (relative to the pixel's largest finite sample, so scale does not matter).
    /// Already-invalid samples (clipped) stay invalid.
    pub fn validate(&mut self) {
        let (n, p) = (self.samples(), self.pixels);
        let mut largest = vec![0f32; p];
        for s in 0..n {
            for (px, l) in largest.iter_mut().enumerate() {
                for v in self.rgb(s, px) {
                    if v.is_finite() {
                        *l = l.max(v);
                    }
                }
            }
        }
        for s in 0..n {
            for (px, &l) in largest.iter().enumerate() {
                let rgb = self.rgb(s, px);
                if rgb.iter().any(|v| !v.is_finite() || *v < -NEGATIVE_NOISE * l) {
                    self.valid[s * p + px] = false;
                }
            }
        }
    }

    /// The stack of only `samples`, in that order.
    pub fn select(&self, samples: &[usize]) -> SampleStack {
        let p = self.pixels;
        let mut values = Vec::with_capacity(samples.len() * p * 3);
        let mut valid = Vec::with_capacity(samples.len() * p);
        for &s in samples {
            values.extend_from_slice(&self.values[s * p * 3..(s + 1) * p * 3]);
            valid.extend_from_slice(&self.valid[s * p..(s + 1) * p]);
        }
        SampleStack { directions: samples.iter().map(|&s| self.directions[s]).collect(), pixels: p, values, valid }
    }

    /// A stack of some of this one's pixels (indices into it), in their order.
    pub fn gather(&self, pixels: &[usize]) -> SampleStack {
        let p = self.pixels;
        let mut values = Vec::with_capacity(self.samples() * pixels.len() * 3);
        let mut valid = Vec::with_capacity(self.samples() * pixels.len());
        for s in 0..self.samples() {
            for &px in pixels {
                values.extend_from_slice(&self.values[(s * p + px) * 3..(s * p + px) * 3 + 3]);
                valid.push(self.valid[s * p + px]);
            }
        }
        SampleStack { directions: self.directions.clone(), pixels: pixels.len(), values, valid }
    }

    /// Whether each pixel of `range` has every sample valid, in one pass over the samples.
    pub fn whole(&self, range: Range<usize>) -> Vec<bool> {
        let mut whole = vec![true; range.len()];
        for s in 0..self.samples() {
            for (w, &v) in whole.iter_mut().zip(&self.valid[s * self.pixels + range.start..s * self.pixels + range.end]) {
                *w &= v;
            }
        }
        whole
    }

    /// The tile of pixels `range` as operator input (`samples × 3·len`), invalid values as 0.
    pub fn tile(&self, range: Range<usize>) -> Vec<f32> {
        self.tile_in(range.clone(), 3 * range.len())
    }

    /// [`SampleStack::tile`] in `lanes` lanes (at least the range's), the extra ones zero:
    /// see [`padded_lanes`].
    pub fn tile_in(&self, range: Range<usize>, lanes: usize) -> Vec<f32> {
        let (p, len) = (self.pixels, range.len());
        debug_assert!(lanes >= 3 * len);
        let mut out = vec![0f32; self.samples() * lanes];
        for s in 0..self.samples() {
            let src = &self.values[(s * p + range.start) * 3..(s * p + range.end) * 3];
            let dst = &mut out[s * lanes..s * lanes + len * 3];
            let valid = &self.valid[s * p + range.start..s * p + range.end];
            for ((d, v), &ok) in dst.chunks_exact_mut(3).zip(src.chunks_exact(3)).zip(valid) {
                if ok {
                    d.copy_from_slice(v);
                }
            }
        }
        out
    }
}

/// Pixels per tile so that a tile's output stays around a few MB (cache-friendly), and a
/// multiple of 16 so that the lanes (3 per pixel) split into the operators' 16-lane chunks.
pub fn tile_pixels(outputs: usize) -> usize {
    ((1_000_000 / (outputs * 3).max(1)).clamp(16, 64) / 16) * 16
}

/// The lanes a block of `pixels` is processed in: the next whole tile of 16 pixels (48
/// lanes), the extra lanes zero. The operators, the fit and the transform run 48 lanes at
/// a time, then narrower groups, down to one lane at a time, several times slower per
/// lane; a block of a few pixels (the last of an image tile's object pixels, or the pixels
/// `auto` keeps at the full depth) would spend most of its time there. Each lane's
/// arithmetic is the same in any group, so the padding changes no value.
pub fn padded_lanes(pixels: usize) -> usize {
    3 * pixels.next_multiple_of(16)
}

/// A tile's result (`cells × 3·pixels`, lanes interleaved) split per pixel into its three
/// channels, each `cells` long.
pub fn pixel_channels(out: &[f32], pixels: usize, cells: usize) -> Vec<[Vec<f32>; 3]> {
    let lanes = pixels * 3;
    (0..pixels).map(|i| std::array::from_fn(|c| (0..cells).map(|m| out[m * lanes + 3 * i + c]).collect())).collect()
}

/// Reconstructs every pixel of `stack` at `target` and hands each tile's result
/// (`target.len() × 3·tile`, row-major) to `visit`, in parallel; returns what `visit`
/// returned, in tile order, and how many pixels fell back to a per-pixel operator.
pub fn for_each_tile<T: Send>(
    method: &dyn Reconstruction,
    stack: &SampleStack,
    target: &Target,
    visit: impl Fn(Range<usize>, &[f32]) -> T + Sync,
) -> Result<(Vec<T>, usize), ReconError> {
    let shared = method.operator(&stack.directions, target)?;
    apply_tiles(method, shared.as_ref(), stack, target, visit)
}

/// [`for_each_tile`] with the shared operator already built (`method`'s, for `stack`'s
/// directions and `target`); `method` builds the per-pixel ones.
pub fn apply_tiles<T: Send>(
    method: &dyn Reconstruction,
    shared: &dyn Operator,
    stack: &SampleStack,
    target: &Target,
    visit: impl Fn(Range<usize>, &[f32]) -> T + Sync,
) -> Result<(Vec<T>, usize), ReconError> {
    let tile = tile_pixels(target.len());
    let tiles: Vec<Range<usize>> = (0..stack.pixels.div_ceil(tile)).map(|t| t * tile..((t + 1) * tile).min(stack.pixels)).collect();
    let results: Result<Vec<(T, usize)>, ReconError> = tiles
        .into_par_iter()
        .map(|range| {
            let (out, fallbacks) = reconstruct_tile(method, shared, stack, target, range.clone())?;
            Ok((visit(range, &out), fallbacks))
        })
        .collect();
    let results = results?;
    let fallbacks = results.iter().map(|r| r.1).sum();
    Ok((results.into_iter().map(|r| r.0).collect(), fallbacks))
}

/// One tile through the shared operator, then its pixels with invalid samples one by one.
pub fn reconstruct_tile(
    method: &dyn Reconstruction,
    shared: &dyn Operator,
    stack: &SampleStack,
    target: &Target,
    range: Range<usize>,
) -> Result<(Vec<f32>, usize), ReconError> {
    let mut out = Vec::new();
    let fallbacks = reconstruct_tile_into(method, shared, stack, target, range.clone(), 3 * range.len(), &mut out)?;
    Ok((out, fallbacks))
}

/// [`reconstruct_tile`] into `out` (resized to `target.len() × lanes`, `lanes` at least
/// the tile's, the extra ones from zero samples: see [`padded_lanes`]), so that a caller
/// going through many tiles reuses one buffer; returns the pixels that fell back.
pub fn reconstruct_tile_into(
    method: &dyn Reconstruction,
    shared: &dyn Operator,
    stack: &SampleStack,
    target: &Target,
    range: Range<usize>,
    lanes: usize,
    out: &mut Vec<f32>,
) -> Result<usize, ReconError> {
    let input = stack.tile_in(range.clone(), lanes);
    // Every operator writes all of its output, so what a reused buffer held is overwritten.
    out.resize(target.len() * lanes, 0.0);
    shared.apply(&input, lanes, out);
    let n = stack.samples();
    let mut cache: HashMap<Vec<bool>, Option<Box<dyn Operator>>> = HashMap::new();
    let mut fallbacks = 0;
    let whole = stack.whole(range.clone());
    for (i, px) in range.clone().enumerate() {
        if whole[i] {
            continue;
        }
        let mask: Vec<bool> = (0..n).map(|s| stack.valid[s * stack.pixels + px]).collect();
        fallbacks += 1;
        let kept: Vec<usize> = (0..n).filter(|&s| mask[s]).collect();
        let values: Vec<f32> = kept.iter().flat_map(|&s| stack.rgb(s, px)).collect();
        let dirs: Vec<[f64; 3]> = kept.iter().map(|&s| stack.directions[s]).collect();
        let mut single = vec![0f32; target.len() * 3];
        if !kept.is_empty() {
            if !cache.contains_key(&mask) {
                let op = match method.operator(&dirs, target) {
                    Ok(op) => Some(op),
                    Err(ReconError::Irregular { .. } | ReconError::TooFewSamples { .. } | ReconError::Undetermined { .. }) => None,
                    Err(e) => return Err(e),
                };
                cache.insert(mask.clone(), op);
            }
            match cache.get(&mask).and_then(|o| o.as_ref()) {
                Some(op) => op.apply(&values, 3, &mut single),
                None => {
                    // Fill the left-out samples from the kept ones, then the shared operator.
                    let all = Target::Points(stack.directions.clone());
                    let fill = if dirs.len() >= 3 { Linear.operator(&dirs, &all) } else { ZeroOrderHold.operator(&dirs, &all) }?;
                    let mut filled = vec![0f32; n * 3];
                    fill.apply(&values, 3, &mut filled);
                    shared.apply(&filled, 3, &mut single);
                }
            }
        }
        for (m, v) in single.chunks_exact(3).enumerate() {
            out[m * lanes + i * 3..m * lanes + i * 3 + 3].copy_from_slice(v);
        }
    }
    Ok(fallbacks)
}
