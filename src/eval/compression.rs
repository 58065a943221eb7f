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
//!
//! The study streams: [`Study`] takes the object pixels a chunk at a time (whole field
//! tiles of them, in image order), and every relit video is held only until its rows are
//! whole ([`Pending`]); the errors are summed row by row ([`ErrorSums`]). Its memory is
//! that of a chunk and a few rows per setting, whatever the image size.

use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::dataset::read::TILE_PIXELS;
use crate::field::by_coefficient;
use crate::field::file::{Header, Precision};
use crate::field::mapped::MappedField;
use crate::field::{Compressor, Rule, Sparse};
use crate::recon::operator::Operator;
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
    /// kept (`--cut 0`; the cut itself not counted), summed over the study's chunks.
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
    let mut sums = ErrorSums::new(width);
    sums.add(0, &rows_of(video, 0..height, width), &rows_of(reference, 0..height, width), keep);
    sums.finish(keep)
}

/// [`Errors`] summed over bands of whole rows handed in top to bottom: a row's differences
/// down its columns wait for the next band's first row, so the last row of each band is
/// kept until then.
pub struct ErrorSums {
    width: usize,
    /// Squared error and reference, of the values, of their differences down the column
    /// and to the next frame, and of the latter alone.
    sums: [f64; 6],
    /// The last row handed in: its y, and per frame its video and reference values.
    last: Option<(usize, PerFrame, PerFrame)>,
}

/// A band's frames, each a run of whole rows.
type Rows<'a> = [&'a [[f32; 3]]];

/// Values per frame of a run of pixels (a chunk's, or whole rows): `[frame][pixel]`.
pub type PerFrame = Vec<Vec<[f32; 3]>>;

impl ErrorSums {
    pub fn new(width: usize) -> ErrorSums {
        ErrorSums { width, sums: [0.0; 6], last: None }
    }

    /// Rows `y0..` of `video` and `reference` (per frame, whole rows, as many in each), the
    /// rows after those added before.
    pub fn add(&mut self, y0: usize, video: &Rows, reference: &Rows, keep: &dyn Fn(usize) -> bool) {
        let w = self.width;
        let rows = reference.first().map_or(0, |f| f.len() / w.max(1));
        if rows == 0 {
            return;
        }
        fn row<'a>(frames: &[&'a [[f32; 3]]], r: usize, w: usize) -> Vec<&'a [[f32; 3]]> {
            frames.iter().map(|f| &f[r * w..(r + 1) * w]).collect()
        }
        if let Some((y, v, r)) = self.last.take() {
            let (v, r) = (slices(&v), slices(&r));
            self.row(y, &v, &r, Some((&row(video, 0, w), &row(reference, 0, w))), keep);
        }
        for k in 0..rows - 1 {
            self.row(y0 + k, &row(video, k, w), &row(reference, k, w), Some((&row(video, k + 1, w), &row(reference, k + 1, w))), keep);
        }
        let owned = |frames: &Rows| row(frames, rows - 1, w).iter().map(|f| f.to_vec()).collect();
        self.last = Some((y0 + rows - 1, owned(video), owned(reference)));
    }

    /// The errors over every row added, the last without a row below.
    pub fn finish(mut self, keep: &dyn Fn(usize) -> bool) -> Errors {
        if let Some((y, v, r)) = self.last.take() {
            let (v, r) = (slices(&v), slices(&r));
            self.row(y, &v, &r, None, keep);
        }
        let [e0, r0, e1, r1, et, rt] = self.sums;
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

    /// Row `y` of every frame, with the row below it if there is one.
    fn row(&mut self, y: usize, video: &Rows, reference: &Rows, below: Option<(&Rows, &Rows)>, keep: &dyn Fn(usize) -> bool) {
        let (w, frames) = (self.width, reference.len());
        let [mut e0, mut r0, mut e1, mut r1, mut et, mut rt] = self.sums;
        for f in 0..frames {
            let next = (f + 1) % frames;
            for x in (0..w).filter(|&x| keep(y * w + x)) {
                let (a, r) = (video[f][x], reference[f][x]);
                let below = below.filter(|_| keep((y + 1) * w + x));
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
                    if let Some((bv, br)) = below {
                        grad(bv[f][x], br[f][x]);
                    }
                    if frames > 1 {
                        let (de, dr) = grad(video[next][x], reference[next][x]);
                        et += de;
                        rt += dr;
                    }
                }
            }
        }
        self.sums = [e0, r0, e1, r1, et, rt];
    }
}

