//! A fit's coefficients between the fit and the file: the fit comes band by band of the
//! samples, in pixel order within a band, while every file wants its quantiser's ranges
//! first and then rows in its own order. So the coefficients go to an unnamed scratch
//! file beside the output (3 × terms f32 per pixel, far less than the samples), with each
//! (channel, term)'s range kept on the way; memory holds a row, whatever the image size.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::Path;

use super::fit::{fit_each, Basis, FitReport, Lights, PixelFit, MAX_TERMS};
use super::ExportError;
use crate::dataset::read::Captured;

pub struct Coefficients {
    file: File,
    pub width: usize,
    pub height: usize,
    pub terms: usize,
    /// `ranges[channel · terms + term]`: (lowest, highest) over the image.
    ranges: Vec<(f32, f32)>,
    fitted: usize,
}

impl Coefficients {
    /// An all-zero store (the background's coefficients) in `folder`.
    pub fn new(folder: &Path, width: usize, height: usize, terms: usize) -> std::io::Result<Coefficients> {
        let file = tempfile::tempfile_in(folder)?;
        file.set_len((width * height * 3 * terms * 4) as u64)?;
        Ok(Coefficients { file, width, height, terms, ranges: vec![(f32::MAX, f32::MIN); 3 * terms], fitted: 0 })
    }

    /// Fits `captured` to `lights` in `basis` into a store in `folder`, each value times
    /// `unit` (the file's units per display unit): what every fitted format starts with.
    pub fn fitted(
        folder: &Path,
        captured: &Captured,
        lights: &Lights,
        basis: Basis,
        exposure: f64,
        unit: f64,
        progress: &dyn crate::jobs::ProgressSink,
    ) -> Result<(Coefficients, FitReport), ExportError> {
        let scratch = |e: std::io::Error| ExportError::Write { path: folder.to_path_buf(), message: format!("the fit's scratch file beside the output: {e}") };
        let mut store = Coefficients::new(folder, captured.width, captured.height, basis.terms()).map_err(scratch)?;
        let report = fit_each(captured, lights, basis, exposure, progress, |p, fit| store.put(p, fit, unit).map_err(scratch))?;
        Ok((store, report))
    }

    fn record(&self) -> usize {
        3 * self.terms * 4
    }

    /// Stores pixel `p`'s fit, each value times `unit` (the file's units per display unit).
    pub fn put(&mut self, p: usize, fit: &PixelFit, unit: f64) -> std::io::Result<()> {
        let mut bytes = [0u8; 3 * MAX_TERMS * 4];
        for (c, channel) in fit.iter().enumerate() {
            for (k, &v) in channel[..self.terms].iter().enumerate() {
                let v = (v * unit) as f32;
                let (lo, hi) = &mut self.ranges[c * self.terms + k];
                *lo = lo.min(v);
                *hi = hi.max(v);
                bytes[(c * self.terms + k) * 4..][..4].copy_from_slice(&v.to_le_bytes());
            }
        }
        self.fitted += 1;
        self.file.write_all_at(&bytes[..self.record()], (p * self.record()) as u64)
    }

    /// The range of `term` of `channel` over the whole image, the background's zeros
    /// included when the image has background.
    pub fn range(&self, channel: usize, term: usize) -> (f32, f32) {
        let (lo, hi) = self.ranges[channel * self.terms + term];
        if self.fitted == 0 {
            (0.0, 0.0)
        } else if self.fitted < self.width * self.height {
            (lo.min(0.0), hi.max(0.0))
        } else {
            (lo, hi)
        }
    }

    /// The range of `term` over all three channels.
    pub fn range_over_channels(&self, term: usize) -> (f32, f32) {
        (0..3).map(|c| self.range(c, term)).fold((f32::MAX, f32::MIN), |(a, b), (lo, hi)| (a.min(lo), b.max(hi)))
    }

    /// Row `y` (from the top): `values[(x · 3 + channel) · terms + term]`.
    pub fn row(&self, y: usize, values: &mut Vec<f32>) -> std::io::Result<()> {
        let mut bytes = vec![0u8; self.width * self.record()];
        self.file.read_exact_at(&mut bytes, (y * self.width * self.record()) as u64)?;
        values.clear();
        values.extend(bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
        Ok(())
    }
}
