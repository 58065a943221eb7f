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

/// The exposure that maps the 99.5th percentile of the object's sample values to white.
pub fn auto_exposure(captured: &Captured, pixels: &[usize]) -> Result<f64, ExportError> {
    // Every 8th sample is plenty for a percentile.
    let every: Vec<usize> = (0..captured.manifest.sample.len()).step_by(8).collect();
    let mut values: Vec<f32> = Vec::new();
    for s in every {
        let img = captured.sample(&captured.manifest.sample[s])?;
        values.extend(pixels.iter().flat_map(|&p| img.rgb[3 * p..3 * p + 3].iter().copied()).filter(|v| v.is_finite()));
    }
    values.sort_by(f32::total_cmp);
    let white = values.get(values.len() * 995 / 1000).copied().unwrap_or(0.0);
    Ok(if white > 0.0 { f64::from(white) } else { 1.0 })
}

/// Fits every object pixel of `captured` (the rest stay 0), band by band of the samples.
pub fn fit(captured: &Captured, exposure: f64) -> Result<Ptm, ExportError> {
    let (width, height) = (captured.width, captured.height);
    let pixels = captured.object_pixels();
    let directions = captured.directions();
    let n = directions.len();
    let a: Vec<f64> = directions.iter().flat_map(|&d| basis(d)).collect();
    let shared = pseudo_inverse(&a, n, TERMS, 0.0).map_err(|what| ExportError::Fit { pixel: 0, what })?;
    let display = |v: f32| f64::from(reflectrig_core::image_io::srgb_encode((f64::from(v) / exposure) as f32)) * 255.0;
    let mut coefficients = vec![0f32; 3 * width * height * TERMS];
    let image = width * height;
    let bands = Bands::new(&pixels, image, TILE_PIXELS, 0..image.div_ceil(TILE_PIXELS), n, BAND_BUDGET);
    for b in 0..bands.bands.len() {
        let stack = captured.stack(bands.band_pixels(b))?;
        let fitted: Vec<(usize, [[f64; TERMS]; 3])> = bands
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
        for (p, out) in fitted {
            for (c, channel) in out.iter().enumerate() {
                for (k, &v) in channel.iter().enumerate() {
                    coefficients[(c * width * height + p) * TERMS + k] = v as f32;
                }
            }
        }
    }
    Ok(Ptm { width, height, coefficients })
}

/// One scale and bias per coefficient over the whole image, so that its range fills a byte.
fn quantiser(ptm: &Ptm) -> ([f32; TERMS], [i32; TERMS]) {
    let mut scale = [0f32; TERMS];
    let mut bias = [0i32; TERMS];
    for k in 0..TERMS {
        let (lo, hi) = ptm.coefficients.iter().skip(k).step_by(TERMS).fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        // 254 steps, so that the bias's rounding up keeps both ends inside 0–255.
        let range = hi - lo;
        scale[k] = if range > 0.0 { range / 254.0 } else { lo.abs().max(1e-6) / 254.0 };
        bias[k] = (-lo / scale[k]).ceil() as i32;
    }
    (scale, bias)
}

/// The file's bytes: header, then the R, G and B blocks, rows bottom to top.
pub fn encode(ptm: &Ptm) -> Vec<u8> {
    let (scale, bias) = quantiser(ptm);
    let words = |v: &[String]| v.join(" ");
    let mut out = format!(
        "PTM_1.2\nPTM_FORMAT_RGB\n{} {}\n{}\n{}\n",
        ptm.width,
        ptm.height,
        words(&scale.iter().map(|s| format!("{s:e}")).collect::<Vec<_>>()),
        words(&bias.iter().map(|b| b.to_string()).collect::<Vec<_>>())
    )
    .into_bytes();
    let pixels = ptm.width * ptm.height;
    for c in 0..3 {
        for y in (0..ptm.height).rev() {
            for x in 0..ptm.width {
                let at = (c * pixels + y * ptm.width + x) * TERMS;
                out.extend((0..TERMS).map(|k| (ptm.coefficients[at + k] / scale[k] + bias[k] as f32).round().clamp(0.0, 255.0) as u8));
            }
        }
    }
    out
}

/// Writes `ptm` to `path` atomically (a reader never sees half a file).
pub fn write(ptm: &Ptm, path: &Path) -> Result<(), ExportError> {
    crate::dataset::write_atomic(path, &encode(ptm)).map_err(|e| ExportError::Write { path: path.to_path_buf(), message: e.to_string() })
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