/// The relit values of object pixels that come a chunk at a time in image order, held
/// until no later chunk can reach their rows, then taken off as whole rows.
pub struct Pending {
    width: usize,
    /// The first row held.
    y0: usize,
    /// Per frame, rows `y0..`.
    frames: PerFrame,
}

impl Pending {
    pub fn new(width: usize, frames: usize) -> Pending {
        Pending { width, y0: 0, frames: vec![Vec::new(); frames] }
    }

    /// Object pixels `pixels` (image indices, ascending, below every row taken) relit:
    /// `relit[f][k]` is pixel k's value in frame f.
    pub fn put(&mut self, pixels: &[usize], relit: &[Vec<[f32; 3]>]) {
        let (Some(&last), w) = (pixels.last(), self.width) else { return };
        let len = (last / w + 1).saturating_sub(self.y0) * w;
        let first = self.y0 * w;
        for (frame, values) in self.frames.iter_mut().zip(relit) {
            if frame.len() < len {
                frame.resize(len, [0.0; 3]);
            }
            for (&p, &v) in pixels.iter().zip(values) {
                if let Some(slot) = p.checked_sub(first).and_then(|i| frame.get_mut(i)) {
                    *slot = v;
                }
            }
        }
    }

    /// Rows up to `until` (exclusive), black where no pixel was put, and the first of
    /// them; they are no longer held.
    pub fn take(&mut self, until: usize) -> (usize, PerFrame) {
        let (y0, n) = (self.y0, until.saturating_sub(self.y0) * self.width);
        let rows = self
            .frames
            .iter_mut()
            .map(|frame| {
                let rest = frame.split_off(n.min(frame.len()));
                let mut rows = std::mem::replace(frame, rest);
                rows.resize(n, [0.0; 3]);
                rows
            })
            .collect();
        self.y0 = y0.max(until);
        (y0, rows)
    }
}

/// A relit video that comes a chunk of object pixels at a time in image order, scored row
/// by row against a reference held whole (the ground truth): over every pixel, and over
/// each class of the simulator's mask. Holds only the rows a later chunk can still reach.
pub struct Scored<'a> {
    width: usize,
    reference: &'a Video,
    /// The class mask's grey of each image pixel, if there is a mask.
    classes: Option<&'a [u8]>,
    relit: Pending,
    all: ErrorSums,
    /// As [`crate::eval::e_avg::CLASSES`]; empty without a mask.
    by_class: Vec<ErrorSums>,
}

/// One class's errors, and how many image pixels it has (0: the errors mean nothing).
#[derive(Debug, Clone, Copy)]
pub struct ClassErrors {
    pub class: &'static str,
    pub pixels: usize,
    pub errors: Errors,
}

