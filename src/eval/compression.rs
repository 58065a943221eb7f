//! The compression study (paper §5.2, figures 9, 10 and 12): for each wavelet basis,
//! selection rule and stored precision ([`PRECISIONS`]), how far the relit images of a
//! rotating light sliver move from the uncompressed reconstruction's (the compression's
//! own error) and from the simulator's ground truth, beside the coefficients, bytes and
//! relighting time it costs. Each setting is encoded as a field file's tiles and relit
//! from them as `relight --cut 0` does, so that bytes and errors are the file's.
//!
//! Errors are over the space-time images: every column of the relit image over the
//! frames (figure 12). Relative L2, and relative Sobolev H1, which adds the differences
//! down the column and from frame to frame (periodic), so that flicker under the moving
//! light counts.

use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::dataset::read::TILE_PIXELS;
use crate::field::by_coefficient;
use crate::field::file::{Header, Precision};
use crate::field::mapped::MappedField;
use crate::field::{Compressor, Rule, Sparse};
use crate::relight::{mapped::relight_mapped, project};
use crate::wavelet::Kernel;
use reflectrig_core::sphere::LatLong;

/// A relit video: frames × (width · height) RGB.
pub type Video = Vec<Vec<[f32; 3]>>;

/// The K values and thresholds of the study.
pub const COEFFS: [usize; 6] = [64, 128, 256, 512, 1024, 4096];
pub const THRESHOLDS: [f64; 4] = [0.001, 0.002, 0.005, 0.01];
/// The noise-aware rule's S of the study's denoised rows (`--denoise S` with each threshold).
pub const DENOISE: f64 = 2.0;
/// The stored precisions of the study: the default, and the smaller one.
pub const PRECISIONS: [Precision; 2] = [Precision::F16, Precision::Q9];

/// One line of the study.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub basis: String,
    pub rule: String,
    pub value: f64,
    /// How the field file stores the values: `f16` or `q9`.
    pub precision: String,
    /// The noise-aware rule's S, for a denoised row.
    pub denoise: Option<f64>,
    /// Against the uncompressed reconstruction.
    pub l2: f64,
    pub h1: f64,
    /// Against the simulator's ground truth (NaN without one).
    pub l2_truth: f64,
    pub h1_truth: f64,
    pub avg_coeffs: f64,
    /// Of the field file's tiles, per object pixel.
    pub bytes_per_pixel: f64,
    /// The f32 grid's size (16384 × 3 × 4 bytes) over `bytes_per_pixel`.
    pub ratio: f64,
    /// Mean time to relight one frame from the file's tiles, every lighting coefficient
    /// kept (`--cut 0`).
    pub relight_seconds: f64,
}

/// Relative L2 and H1 errors of `video` against `reference`, over space-time images.
pub fn errors(video: &Video, reference: &Video, width: usize, height: usize) -> (f64, f64) {
    let e = errors_over(video, reference, width, height, &|_| true);
    (e.l2, e.h1)
}

/// The errors of a relit video against its reference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Errors {
    /// Relative L2.
    pub l2: f64,
    /// Relative H1: L2 plus the differences down each column and from frame to frame
    /// (periodic).
    pub h1: f64,
    /// Temporal jitter J = ‖∂ₜR − ∂ₜG‖ / ‖∂ₜG‖, ∂ₜ the difference between consecutive
    /// frames (periodic): how much the relit change from frame to frame departs from the
    /// reference's, so that a highlight that jumps between samples counts where it
    /// should glide.
    pub jitter: f64,
}

