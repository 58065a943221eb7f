//! `reflectrig process` (reconstruct → transform → select → write, tile by tile) and
//! `reflectrig relight` (a field under new lighting, frame by frame).

use std::path::{Path, PathBuf};

use anyhow::Context;
use rayon::prelude::*;

use crate::capture::read::Captured;
use crate::field::file::{Header, Precision, Reader, Writer};
use crate::field::{Compressor, Rule, Sparse};
use crate::recon::tile::reconstruct_tile;
use crate::recon::{self, Target};
use crate::relight::{project, relight, Light};
use crate::sphere::LatLong;
use crate::wavelet::Kernel;

/// Image pixels per field tile.
pub const TILE_PIXELS: usize = 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Basis {
    Haar,
    Legall53,
    Cdf97,
}

impl Basis {
    /// The basis of a kernel name (`haar`, `legall53`, `cdf97`).
    pub fn from_name(name: &str) -> Option<Basis> {
        [Basis::Haar, Basis::Legall53, Basis::Cdf97].into_iter().find(|b| b.kernel().name() == name)
    }

    pub fn kernel(self) -> Kernel {
        match self {
            Basis::Haar => Kernel::Haar,
            Basis::Legall53 => Kernel::LeGall53,
            Basis::Cdf97 => Kernel::Cdf97,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct ProcessArgs {
    pub dataset: PathBuf,
    /// The reconstruction method (as for eval).
    #[arg(long, default_value = "mba")]
    pub method: String,
    #[arg(long, value_enum, default_value_t = Basis::Cdf97)]
    pub basis: Basis,
    /// Keep the K largest coefficients per pixel.
    #[arg(long, conflicts_with = "threshold", required_unless_present = "threshold")]
    pub coeffs: Option<usize>,
    /// Keep per pixel the fewest that hold the relative L2 error under T (a fraction: 0.002 is 0.2 %).
    #[arg(long)]
    pub threshold: Option<f64>,
    #[arg(long, value_enum, default_value_t = Precision::F16)]
    pub precision: Precision,
    /// The field file to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// Where a capture's `[processing]` hand-off writes its field: `<DATASET>.field` beside it.
pub fn processed_field(dataset: &Path) -> PathBuf {
    super::eval::beside(dataset, ".field")
}

/// What `process` did.
pub struct Processed {
    pub pixels: usize,
    pub average_coefficients: f64,
    pub bytes: u64,
    pub seconds: f64,
}

pub fn process(args: &ProcessArgs) -> anyhow::Result<Processed> {
    let started = std::time::Instant::now();
    let grid = LatLong::RIG;
    let rule = Rule::from_options(args.coeffs, args.threshold, grid.len())?;
    let method = recon::parse(&args.method)?;
    let captured = Captured::open(&args.dataset)?;
    let object = captured.object_pixels();
    let scratch = crate::capture::dataset::folder_of(&args.out);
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
    let compressor = Compressor::new(args.basis.kernel(), grid, rule);
    let (kind, value) = rule.describe();
    let header = Header {
        width: captured.width,
        height: captured.height,
        grid_cols: grid.cols,
        grid_rows: grid.rows,
        basis: args.basis.kernel().name().into(),
        method: method.name(),
        rule: kind.into(),
        value,
        precision: args.precision,
        directions: captured.manifest.direction_set.clone(),
        source: args.dataset.display().to_string(),
        tile_pixels: TILE_PIXELS,
    };
    let mut writer = Writer::create(&args.out, header)?;
    let pixels = captured.width * captured.height;
    let tiles = pixels.div_ceil(TILE_PIXELS);
    let progress = super::progress_bar(tiles as u64, "tiles");
    let mut kept = 0usize;
    // A batch of field tiles in parallel, written in order; memory holds one batch.
    let batch = 2 * rayon::current_num_threads();
    for first in (0..tiles).step_by(batch) {
        let out: Vec<Vec<Sparse>> = (first..(first + batch).min(tiles))
            .into_par_iter()
            .map(|t| -> anyhow::Result<Vec<Sparse>> {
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
            .collect::<anyhow::Result<_>>()?;
        for tile in out {
            kept += tile.iter().map(|p| p.indices.len()).sum::<usize>();
            writer.tile(&tile)?;
            progress.inc(1);
        }
    }
    writer.finish()?;
    progress.finish_and_clear();
    let bytes = std::fs::metadata(&args.out).map(|m| m.len()).unwrap_or(0);
    tracing::info!("peak memory {:.0} MB", peak_memory_mb());
    Ok(Processed {
        pixels: object.len(),
        average_coefficients: kept as f64 / object.len().max(1) as f64,
        bytes,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// This process's peak resident memory so far, in MB.
pub fn peak_memory_mb() -> f64 {
    nix::sys::resource::getrusage(nix::sys::resource::UsageWho::RUSAGE_SELF).map_or(f64::NAN, |u| u.max_rss() as f64 / 1024.0)
}

#[derive(Debug, clap::Args)]
pub struct RelightArgs {
    /// A field file written by `process`.
    pub field: PathBuf,
    /// dir:THETA:PHI, sliver:AZIMUTH:WIDTH, sliver-anim:FRAMES:WIDTH or env:FILE.exr[:ROTATION] (degrees).
    #[arg(long)]
    pub light: String,
    /// Where the frames go: frame_NNNN.exr (linear) and frame_NNNN.png (tone-mapped).
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `relight`; returns the frames written and the mean seconds per frame (relighting
/// only, without writing).
pub fn relight_frames(args: &RelightArgs) -> anyhow::Result<(usize, f64)> {
    let light = Light::parse(&args.light)?;
    let mut reader = Reader::open(&args.field)?;
    let h = reader.header.clone();
    let kernel = Kernel::ALL.into_iter().find(|k| k.name() == h.basis).with_context(|| format!("{}: unknown basis `{}`", args.field.display(), h.basis))?;
    let grid = LatLong { cols: h.grid_cols, rows: h.grid_rows };
    let field = reader.read_all()?;
    let frames = light.frames(&grid)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let progress = super::progress_bar(frames.len() as u64, "frames");
    let mut busy = 0.0;
    for (f, radiance) in frames.iter().enumerate() {
        let t = std::time::Instant::now();
        let image = relight(&field, &project(kernel, &grid, radiance));
        busy += t.elapsed().as_secs_f64();
        write_frame(&args.out, f, h.width, h.height, &image)?;
        progress.inc(1);
    }
    progress.finish_and_clear();
    Ok((frames.len(), busy / frames.len().max(1) as f64))
}

fn write_frame(dir: &Path, f: usize, width: usize, height: usize, image: &[[f32; 3]]) -> anyhow::Result<()> {
    reflectrig_sim::output::write_exr(&dir.join(format!("frame_{f:04}.exr")), width, height, image).map_err(anyhow::Error::msg)?;
    reflectrig_sim::output::write_preview(&dir.join(format!("frame_{f:04}.png")), width, height, image).map_err(anyhow::Error::msg)
}
