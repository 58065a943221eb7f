//! `.rti` export, universal RTI with hemispherical harmonics (`#HSH1.2`, RTI type 3), the
//! file RTIViewer 1.1 opens (`../shared/rti-formats.md`). After the text header come one
//! f32 scale and one f32 bias per term, shared by R, G and B, then a byte per coefficient,
//! pixel by pixel with rows from the top: the terms of R, then of G, then of B. A viewer
//! decodes c = byte / 255 · scale + bias and shows Σ c_k H_k in 0..1.

use std::io::Write;
use std::path::Path;

use super::coefficients::Coefficients;
use super::fit::{Basis, FitReport, Lights};
use super::ExportError;
use crate::dataset::read::Captured;

/// RTI type 3: hemispherical harmonics (RTIViewer opens no other type of `.rti`).
const HSH_TYPE: u32 = 3;
/// Basis type and bytes per element as relight and RTIBuilder write them.
const BASIS_TYPE: u32 = 2;

/// Per term over the image: scale = max − min, bias = min, so that 0..255 spans the range.
fn quantiser(store: &Coefficients) -> (Vec<f32>, Vec<f32>) {
    (0..store.terms)
        .map(|k| {
            let (lo, hi) = store.range_over_channels(k);
            (hi - lo, lo)
        })
        .unzip()
}

/// Fits `captured` to `lights` with `terms` HSH terms and writes the `.rti` to `path`.
pub fn export(
    captured: &Captured,
    lights: &Lights,
    terms: usize,
    exposure: f64,
    path: &Path,
    progress: &dyn crate::jobs::ProgressSink,
) -> Result<FitReport, ExportError> {
    let (width, height) = (captured.width, captured.height);
    let (store, report) = Coefficients::fitted(crate::dataset::folder_of(path), captured, lights, Basis::Hsh { terms }, exposure, 1.0, progress)?;
    let (scale, bias) = quantiser(&store);
    super::write_atomically(path, |out| {
        write!(out, "#HSH1.2\n{HSH_TYPE}\n{width} {height} 3\n{terms} {BASIS_TYPE} 1\n")?;
        for v in scale.iter().chain(&bias) {
            out.write_all(&v.to_le_bytes())?;
        }
        let mut values = Vec::new();
        let mut bytes = vec![0u8; width * 3 * terms];
        for y in 0..height {
            store.row(y, &mut values)?;
            // The store's row is already pixel, channel, term: the file's order.
            for (i, (b, &v)) in bytes.iter_mut().zip(&values).enumerate() {
                let k = i % terms;
                *b = if scale[k] > 0.0 { ((v - bias[k]) / scale[k] * 255.0).round().clamp(0.0, 255.0) as u8 } else { 0 };
            }
            out.write_all(&bytes)?;
        }
        Ok(())
    })?;
    Ok(report)
}