/// [`Errors`] of `video` against `reference` over the pixels `keep` accepts (a column's
/// difference counts when both its pixels are kept).
pub fn errors_over(video: &Video, reference: &Video, width: usize, height: usize, keep: &dyn Fn(usize) -> bool) -> Errors {
    let frames = reference.len();
    let at = |v: &Video, f: usize, x: usize, y: usize| v[f][y * width + x];
    let (mut e0, mut r0, mut e1, mut r1, mut et, mut rt) = (0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
    for f in 0..frames {
        let next = (f + 1) % frames;
        for y in 0..height {
            for x in (0..width).filter(|&x| keep(y * width + x)) {
                let (a, r) = (at(video, f, x, y), at(reference, f, x, y));
                for c in 0..3 {
                    let e = f64::from(a[c]) - f64::from(r[c]);
                    e0 += e * e;
                    r0 += f64::from(r[c]).powi(2);
                    let mut grad = |a2: [f32; 3], r2: [f32; 3]| {
                        let de = (f64::from(a2[c]) - f64::from(r2[c])) - e;
                        let dr = f64::from(r2[c]) - f64::from(r[c]);
                        e1 += de * de;
                        r1 += dr * dr;
                        (de * de, dr * dr)
                    };
                    if y + 1 < height && keep((y + 1) * width + x) {
                        grad(at(video, f, x, y + 1), at(reference, f, x, y + 1));
                    }
                    if frames > 1 {
                        let (de, dr) = grad(at(video, next, x, y), at(reference, next, x, y));
                        et += de;
                        rt += dr;
                    }
                }
            }
        }
    }
    let ratio = |n: f64, d: f64| {
        if d > 0.0 {
            (n / d).sqrt()
        } else if n == 0.0 {
            0.0
        } else {
            f64::INFINITY
        }
    };
    Errors { l2: ratio(e0, r0), h1: ratio(e0 + e1, r0 + r1), jitter: ratio(et, rt) }
}

/// Relative L2 error of `video` against `reference` over the pixels of each class
/// (`classes[p]`, the class mask's grey), all frames together; NaN for an empty class.
pub fn l2_by_class(video: &Video, reference: &Video, classes: &[u8]) -> Vec<(&'static str, f64)> {
    crate::eval::e_avg::CLASSES
        .iter()
        .map(|&(name, grey)| {
            let (mut e, mut r) = (0f64, 0f64);
            for (v, t) in video.iter().zip(reference) {
                for p in (0..classes.len()).filter(|&p| classes[p] == grey) {
                    for c in 0..3 {
                        e += (f64::from(v[p][c]) - f64::from(t[p][c])).powi(2);
                        r += f64::from(t[p][c]).powi(2);
                    }
                }
            }
            (name, if r > 0.0 { (e / r).sqrt() } else { f64::NAN })
        })
        .collect()
}

/// What the study needs: the reconstructed R of the object pixels on the grid, and the
/// lighting frames.
pub struct Input<'a> {
    pub width: usize,
    pub height: usize,
    /// Image index of each object pixel.
    pub pixels: &'a [usize],
    /// R per object pixel, per channel, on `grid`.
    pub grids: &'a [[Vec<f32>; 3]],
    pub grid: LatLong,
    /// Radiance of each frame on the grid.
    pub frames: &'a [[Vec<f64>; 3]],
    pub truth: Option<&'a Video>,
    /// The reconstruction's shared operator, for the noise-aware rule's rows (none without).
    pub operator: Option<&'a dyn crate::recon::operator::Operator>,
}

/// A video of the object pixels (`per_pixel(frame, k)` for object pixel k), black elsewhere.
pub fn video_of(input: &Input, per_pixel: impl Fn(usize, usize) -> [f32; 3]) -> Video {
    (0..input.frames.len())
        .map(|f| {
            let mut img = vec![[0f32; 3]; input.width * input.height];
            for (k, &p) in input.pixels.iter().enumerate() {
                img[p] = per_pixel(f, k);
            }
            img
        })
        .collect()
}

/// The uncompressed reconstruction relit: the grid inner product of R and each frame.
pub fn uncompressed(input: &Input) -> Video {
    let g = &input.grid;
    // Each frame's lit cells, with radiance × solid angle.
    let lit: Vec<Vec<(usize, [f64; 3])>> = input
        .frames
        .iter()
        .map(|l| (0..g.len()).filter(|&i| l.iter().any(|c| c[i] != 0.0)).map(|i| (i, std::array::from_fn(|c| l[c][i] * g.solid_angle(i / g.cols)))).collect())
        .collect();
    video_of(input, |f, k| {
        let mut acc = [0f64; 3];
        for &(i, w) in &lit[f] {
            for c in 0..3 {
                acc[c] += f64::from(input.grids[k][c][i]) * w[c];
            }
        }
        acc.map(|v| v as f32)
    })
}

