//! `.ptm` export (HP Labs' PTM 1.2, `PTM_FORMAT_RGB`): per pixel and channel, the six
//! biquadratic coefficients fitted to the samples by least squares (the `ptm` method's
//! basis), on display values, as RTIViewer expects. The samples are scaled so that
//! `exposure` (radiance per unit irradiance) is white, clipped and sRGB-encoded to
//! 0–255; each coefficient is quantised to a byte with one scale and bias over the image
//! (c = scale · (byte − bias)). Blocks are R, G, B; rows run bottom to top.

use std::path::Path;

use rayon::prelude::*;

use super::ExportError;
use crate::dataset::read::{Bands, Captured, BAND_BUDGET, TILE_PIXELS};
use crate::recon::linalg::pseudo_inverse;
use crate::recon::ptm::{basis, TERMS};

/// A fitted PTM: `coefficients[(channel · pixels + pixel) · 6 + k]`, row-major pixels
/// from the top, in 0–255 display units.
#[derive(Debug, Clone, PartialEq)]
pub struct Ptm {
    pub width: usize,
    pub height: usize,
    pub coefficients: Vec<f32>,
}

impl Ptm {
    /// The display value (0–255, unclipped) of pixel `p`, channel `c`, lit from `d`.
    pub fn evaluate(&self, p: usize, c: usize, d: [f64; 3]) -> f64 {
        let b = basis(d);
        let at = (c * self.width * self.height + p) * TERMS;
        (0..TERMS).map(|k| f64::from(self.coefficients[at + k]) * b[k]).sum()
    }
}

/// At most this many object pixels are read for the exposure's percentile.
const EXPOSURE_PIXELS: usize = 8192;

/// The exposure that maps the 99.5th percentile of the object's sample values to white:
/// of every 8th sample, over at most [`EXPOSURE_PIXELS`] object pixels evenly spread (all
/// of them in a small image), so that memory does not grow with the image.
pub fn auto_exposure(captured: &Captured, pixels: &[usize]) -> Result<f64, ExportError> {
    let every: Vec<usize> = (0..captured.manifest.sample.len()).step_by(8).collect();
    let spread: Vec<usize> = pixels.iter().step_by(pixels.len().div_ceil(EXPOSURE_PIXELS).max(1)).copied().collect();
    let stack = captured.stack(&spread)?.select(&every);
    let mut values: Vec<f32> = stack.values.iter().copied().filter(|v| v.is_finite()).collect();
    values.sort_by(f32::total_cmp);
    let white = values.get(values.len() * 995 / 1000).copied().unwrap_or(0.0);
    Ok(if white > 0.0 { f64::from(white) } else { 1.0 })
}

/// One pixel's fit: six coefficients per channel, in display units.
pub type PixelFit = [[f64; TERMS]; 3];

/// Fits every object pixel of `captured`, band by band of the samples, handing each
/// pixel's fit to `sink` (image index, fit), band after band.
pub fn fit_each(
    captured: &Captured,
    exposure: f64,
    progress: &dyn crate::jobs::ProgressSink,
    mut sink: impl FnMut(usize, &PixelFit) -> Result<(), ExportError>,
) -> Result<(), ExportError> {
    let (width, height) = (captured.width, captured.height);
    let pixels = captured.object_pixels();
    let directions = captured.directions();
    let n = directions.len();
    let a: Vec<f64> = directions.iter().flat_map(|&d| basis(d)).collect();
    let shared = pseudo_inverse(&a, n, TERMS, 0.0).map_err(|what| ExportError::Fit { pixel: 0, what })?;
    let display = |v: f32| f64::from(reflectrig_core::image_io::srgb_encode((f64::from(v) / exposure) as f32)) * 255.0;
    let image = width * height;
    let bands = Bands::new(&pixels, image, TILE_PIXELS, 0..image.div_ceil(TILE_PIXELS), n, BAND_BUDGET);
    progress.start(pixels.len() as u64, "pixels");
    for b in 0..bands.bands.len() {
        let stack = captured.stack(bands.band_pixels(b))?;
        let fitted: Vec<(usize, PixelFit)> = bands
            .band_pixels(b)
            .par_iter()
            .enumerate()
            .map(|(i, &p)| {
                let valid: Vec<usize> = (0..n).filter(|&s| stack.valid[s * stack.pixels + i]).collect();
                // A pixel with samples dropped gets its own fit over the rest.
                let own;
                let (inverse, used): (&[f64], &[usize]) = if valid.len() == n {
                    (&shared, &valid)
                } else {
                    let rows: Vec<f64> = valid.iter().flat_map(|&s| basis(directions[s])).collect();
                    own = pseudo_inverse(&rows, valid.len(), TERMS, 0.0).map_err(|what| ExportError::Fit { pixel: p, what })?;
                    (&own, &valid)
                };
                let m = used.len();
                let mut out = [[0f64; TERMS]; 3];
                for (c, channel) in out.iter_mut().enumerate() {
                    for (k, coefficient) in channel.iter_mut().enumerate() {
                        *coefficient = used.iter().enumerate().map(|(j, &s)| inverse[k * m + j] * display(stack.values[(s * stack.pixels + i) * 3 + c])).sum();
                    }
                }
                Ok((p, out))
            })
            .collect::<Result<_, ExportError>>()?;
        for (p, fit) in &fitted {
            sink(*p, fit)?;
        }
        progress.advance(fitted.len() as u64);
    }
    progress.finish();
    Ok(())
}

