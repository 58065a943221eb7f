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
    /// Already-invalid samples (clipped) stay invalid. Returns, per sample, how many
    /// pixels it holds a non-finite value for: what only a damaged file or import holds,
    /// and the reader says.
    ///
    /// In parallel (a band's stack is hundreds of MB, and this ran on one core while the
    /// other waited): each pixel's largest value a run of pixels per task, then the marks
    /// a sample per task.
    pub fn validate(&mut self) -> Vec<usize> {
        /// Pixels per task of the first pass: a run of each sample's row.
        const RUN: usize = 1024;
        let (n, p) = (self.samples(), self.pixels);
        if p == 0 {
            return vec![0; n];
        }
        let values = &self.values;
        let mut largest = vec![0f32; p];
        largest.par_chunks_mut(RUN).enumerate().for_each(|(r, largest)| {
            let (a, b) = (r * RUN, r * RUN + largest.len());
            for s in 0..n {
                for (l, rgb) in largest.iter_mut().zip(values[(s * p + a) * 3..(s * p + b) * 3].chunks_exact(3)) {
                    for &v in rgb {
                        if v.is_finite() {
                            *l = l.max(v);
                        }
                    }
                }
            }
        });
        self.valid
            .par_chunks_mut(p)
            .zip(self.values.par_chunks(3 * p))
            .map(|(valid, row)| {
                let mut non_finite = 0;
                for ((ok, rgb), &l) in valid.iter_mut().zip(row.chunks_exact(3)).zip(&largest) {
                    let finite = rgb.iter().all(|v| v.is_finite());
                    non_finite += usize::from(!finite);
                    if !finite || rgb.iter().any(|v| *v < -NEGATIVE_NOISE * l) {
                        *ok = false;
                    }
                }
                non_finite
            })
            .collect()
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
                    Err(e) if e.cannot_take_directions() => None,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_marks_each_bad_sample_by_its_own_pixels_largest_across_runs_of_pixels() {
        // More pixels than one task's run, and not a multiple of it.
        let (n, p) = (7, 2 * 1024 + 37);
        let mut values: Vec<f32> = (0..n * p * 3).map(|i| ((i * 7919) % 1000) as f32 / 100.0).collect();
        let mut bad = Vec::new();
        for (k, &px) in [0, 1023, 1024, 1500, 2047, 2048, p - 1].iter().enumerate() {
            let s = k % n;
            let i = (s * p + px) * 3 + k % 3;
            values[i] = match k % 3 {
                0 => f32::NAN,
                1 => f32::NEG_INFINITY,
                // Beyond the noise: this pixel's largest is at most 9.99.
                _ => -1.0,
            };
            bad.push(s * p + px);
        }
        // Within the noise of a pixel whose largest is near 10: kept.
        let (s, px) = (3, 1800);
        values[(s * p + px) * 3] = 0.0;
        values[(s * p + px) * 3 + 1] = -0.01;
        // A dim pixel (largest 0.01) in the second run: the same -0.01 is beyond its noise,
        // and -0.0004 within it.
        for s in 0..n {
            values[(s * p + 1100) * 3..(s * p + 1100) * 3 + 3].fill(0.01);
        }
        values[(2 * p + 1100) * 3 + 1] = -0.01;
        bad.push(2 * p + 1100);
        values[(4 * p + 1100) * 3] = -0.0004;
        let mut valid = vec![true; n * p];
        // Clipped stays invalid.
        valid[5 * p + 77] = false;
        bad.push(5 * p + 77);
        let mut stack = SampleStack { directions: vec![[0.0, 0.0, 1.0]; n], pixels: p, values, valid };
        stack.validate();
        let invalid: Vec<usize> = (0..n * p).filter(|&i| !stack.valid[i]).collect();
        bad.sort_unstable();
        assert_eq!(invalid, bad);
    }
}