impl<'a> Scored<'a> {
    pub fn new(width: usize, reference: &'a Video, classes: Option<&'a [u8]>) -> Scored<'a> {
        let by_class = classes.map_or(0, |_| crate::eval::e_avg::CLASSES.len());
        Scored {
            width,
            reference,
            classes,
            relit: Pending::new(width, reference.len()),
            all: ErrorSums::new(width),
            by_class: (0..by_class).map(|_| ErrorSums::new(width)).collect(),
        }
    }

    /// Object pixels `pixels` (image indices, ascending, after the last call's) relit:
    /// `relit[f][k]` is pixel k's value in frame f.
    pub fn put(&mut self, pixels: &[usize], relit: &[Vec<[f32; 3]>]) {
        self.relit.put(pixels, relit);
        // The last pixel's row may have more pixels in the next chunk; the rows above it
        // have all theirs.
        if let Some(&last) = pixels.last() {
            self.flush(last / self.width.max(1));
        }
    }

    fn flush(&mut self, until: usize) {
        let (y0, rows) = self.relit.take(until);
        let (rows, reference) = (slices(&rows), rows_of(self.reference, y0..until, self.width));
        self.all.add(y0, &rows, &reference, &|_| true);
        if let Some(classes) = self.classes {
            for (sums, &(_, grey)) in self.by_class.iter_mut().zip(&crate::eval::e_avg::CLASSES) {
                sums.add(y0, &rows, &reference, &|p| classes.get(p) == Some(&grey));
            }
        }
    }

    /// The errors over every pixel, and per class (none without a mask).
    pub fn finish(mut self) -> (Errors, Vec<ClassErrors>) {
        self.flush(self.reference.first().map_or(0, |f| f.len() / self.width.max(1)));
        let all = self.all.finish(&|_| true);
        let classes = self.classes.unwrap_or(&[]);
        let by_class = self
            .by_class
            .into_iter()
            .zip(&crate::eval::e_avg::CLASSES)
            .map(|(sums, &(class, grey))| {
                let keep = |p: usize| classes.get(p) == Some(&grey);
                ClassErrors { class, pixels: classes.iter().filter(|&&c| c == grey).count(), errors: sums.finish(&keep) }
            })
            .collect();
        (all, by_class)
    }
}

/// Rows `rows` of every frame of a whole video, as [`ErrorSums::add`] takes them (none
/// where the range is empty).
pub fn rows_of(video: &Video, rows: std::ops::Range<usize>, width: usize) -> Vec<&[[f32; 3]]> {
    video.iter().map(|f| &f[rows.start * width..rows.end.max(rows.start) * width]).collect()
}

/// Frames of whole rows as [`ErrorSums::add`] takes them.
pub fn slices(frames: &[Vec<[f32; 3]>]) -> Vec<&[[f32; 3]]> {
    frames.iter().map(Vec::as_slice).collect()
}

/// One image column over the frames: `column[f][y]` (the space-time figure's).
pub type Column = Vec<Vec<[f32; 3]>>;

/// Column `x` of rows (per frame, whole rows `width` wide) appended to `column`.
fn extend_column(column: &mut Column, rows: &Rows, x: usize, width: usize) {
    column.resize(rows.len(), Vec::new());
    for (out, frame) in column.iter_mut().zip(rows) {
        out.extend(frame.chunks_exact(width).map(|row| row[x]));
    }
}