/// The object pixels' `kept` coefficients encoded as a field file's tiles in `precision`
/// and relit from them under each of `lights` (every lighting coefficient kept): the
/// video, the tiles' bytes per object pixel (each tile padded to 8 bytes, as in a file)
/// and the mean time per frame. `None` if the tiles cannot be laid out, which selection
/// never makes.
fn relit_from_file(input: &Input, kernel: Kernel, rule: Rule, precision: Precision, kept: &[Sparse], lights: &[[Vec<f32>; 3]]) -> Option<(Video, f64, f64)> {
    let encoded: Vec<Vec<u8>> = kept.par_chunks(TILE_PIXELS).map(|tile| by_coefficient::encode(tile, precision)).collect::<Result<_, _>>().ok()?;
    let bytes = encoded.iter().map(|t| t.len().next_multiple_of(8)).sum::<usize>() as f64 / kept.len().max(1) as f64;
    let (name, value) = rule.describe();
    let header = Header {
        width: kept.len(),
        height: 1,
        grid_cols: input.grid.cols,
        grid_rows: input.grid.rows,
        basis: kernel.name().into(),
        method: "study".into(),
        rule: name.into(),
        value,
        precision,
        directions: String::new(),
        source: String::new(),
        tile_pixels: TILE_PIXELS,
        part: None,
        lattice: None,
        denoise: None,
        lobes: None,
    };
    let field = MappedField::from_tiles(header, &encoded).ok()?;
    drop(encoded);
    let t = Instant::now();
    let relit: Vec<Vec<[f32; 3]>> = lights.iter().map(|l| relight_mapped(&field, &field.cut(l, 0.0).coefficients)).collect::<Result<_, _>>().ok()?;
    let seconds = t.elapsed().as_secs_f64() / lights.len().max(1) as f64;
    Some((video_of(input, |f, k| relit[f][k]), bytes, seconds))
}

/// The object pixels compressed by `kernel` and `rule` into a field's tiles in
/// `precision`, relit under each frame from them: the video, bytes per object pixel and
/// seconds per frame (as a row of [`study`] measures them). `beyond[k]`: the energy of
/// object pixel k's specular lobes, kept apart from its grid (none if empty; see
/// [`Compressor::compress_beyond`]).
pub fn compressed(input: &Input, kernel: Kernel, rule: Rule, precision: Precision, beyond: &[f64]) -> Option<(Video, f64, f64)> {
    let compressor = Compressor::new(kernel, input.grid, rule);
    let kept: Vec<Sparse> =
        input.grids.par_iter().enumerate().map(|(k, r)| compressor.compress_beyond(r.clone(), beyond.get(k).copied().unwrap_or(0.0))).collect();
    let lights: Vec<[Vec<f32>; 3]> = input.frames.iter().map(|l| project(kernel, &input.grid, l)).collect();
    relit_from_file(input, kernel, rule, precision, &kept, &lights)
}

