//! `process`: reconstruct each object pixel on the lat-long grid, transform it, keep its
//! largest coefficients, and write the field file tile by tile. Memory holds one batch of
//! tiles; the samples are first rearranged on disk into tiles of pixels.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use reflectrig_core::sphere::LatLong;

use super::{JobError, ProgressSink};
use crate::dataset::read::{Captured, TILE_PIXELS};
use crate::field::file::{Header, Precision, Writer};
use crate::field::{Compressor, Rule, Sparse};
use crate::recon::tile::reconstruct_tile;
use crate::recon::{Method, Target};
use crate::wavelet::Kernel;

/// What to process, and into what.
#[derive(Debug, Clone)]
pub struct ProcessSpec {
    pub dataset: PathBuf,
    pub method: Method,
    pub basis: Kernel,
    pub rule: Rule,
    pub precision: Precision,
    /// The field file to write (atomically: nothing is at this name until it is whole).
    pub out: PathBuf,
}

impl ProcessSpec {
    /// The spec of a capture's `[processing]` hand-off: the config's choices, into
    /// `<DATASET>.field` beside the dataset.
    pub fn hand_off(dataset: &Path, processing: &crate::rig::config::Processing) -> ProcessSpec {
        ProcessSpec {
            dataset: dataset.to_path_buf(),
            method: processing.method,
            basis: processing.basis,
            rule: processing.selection,
            precision: Precision::F16,
            out: processed_field(dataset),
        }
    }
}

/// Where a capture's `[processing]` hand-off writes its field: `<DATASET>.field` beside it.
pub fn processed_field(dataset: &Path) -> PathBuf {
    super::beside(dataset, ".field")
}

/// What `process` did.
#[derive(Debug, Clone)]
pub struct Processed {
    pub pixels: usize,
    pub average_coefficients: f64,
    pub bytes: u64,
    pub seconds: f64,
    pub peak_memory_mb: f64,
}

pub fn process(spec: &ProcessSpec, progress: &dyn ProgressSink) -> Result<Processed, JobError> {
    super::refuse_output_inside(&spec.dataset, &spec.out)?;
    let started = std::time::Instant::now();
    let grid = LatLong::RIG;
    let method = spec.method.reconstruction();
    let captured = Captured::open(&spec.dataset)?;
    let object = captured.object_pixels();
    let scratch = crate::dataset::folder_of(&spec.out);
    tracing::info!(
        "rearranging {} samples of {} pixels into tiles ({:.1} MB of temporary file in {})",
        captured.manifest.sample.len(),
        object.len(),
        (object.len() * captured.manifest.sample.len() * 13) as f64 / 1e6,
        scratch.display()
    );
    let store = captured.tile_store(&object, TILE_PIXELS, scratch)?;
    let target = Target::Grid(grid);
    let shared = method.operator(&captured.directions(), &target)?;
    let compressor = Compressor::new(spec.basis, grid, spec.rule);
    let (kind, value) = spec.rule.describe();
    let header = Header {
        width: captured.width,
        height: captured.height,
        grid_cols: grid.cols,
        grid_rows: grid.rows,
        basis: spec.basis.name().into(),
        method: method.name(),
        rule: kind.into(),
        value,
        precision: spec.precision,
        directions: captured.manifest.direction_set.clone(),
        source: spec.dataset.display().to_string(),
        tile_pixels: TILE_PIXELS,
    };
    let mut writer = Writer::create(&spec.out, header)?;
    let pixels = captured.width * captured.height;
    let tiles = pixels.div_ceil(TILE_PIXELS);
    progress.start(tiles as u64, "tiles");
    let mut kept = 0usize;
    // A batch of field tiles in parallel, written in order; memory holds one batch.
    let batch = 2 * rayon::current_num_threads();
    for first in (0..tiles).step_by(batch) {
        let out: Vec<Vec<Sparse>> = (first..(first + batch).min(tiles))
            .into_par_iter()
            .map(|t| -> Result<Vec<Sparse>, JobError> {
                let start = t * TILE_PIXELS;
                let stack = store.stack(t)?;
                let mut cells: Vec<Sparse> = vec![Sparse::default(); ((t + 1) * TILE_PIXELS).min(pixels) - start];
                let step = crate::recon::tile::tile_pixels(grid.len());
                for s in (0..stack.pixels).step_by(step) {
                    let sub = s..(s + step).min(stack.pixels);
                    let (values, _) = reconstruct_tile(method.as_ref(), shared.as_ref(), &stack, &target, sub.clone())?;
                    for (rgb, k) in crate::recon::tile::pixel_channels(&values, sub.len(), grid.len()).into_iter().zip(sub) {
                        cells[store.pixels(t)[k] - start] = compressor.compress(rgb);
                    }
                }
                Ok(cells)
            })
            .collect::<Result<_, _>>()?;
        for tile in out {
            kept += tile.iter().map(|p| p.indices.len()).sum::<usize>();
            writer.tile(&tile)?;
            progress.step();
        }
    }
    writer.finish()?;
    progress.finish();
    let bytes = std::fs::metadata(&spec.out).map(|m| m.len()).unwrap_or(0);
    let peak_memory_mb = super::peak_memory_mb();
    tracing::info!("peak memory {peak_memory_mb:.0} MB");
    Ok(Processed {
        pixels: object.len(),
        average_coefficients: kept as f64 / object.len().max(1) as f64,
        bytes,
        seconds: started.elapsed().as_secs_f64(),
        peak_memory_mb,
    })
}