/// Column `x` of a whole video.
pub fn column_of(video: &Video, x: usize, width: usize) -> Column {
    let mut column = Column::new();
    extend_column(&mut column, &slices(video), x, width);
    column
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

/// Each frame's lit cells with radiance × solid angle: what relights R on the grid
/// uncompressed, by the grid inner product.
pub struct Lit(Vec<Vec<(usize, [f64; 3])>>);

impl Lit {
    pub fn new(frames: &[[Vec<f64>; 3]], grid: &LatLong) -> Lit {
        Lit(frames
            .iter()
            .map(|l| {
                (0..grid.len())
                    .filter(|&i| l.iter().any(|c| c[i] != 0.0))
                    .map(|i| (i, std::array::from_fn(|c| l[c][i] * grid.solid_angle(i / grid.cols))))
                    .collect()
            })
            .collect())
    }

    /// `grids` (R per pixel and channel) relit: `[frame][pixel]`.
    pub fn relight(&self, grids: &[[Vec<f32>; 3]]) -> PerFrame {
        self.0
            .iter()
            .map(|lit| {
                grids
                    .par_iter()
                    .map(|r| {
                        let mut acc = [0f64; 3];
                        for &(i, w) in lit {
                            for c in 0..3 {
                                acc[c] += f64::from(r[c][i]) * w[c];
                            }
                        }
                        acc.map(|v| v as f32)
                    })
                    .collect()
            })
            .collect()
    }
}

/// Pixels' `kept` coefficients encoded as a field file's tiles in `precision` and relit
/// from them under each of `lights` (every lighting coefficient kept): `[frame][pixel]`,
/// the tiles' bytes (each tile padded to 8 bytes, as in a file) and the seconds the
/// relighting of all frames took. `None` if the tiles cannot be laid out, which selection never makes.
fn relit_tiles(grid: LatLong, kernel: Kernel, rule: Rule, precision: Precision, kept: &[Sparse], lights: &[[Vec<f32>; 3]]) -> Option<(PerFrame, usize, f64)> {
    let encoded: Vec<Vec<u8>> = kept.par_chunks(TILE_PIXELS).map(|tile| by_coefficient::encode(tile, precision)).collect::<Result<_, _>>().ok()?;
    let bytes = encoded.iter().map(|t| t.len().next_multiple_of(8)).sum::<usize>();
    let (name, value) = rule.describe();
    let header = Header {
        width: kept.len(),
        height: 1,
        grid_cols: grid.cols,
        grid_rows: grid.rows,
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
    // Timed: the relighting alone, not the cut, which a chunk of the study repeats.
    let (mut relit, mut seconds) = (Vec::with_capacity(lights.len()), 0.0);
    for light in lights {
        let kept = field.cut(light, 0.0).coefficients;
        let t = Instant::now();
        relit.push(relight_mapped(&field, &kept).ok()?);
        seconds += t.elapsed().as_secs_f64();
    }
    Some((relit, bytes, seconds))
}

/// Pixels' R on the grid (`grids`, whole field tiles of them but for the last)
/// compressed by `kernel` and `rule` into a field's tiles in `precision`, relit from them
/// under each of `lights` (the frames projected onto `kernel`): `[frame][pixel]`, and the
/// tiles' bytes. `beyond[k]`: the energy of pixel k's specular lobes, kept apart from its
/// grid (none if empty; see [`Compressor::compress_beyond`]).
pub fn compressed(
    grids: &[[Vec<f32>; 3]],
    grid: LatLong,
    (kernel, rule, precision): (Kernel, Rule, Precision),
    beyond: &[f64],
    lights: &[[Vec<f32>; 3]],
) -> Option<(PerFrame, usize)> {
    let compressor = Compressor::new(kernel, grid, rule);
    let kept: Vec<Sparse> = grids.par_iter().enumerate().map(|(k, r)| compressor.compress_beyond(r.clone(), beyond.get(k).copied().unwrap_or(0.0))).collect();
    let (relit, bytes, _) = relit_tiles(grid, kernel, rule, precision, &kept, lights)?;
    Some((relit, bytes))
}

/// Object pixels a chunk of [`Study::add`] holds at most: two field tiles, so that
/// relighting a chunk keeps both cores busy, at about 0.5 GB of R on the grid and kept
/// coefficients.
pub const CHUNK_PIXELS: usize = 2 * TILE_PIXELS;

/// Every basis × rule × precision of the study, fed the object pixels a chunk at a time.
pub struct Study<'a> {
    width: usize,
    height: usize,
    grid: LatLong,
    frames: usize,
    truth: Option<&'a Video>,
    lit: Lit,
    /// The uncompressed reconstruction relit, what the compression's own error is against.
    reference: Pending,
    reference_column: Column,
    bases: Vec<Basis>,
    pixels: usize,
}

/// A basis's rules, and the lighting projected onto it.
struct Basis {
    kernel: Kernel,
    /// Transforms and ranks (its own rule is not used: every rule selects from the ranking).
    compressor: Compressor,
    lights: Vec<[Vec<f32>; 3]>,
    settings: Vec<Setting>,
}

/// A rule (denoised or not) and its fields in each precision.
struct Setting {
    rule: Rule,
    /// The noise-aware rule's compressor, for a denoised setting.
    denoiser: Option<Compressor>,
    /// Coefficients kept, over every pixel so far.
    coefficients: usize,
    stored: Vec<Stored>,
}

/// One row of the study as it sums up.
struct Stored {
    precision: Precision,
    relit: Pending,
    against_reference: ErrorSums,
    against_truth: Option<ErrorSums>,
    bytes: usize,
    seconds: f64,
    /// False once a chunk's tiles could not be laid out (the row is then left out).
    laid_out: bool,
    /// The space-time figure's column, for the setting it shows.
    column: Option<Column>,
}

impl<'a> Study<'a> {
    /// The study of `width` × `height` images relit under `frames`, against `truth` if
    /// there is one; `operator` (the reconstruction's, if known) adds the noise-aware rows;
    /// the space-time figure shows each basis at `shown` in f16.
    pub fn new(
        width: usize,
        height: usize,
        grid: LatLong,
        frames: &[[Vec<f64>; 3]],
        truth: Option<&'a Video>,
        operator: Option<&dyn Operator>,
        shown: Rule,
    ) -> Study<'a> {
        let rules: Vec<Rule> = COEFFS.iter().map(|&k| Rule::Coeffs(k)).chain(THRESHOLDS.iter().map(|&t| Rule::Threshold(t))).collect();
        let bases = Kernel::ALL
            .iter()
            .map(|&kernel| {
                let compressor = Compressor::new(kernel, grid, Rule::Coeffs(1));
                let lights = frames.iter().map(|l| project(kernel, &grid, l)).collect();
                // The thresholds again, denoised first, when the reconstruction's operator is known.
                let gain = operator.map(|op| crate::field::noise::NoiseGain::measure(op, &compressor));
                let denoisers =
                    gain.iter().flat_map(|g| THRESHOLDS.iter().map(|&t| Compressor::new(kernel, grid, Rule::Threshold(t)).denoising(g.clone(), DENOISE)));
                let settings = rules
                    .iter()
                    .map(|&r| (r, None))
                    .chain(denoisers.map(|d| (d.rule, Some(d))))
                    .map(|(rule, denoiser)| {
                        let stored = PRECISIONS
                            .iter()
                            .map(|&precision| Stored {
                                precision,
                                relit: Pending::new(width, frames.len()),
                                against_reference: ErrorSums::new(width),
                                against_truth: truth.map(|_| ErrorSums::new(width)),
                                bytes: 0,
                                seconds: 0.0,
                                laid_out: true,
                                column: (rule == shown && precision == Precision::F16 && denoiser.is_none()).then(Column::new),
                            })
                            .collect();
                        Setting { rule, denoiser, coefficients: 0, stored }
                    })
                    .collect();
                Basis { kernel, compressor, lights, settings }
            })
            .collect();
        Study {
            width,
            height,
            grid,
            frames: frames.len(),
            truth,
            lit: Lit::new(frames, &grid),
            reference: Pending::new(width, frames.len()),
            reference_column: Column::new(),
            bases,
            pixels: 0,
        }
    }

    /// The next chunk: object pixels `pixels` (image indices, ascending, after the last
    /// chunk's; a whole number of field tiles but in the last chunk, as a field would
    /// group them) and their R on the grid.
    /// Hands back the chunk's uncompressed reconstruction relit (`[frame][pixel]`).
    pub fn add(&mut self, pixels: &[usize], grids: &[[Vec<f32>; 3]]) -> PerFrame {
        let reference = self.lit.relight(grids);
        self.reference.put(pixels, &reference);
        for basis in &mut self.bases {
            // Every setting's coefficients, from one transform and ranking per pixel.
            let (compressor, settings) = (&basis.compressor, &basis.settings);
            let mut kept: Vec<Vec<Sparse>> = grids
                .par_iter()
                .map(|r| {
                    let c = compressor.transform(r.clone());
                    let rank = compressor.rank(&c);
                    settings
                        .iter()
                        .map(|s| match &s.denoiser {
                            None => compressor.select_ranked(&c, &rank, s.rule),
                            Some(d) => d.select(&c),
                        })
                        .collect()
                })
                .collect();
            for (i, setting) in basis.settings.iter_mut().enumerate() {
                let kept: Vec<Sparse> = kept.iter_mut().map(|k| std::mem::take(&mut k[i])).collect();
                setting.coefficients += kept.iter().map(|p| p.indices.len()).sum::<usize>();
                for stored in setting.stored.iter_mut().filter(|s| s.laid_out) {
                    match relit_tiles(self.grid, basis.kernel, setting.rule, stored.precision, &kept, &basis.lights) {
                        Some((relit, bytes, seconds)) => {
                            stored.relit.put(pixels, &relit);
                            stored.bytes += bytes;
                            stored.seconds += seconds;
                        }
                        None => stored.laid_out = false,
                    }
                }
            }
        }
        self.pixels += pixels.len();
        // The last pixel's row may have more pixels in the next chunk; the rows above it
        // have all theirs.
        if let Some(&last) = pixels.last() {
            self.flush(last / self.width.max(1));
        }
        reference
    }

    /// What relights R on the grid uncompressed under the study's frames.
    pub fn lit(&self) -> &Lit {
        &self.lit
    }

    /// Every video's rows up to `until` into the errors.
    fn flush(&mut self, until: usize) {
        let (w, x) = (self.width, self.width / 2);
        let (y0, reference) = self.reference.take(until);
        let reference = slices(&reference);
        extend_column(&mut self.reference_column, &reference, x, w);
        let truth = self.truth.map(|t| rows_of(t, y0..until, w));
        for stored in self.bases.iter_mut().flat_map(|b| &mut b.settings).flat_map(|s| &mut s.stored) {
            let (_, rows) = stored.relit.take(until);
            let rows = slices(&rows);
            stored.against_reference.add(y0, &rows, &reference, &|_| true);
            if let (Some(sums), Some(truth)) = (&mut stored.against_truth, &truth) {
                sums.add(y0, &rows, truth, &|_| true);
            }
            if let Some(column) = &mut stored.column {
                extend_column(column, &rows, x, w);
            }
        }
    }

    /// The study's rows; each basis's space-time column at the shown rule; the
    /// uncompressed reconstruction's column.
    pub fn finish(mut self) -> (Vec<Row>, Vec<(Kernel, Column)>, Column) {
        self.flush(self.height);
        let (pixels, frames, cells) = (self.pixels.max(1) as f64, self.frames.max(1) as f64, self.grid.len());
        let mut rows = Vec::new();
        let mut shown = Vec::new();
        for basis in self.bases {
            for setting in basis.settings {
                for stored in setting.stored.into_iter().filter(|s| s.laid_out) {
                    let Errors { l2, h1, .. } = stored.against_reference.finish(&|_| true);
                    let (l2_truth, h1_truth) = stored.against_truth.map_or((f64::NAN, f64::NAN), |s| {
                        let e = s.finish(&|_| true);
                        (e.l2, e.h1)
                    });
                    let (name, value) = setting.rule.describe();
                    let bytes_per_pixel = stored.bytes as f64 / pixels;
                    rows.push(Row {
                        basis: basis.kernel.name().into(),
                        rule: name.into(),
                        value,
                        precision: stored.precision.to_string(),
                        denoise: setting.denoiser.as_ref().map(|_| DENOISE),
                        l2,
                        h1,
                        l2_truth,
                        h1_truth,
                        avg_coeffs: setting.coefficients as f64 / pixels,
                        bytes_per_pixel,
                        ratio: (cells * 12) as f64 / bytes_per_pixel,
                        relight_seconds: stored.seconds / frames,
                    });
                    if let Some(column) = stored.column {
                        shown.push((basis.kernel, column));
                    }
                }
            }
        }
        (rows, shown, self.reference_column)
    }
}