/// Every basis × rule × precision of the study; also hands back each basis's video at `keep` (for the
/// space-time figure).
pub fn study(input: &Input, keep: Rule) -> (Vec<Row>, Vec<(Kernel, Video)>, Video) {
    let reference = uncompressed(input);
    let rules: Vec<Rule> = COEFFS.iter().map(|&k| Rule::Coeffs(k)).chain(THRESHOLDS.iter().map(|&t| Rule::Threshold(t))).collect();
    let mut rows = Vec::new();
    let mut shown = Vec::new();
    for kernel in Kernel::ALL {
        // Its own rule is not used: every rule selects from the same ranking.
        let compressor = Compressor::new(kernel, input.grid, Rule::Coeffs(1));
        let ranked: Vec<([Vec<f32>; 3], crate::field::Ranking)> = input
            .grids
            .par_iter()
            .map(|r| {
                let c = compressor.transform(r.clone());
                let rank = compressor.rank(&c);
                (c, rank)
            })
            .collect();
        let lights: Vec<[Vec<f32>; 3]> = input.frames.iter().map(|l| project(kernel, &input.grid, l)).collect();
        // The thresholds again, denoised first, when the reconstruction's operator is known.
        let gain = input.operator.map(|op| crate::field::noise::NoiseGain::measure(op, &compressor));
        let denoisers: Vec<Compressor> = gain
            .iter()
            .flat_map(|g| THRESHOLDS.iter().map(|&t| Compressor::new(kernel, input.grid, Rule::Threshold(t)).denoising(g.clone(), DENOISE)))
            .collect();
        let settings = rules.iter().map(|&r| (r, None)).chain(denoisers.iter().map(|d| (d.rule, Some(d))));
        for (rule, denoiser) in settings {
            let kept: Vec<Sparse> = match denoiser {
                None => ranked.par_iter().map(|(coeffs, rank)| compressor.select_ranked(coeffs, rank, rule)).collect(),
                Some(d) => ranked.par_iter().map(|(coeffs, _)| d.select(coeffs)).collect(),
            };
            let avg = kept.iter().map(|p| p.indices.len()).sum::<usize>() as f64 / kept.len().max(1) as f64;
            for precision in PRECISIONS {
                let Some(video) = relit_from_file(input, kernel, rule, precision, &kept, &lights) else { continue };
                let (video, bytes, relight_seconds) = video;
                let (l2, h1) = errors(&video, &reference, input.width, input.height);
                let (l2_truth, h1_truth) = input.truth.map_or((f64::NAN, f64::NAN), |t| errors(&video, t, input.width, input.height));
                let (name, value) = rule.describe();
                rows.push(Row {
                    basis: kernel.name().into(),
                    rule: name.into(),
                    value,
                    precision: precision.to_string(),
                    denoise: denoiser.map(|_| DENOISE),
                    l2,
                    h1,
                    l2_truth,
                    h1_truth,
                    avg_coeffs: avg,
                    bytes_per_pixel: bytes,
                    ratio: (input.grid.len() * 12) as f64 / bytes,
                    relight_seconds,
                });
                if rule == keep && precision == Precision::F16 && denoiser.is_none() {
                    shown.push((kernel, video));
                }
            }
        }
    }
    (rows, shown, reference)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_videos_have_no_error_and_flicker_counts_in_h1_only_beyond_l2() {
        let v: Video = (0..4).map(|f| (0..6).map(|p| [f as f32 + p as f32, 1.0, 2.0]).collect()).collect();
        assert_eq!(errors(&v, &v, 2, 3), (0.0, 0.0));
        // Alternating frames: the same L2 error per frame, but H1 sees the flicker.
        let flicker: Video = v.iter().enumerate().map(|(f, img)| img.iter().map(|p| p.map(|c| c * if f % 2 == 0 { 1.1 } else { 0.9 })).collect()).collect();
        let steady: Video = v.iter().map(|img| img.iter().map(|p| p.map(|c| c * 1.1)).collect()).collect();
        let (l2f, h1f) = errors(&flicker, &v, 2, 3);
        let (l2s, h1s) = errors(&steady, &v, 2, 3);
        assert!((l2f - l2s).abs() < 1e-6);
        assert!(h1f > h1s, "flicker {h1f} vs steady {h1s}");
    }

    #[test]
    fn class_errors_count_only_their_own_pixels() {
        // Pixel 0 diffuse and exact, pixel 1 specular and 10 % high, pixel 2 background and wrong.
        let classes = [85u8, 255, 0];
        let truth: Video = vec![vec![[1.0; 3], [2.0; 3], [0.0; 3]]; 2];
        let video: Video = vec![vec![[1.0; 3], [2.2; 3], [5.0; 3]]; 2];
        let e = l2_by_class(&video, &truth, &classes);
        assert_eq!(e[0], ("diffuse", 0.0));
        assert!(e[1].1.is_nan() && e[1].0 == "shadowed");
        assert!((e[2].1 - 0.1).abs() < 1e-6 && e[2].0 == "specular");
    }
}