/// Fits every object pixel of `captured` into memory (the rest stay 0): for tests and
/// small images; [`export`] streams instead.
pub fn fit(captured: &Captured, exposure: f64) -> Result<Ptm, ExportError> {
    let pixels = captured.width * captured.height;
    let mut coefficients = vec![0f32; 3 * pixels * TERMS];
    fit_each(captured, exposure, &crate::jobs::Silent, |p, fit| {
        for (c, channel) in fit.iter().enumerate() {
            for (k, &v) in channel.iter().enumerate() {
                coefficients[(c * pixels + p) * TERMS + k] = v as f32;
            }
        }
        Ok(())
    })?;
    Ok(Ptm { width: captured.width, height: captured.height, coefficients })
}

/// Each coefficient's range over the image, for its scale and bias.
#[derive(Debug, Clone, Copy)]
struct Ranges([(f32, f32); TERMS]);

impl Ranges {
    fn new() -> Ranges {
        Ranges([(f32::MAX, f32::MIN); TERMS])
    }

    fn add(&mut self, k: usize, v: f32) {
        let (lo, hi) = &mut self.0[k];
        *lo = lo.min(v);
        *hi = hi.max(v);
    }

    /// One scale and bias per coefficient over the whole image, so that its range fills a byte.
    fn quantiser(&self) -> ([f32; TERMS], [i32; TERMS]) {
        let mut scale = [0f32; TERMS];
        let mut bias = [0i32; TERMS];
        for (k, &(lo, hi)) in self.0.iter().enumerate() {
            // 254 steps, so that the bias's rounding up keeps both ends inside 0–255.
            let range = hi - lo;
            scale[k] = if range > 0.0 { range / 254.0 } else { lo.abs().max(1e-6) / 254.0 };
            bias[k] = (-lo / scale[k]).ceil() as i32;
        }
        (scale, bias)
    }
}

/// Writes the file: header, then the R, G and B blocks, rows bottom to top, each row's
/// coefficients (`width × 6` per channel) from `row(channel, y, out)`.
fn write_rows(
    out: &mut impl std::io::Write,
    width: usize,
    height: usize,
    ranges: &Ranges,
    mut row: impl FnMut(usize, usize, &mut [f32]) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let (scale, bias) = ranges.quantiser();
    let words = |v: &[String]| v.join(" ");
    write!(
        out,
        "PTM_1.2\nPTM_FORMAT_RGB\n{width} {height}\n{}\n{}\n",
        words(&scale.iter().map(|s| format!("{s:e}")).collect::<Vec<_>>()),
        words(&bias.iter().map(|b| b.to_string()).collect::<Vec<_>>())
    )?;
    let mut values = vec![0f32; width * TERMS];
    let mut bytes = vec![0u8; width * TERMS];
    for c in 0..3 {
        for y in (0..height).rev() {
            row(c, y, &mut values)?;
            for (i, (b, &v)) in bytes.iter_mut().zip(&values).enumerate() {
                let k = i % TERMS;
                *b = (v / scale[k] + bias[k] as f32).round().clamp(0.0, 255.0) as u8;
            }
            out.write_all(&bytes)?;
        }
    }
    Ok(())
}