/// [`Study`] of an input held in memory, a chunk at a time.
pub fn study(input: &Input, shown: Rule) -> (Vec<Row>, Vec<(Kernel, Column)>, Column) {
    let mut study = Study::new(input.width, input.height, input.grid, input.frames, input.truth, input.operator, shown);
    for (pixels, grids) in input.pixels.chunks(CHUNK_PIXELS).zip(input.grids.chunks(CHUNK_PIXELS)) {
        study.add(pixels, grids);
    }
    study.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A video of `frames` frames of `width` × `height` pixels, of values that follow no
    /// pattern (a multiplicative hash), some black.
    fn scrambled(frames: usize, width: usize, height: usize, seed: u32) -> Video {
        (0..frames)
            .map(|f| {
                (0..width * height)
                    .map(|p| {
                        let h = |c: u32| ((p as u32 * 2_654_435_761) ^ (f as u32 * 40_503) ^ (c * 97 + seed)).wrapping_mul(2_246_822_519) >> 8;
                        if p % 11 == 4 {
                            [0.0; 3]
                        } else {
                            [h(0), h(1), h(2)].map(|v| v as f32 / (1 << 24) as f32)
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// The errors by their definition, over the whole videos at once: every kept pixel's
    /// difference, with its column's next pixel and the next frame (periodic).
    fn by_definition(video: &Video, reference: &Video, width: usize, height: usize, keep: &dyn Fn(usize) -> bool) -> Errors {
        let frames = reference.len();
        let (mut e0, mut r0, mut e1, mut r1, mut et, mut rt) = (0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
        for f in 0..frames {
            for p in (0..width * height).filter(|&p| keep(p)) {
                let mut neighbours = Vec::new();
                if p + width < width * height && keep(p + width) {
                    neighbours.push((f, p + width, false));
                }
                if frames > 1 {
                    neighbours.push(((f + 1) % frames, p, true));
                }
                for c in 0..3 {
                    let (a, r) = (f64::from(video[f][p][c]), f64::from(reference[f][p][c]));
                    e0 += (a - r).powi(2);
                    r0 += r * r;
                    for &(g, q, in_time) in &neighbours {
                        let (a2, r2) = (f64::from(video[g][q][c]), f64::from(reference[g][q][c]));
                        let (de, dr) = (((a2 - r2) - (a - r)).powi(2), (r2 - r).powi(2));
                        e1 += de;
                        r1 += dr;
                        if in_time {
                            et += de;
                            rt += dr;
                        }
                    }
                }
            }
        }
        Errors { l2: (e0 / r0).sqrt(), h1: ((e0 + e1) / (r0 + r1)).sqrt(), jitter: (et / rt).sqrt() }
    }

    fn close(a: Errors, b: Errors) -> bool {
        [(a.l2, b.l2), (a.h1, b.h1), (a.jitter, b.jitter)].iter().all(|&(x, y)| (x - y).abs() <= 1e-12 * y.abs())
    }

    #[test]
    fn errors_summed_band_by_band_are_the_errors_of_the_whole_videos() {
        let (width, height) = (7, 9);
        let (video, reference) = (scrambled(3, width, height, 1), scrambled(3, width, height, 2));
        let odd = |p: usize| p % 3 != 1;
        let all = |_: usize| true;
        for keep in [&all as &dyn Fn(usize) -> bool, &odd] {
            let whole = by_definition(&video, &reference, width, height, keep);
            assert!(close(errors_over(&video, &reference, width, height, keep), whole));
            // Bands of one row, none, several, and the rest.
            let mut sums = ErrorSums::new(width);
            for rows in [0..1, 1..1, 1..4, 4..5, 5..9] {
                let band = |v: &Video| -> PerFrame { v.iter().map(|f| f[rows.start * width..rows.end * width].to_vec()).collect() };
                sums.add(rows.start, &slices(&band(&video)), &slices(&band(&reference)), keep);
            }
            let banded = sums.finish(keep);
            assert!(close(banded, whole), "{banded:?} against {whole:?}");
        }
    }

    #[test]
    fn pending_rows_come_out_whole_and_black_where_no_pixel_was_put() {
        let (width, height) = (5, 6);
        let video = scrambled(2, width, height, 3);
        // Object pixels: every other one but for row 2, which has none.
        let pixels: Vec<usize> = (0..width * height).filter(|&p| p % 2 == 0 && p / width != 2).collect();
        let mut pending = Pending::new(width, 2);
        let mut out: PerFrame = vec![Vec::new(); 2];
        let mut next = 0;
        for chunk in pixels.chunks(4) {
            let relit: PerFrame = video.iter().map(|f| chunk.iter().map(|&p| f[p]).collect()).collect();
            pending.put(chunk, &relit);
            let (y0, rows) = pending.take(chunk[chunk.len() - 1] / width);
            assert_eq!(y0, next);
            next += rows[0].len() / width;
            out.iter_mut().zip(rows).for_each(|(o, r)| o.extend(r));
        }
        let (y0, rows) = pending.take(height);
        assert_eq!(y0, next);
        out.iter_mut().zip(rows).for_each(|(o, r)| o.extend(r));
        for (f, frame) in out.iter().enumerate() {
            assert_eq!(frame.len(), width * height);
            for (p, v) in frame.iter().enumerate() {
                assert_eq!(*v, if pixels.contains(&p) { video[f][p] } else { [0.0; 3] }, "frame {f} pixel {p}");
            }
        }
    }

    #[test]
    fn the_study_fed_in_chunks_that_end_mid_row_finds_what_it_finds_in_one() {
        let (width, height, grid) = (20, 31, LatLong::RIG);
        // Every third pixel is the object's: chunks end within rows.
        let pixels: Vec<usize> = (0..width * height).filter(|&p| p % 3 == 0).take(180).collect();
        let grids: Vec<[Vec<f32>; 3]> = pixels
            .iter()
            .map(|&p| {
                std::array::from_fn(|c| {
                    (0..grid.len())
                        .map(|i| {
                            let (r, col) = ((i / grid.cols) as f32, (i % grid.cols) as f32);
                            let lobe = (-((col - (p % 200) as f32).powi(2) + (r - 20.0).powi(2)) / 30.0).exp();
                            0.2 + 0.1 * c as f32 + (r * 0.05 + p as f32 * 0.01).sin() * 0.05 + lobe * (1.0 + p as f32 * 0.1)
                        })
                        .collect()
                })
            })
            .collect();
        let frames = crate::relight::LightSpec::SliverAnimation { frames: 3, width_deg: 45.0 }.frames(&grid).unwrap();
        let truth = scrambled(3, width, height, 4);
        let rows = |chunks: &[usize]| {
            let mut study = Study::new(width, height, grid, &frames, Some(&truth), None, Rule::Coeffs(256));
            let mut at = 0;
            for &n in chunks {
                study.add(&pixels[at..at + n], &grids[at..at + n]);
                at += n;
            }
            assert_eq!(at, pixels.len());
            study.finish()
        };
        let (whole, whole_shown, whole_reference) = rows(&[180]);
        let (chunked, chunked_shown, chunked_reference) = rows(&[37, 1, 100, 42]);
        assert_eq!(whole.len(), 60);
        assert_eq!(whole_reference, chunked_reference);
        assert_eq!(whole_reference[0].len(), height);
        assert_eq!(whole_shown.len(), 3);
        for ((_, a), (_, b)) in whole_shown.iter().zip(&chunked_shown) {
            assert_eq!(a, b);
        }
        for (a, b) in whole.iter().zip(&chunked) {
            assert_eq!((&a.basis, &a.rule, a.value, &a.precision, a.avg_coeffs), (&b.basis, &b.rule, b.value, &b.precision, b.avg_coeffs));
            for (x, y) in [(a.l2, b.l2), (a.h1, b.h1), (a.l2_truth, b.l2_truth), (a.h1_truth, b.h1_truth)] {
                assert!(x.is_finite() && x > 0.0 && (x - y).abs() <= 1e-12 * x, "{a:?} against {b:?}");
            }
        }
    }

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
