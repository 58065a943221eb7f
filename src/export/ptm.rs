//! `.ptm` export (HP Labs' PTM 1.2, `PTM_FORMAT_RGB`): per pixel and channel, the six
//! biquadratic coefficients fitted to the samples by least squares (the `ptm` method's
//! basis) in the camera's frame, on display values, as RTIViewer expects ([`super::fit`]).
//! Each coefficient is quantised to a byte with one scale and bias over the image
//! (c = scale · (byte − bias)), in 0–255 display units. Blocks are R, G, B; rows run
//! bottom to top.

use std::path::Path;

use std::io::Write;

use super::coefficients::Coefficients;
use super::fit::{fit_each, Basis, FitReport, Lights};
use super::ExportError;
use crate::dataset::read::Captured;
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
    /// The display value (0–255, unclipped) of pixel `p`, channel `c`, lit from `d` (a
    /// unit direction in the camera's frame).
    pub fn evaluate(&self, p: usize, c: usize, d: [f64; 3]) -> f64 {
        let b = basis(d);
        let at = (c * self.width * self.height + p) * TERMS;
        (0..TERMS).map(|k| f64::from(self.coefficients[at + k]) * b[k]).sum()
    }
}

/// Fits every object pixel of `captured` into memory (the rest stay 0), over every light
/// in front of the camera: for tests and small images; [`export`] streams instead.
pub fn fit(captured: &Captured, exposure: f64) -> Result<Ptm, ExportError> {
    let pixels = captured.width * captured.height;
    let all: Vec<usize> = (0..captured.manifest.sample.len()).collect();
    let lights = Lights::in_front(captured, &captured.camera_frame()?, &all);
    let mut coefficients = vec![0f32; 3 * pixels * TERMS];
    fit_each(captured, &lights, Basis::Ptm, exposure, &crate::jobs::Silent, |p, fit| {
        for (c, channel) in fit.iter().enumerate() {
            for (k, &v) in channel[..TERMS].iter().enumerate() {
                coefficients[(c * pixels + p) * TERMS + k] = (v * 255.0) as f32;
            }
        }
        Ok(())
    })?;
    Ok(Ptm { width: captured.width, height: captured.height, coefficients })
}

/// One scale and bias per coefficient over the whole image and all three channels, so
/// that its range fills a byte (c = scale · (byte − bias)).
fn quantiser(store: &Coefficients) -> ([f32; TERMS], [i32; TERMS]) {
    let mut scale = [0f32; TERMS];
    let mut bias = [0i32; TERMS];
    for k in 0..TERMS {
        let (lo, hi) = store.range_over_channels(k);
        // 254 steps, so that the bias's rounding up keeps both ends inside 0–255.
        let range = hi - lo;
        scale[k] = if range > 0.0 { range / 254.0 } else { lo.abs().max(1e-6) / 254.0 };
        bias[k] = (-lo / scale[k]).ceil() as i32;
    }
    (scale, bias)
}

/// Fits `captured` to `lights` and writes its PTM to `path`, streaming through a
/// [`Coefficients`] store; the file is put in place atomically.
pub fn export(captured: &Captured, lights: &Lights, exposure: f64, path: &Path, progress: &dyn crate::jobs::ProgressSink) -> Result<FitReport, ExportError> {
    let (width, height) = (captured.width, captured.height);
    // The file's coefficients are in 0–255 display units.
    let (store, report) = Coefficients::fitted(crate::dataset::folder_of(path), captured, lights, Basis::Ptm, exposure, 255.0, progress)?;
    let (scale, bias) = quantiser(&store);
    super::write_atomically(path, |out| {
        let words = |v: &[String]| v.join(" ");
        write!(
            out,
            "PTM_1.2\nPTM_FORMAT_RGB\n{width} {height}\n{}\n{}\n",
            words(&scale.iter().map(|s| format!("{s:e}")).collect::<Vec<_>>()),
            words(&bias.iter().map(|b| b.to_string()).collect::<Vec<_>>())
        )?;
        let mut values = Vec::new();
        let mut bytes = vec![0u8; width * TERMS];
        // Blocks R, G, B; rows bottom to top.
        for c in 0..3 {
            for y in (0..height).rev() {
                store.row(y, &mut values)?;
                for (x, pixel) in bytes.chunks_exact_mut(TERMS).enumerate() {
                    for (k, b) in pixel.iter_mut().enumerate() {
                        *b = (values[(x * 3 + c) * TERMS + k] / scale[k] + bias[k] as f32).round().clamp(0.0, 255.0) as u8;
                    }
                }
                out.write_all(&bytes)?;
            }
        }
        Ok(())
    })?;
    Ok(report)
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