/// Fits `captured` and writes its PTM to `path`, streaming: the fits go band by band to a
/// scratch file beside `path` (18 f32 per pixel, far less than the samples), then the
/// file is written row by row from it and put in place atomically. Memory holds a band of
/// samples and a row, whatever the image size.
pub fn export(captured: &Captured, exposure: f64, path: &Path, progress: &dyn crate::jobs::ProgressSink) -> Result<(), ExportError> {
    use std::io::{BufWriter, Write};
    use std::os::unix::fs::FileExt;
    let write_error = |e: std::io::Error| ExportError::Write { path: path.to_path_buf(), message: e.to_string() };
    let (width, height) = (captured.width, captured.height);
    let pixels = width * height;
    let folder = crate::dataset::folder_of(path);
    let scratch = tempfile::tempfile_in(folder).map_err(write_error)?;
    // Pixel-major: pixel p's three channels × six terms at p · 72; background stays 0.
    const PIXEL: usize = 3 * TERMS * 4;
    scratch.set_len((pixels * PIXEL) as u64).map_err(write_error)?;
    let mut ranges = Ranges::new();
    let mut fitted = 0usize;
    fit_each(captured, exposure, progress, |p, fit| {
        let mut bytes = [0u8; PIXEL];
        for (c, channel) in fit.iter().enumerate() {
            for (k, &v) in channel.iter().enumerate() {
                let v = v as f32;
                ranges.add(k, v);
                bytes[(c * TERMS + k) * 4..][..4].copy_from_slice(&v.to_le_bytes());
            }
        }
        fitted += 1;
        scratch.write_all_at(&bytes, (p * PIXEL) as u64).map_err(write_error)
    })?;
    if fitted < pixels {
        // The background's zeros are coefficients of the image too.
        (0..TERMS).for_each(|k| ranges.add(k, 0.0));
    }
    let file = tempfile::NamedTempFile::new_in(folder).map_err(write_error)?;
    let mut out = BufWriter::new(file.as_file());
    let mut line = vec![0u8; width * PIXEL];
    let row = |c: usize, y: usize, values: &mut [f32]| {
        scratch.read_exact_at(&mut line, (y * width * PIXEL) as u64)?;
        for (x, v) in values.chunks_exact_mut(TERMS).enumerate() {
            for (k, o) in v.iter_mut().enumerate() {
                let at = x * PIXEL + (c * TERMS + k) * 4;
                *o = f32::from_le_bytes([line[at], line[at + 1], line[at + 2], line[at + 3]]);
            }
        }
        Ok(())
    };
    write_rows(&mut out, width, height, &ranges, row).map_err(write_error)?;
    out.flush().map_err(write_error)?;
    drop(out);
    file.as_file().sync_all().map_err(write_error)?;
    file.persist(path).map_err(|e| write_error(e.error))?;
    crate::dataset::sync_dir(folder).map_err(|e| ExportError::Write { path: path.to_path_buf(), message: e.to_string() })?;
    Ok(())
}

/// Reads a `PTM_FORMAT_RGB` file back (dequantised).
pub fn decode(bytes: &[u8]) -> Result<Ptm, ExportError> {
    let bad = |what: &str| ExportError::Malformed(format!("not a PTM_FORMAT_RGB file: {what}"));
    let mut at = 0;
    let mut line = || -> Result<String, ExportError> {
        let end = bytes[at..].iter().position(|&b| b == b'\n').ok_or_else(|| bad("header cut short"))?;
        let text = String::from_utf8_lossy(&bytes[at..at + end]).trim().to_string();
        at += end + 1;
        Ok(text)
    };
    if line()? != "PTM_1.2" || line()? != "PTM_FORMAT_RGB" {
        return Err(bad("its first lines are not PTM_1.2 / PTM_FORMAT_RGB"));
    }
    let size: Vec<usize> = line()?.split_whitespace().map(str::parse).collect::<Result<_, _>>().map_err(|_| bad("size"))?;
    let scale: Vec<f32> = line()?.split_whitespace().map(str::parse).collect::<Result<_, _>>().map_err(|_| bad("scales"))?;
    let bias: Vec<i32> = line()?.split_whitespace().map(str::parse).collect::<Result<_, _>>().map_err(|_| bad("biases"))?;
    let [width, height] = size[..] else { return Err(bad("size")) };
    if scale.len() != TERMS || bias.len() != TERMS {
        return Err(bad("six scales and six biases"));
    }
    let pixels = width * height;
    let body = &bytes[at..];
    if body.len() != 3 * pixels * TERMS {
        return Err(bad(&format!("{} coefficient bytes for {width} × {height} pixels, expected {}", body.len(), 3 * pixels * TERMS)));
    }
    let mut coefficients = vec![0f32; 3 * pixels * TERMS];
    for c in 0..3 {
        for (row, y) in (0..height).rev().enumerate() {
            for x in 0..width {
                let from = ((c * height + row) * width + x) * TERMS;
                let to = (c * pixels + y * width + x) * TERMS;
                for k in 0..TERMS {
                    coefficients[to + k] = scale[k] * (f32::from(body[from + k]) - bias[k] as f32);
                }
            }
        }
    }
    Ok(Ptm { width, height, coefficients })
}
