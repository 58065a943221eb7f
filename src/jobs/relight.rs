//! `relight`: a field under new lighting, one frame at a time; each frame's lighting is
//! made, projected and written before the next, so an animation of any length holds one
//! frame in memory.

use std::path::{Path, PathBuf};

use reflectrig_core::image_io::{write_exr, write_preview};
use reflectrig_core::sphere::LatLong;

use super::{JobError, ProgressSink};
use crate::field::file::Reader;
use crate::relight::{project_field, relight, LightSpec};
use crate::wavelet::Kernel;

/// What to relight, under what, and where the frames go.
#[derive(Debug, Clone)]
pub struct RelightSpec {
    /// A field file written by `process`.
    pub field: PathBuf,
    pub light: LightSpec,
    /// Where the frames go: `frame_NNNN.exr` (linear) and `frame_NNNN.png` (tone-mapped).
    pub out: PathBuf,
}

/// What `relight` did.
#[derive(Debug, Clone)]
pub struct Relit {
    pub frames: usize,
    /// Mean seconds per frame to relight, without writing.
    pub seconds_per_frame: f64,
}

pub fn relight_frames(spec: &RelightSpec, progress: &dyn ProgressSink) -> Result<Relit, JobError> {
    super::refuse_output_inside(&spec.field, &spec.out)?;
    let lightings = spec.light.lightings()?;
    let mut reader = Reader::open(&spec.field)?;
    let h = reader.header.clone();
    let kernel: Kernel = h.basis.parse().map_err(|e| JobError::Invalid(format!("{}: {e}", spec.field.display())))?;
    let grid = LatLong { cols: h.grid_cols, rows: h.grid_rows };
    let field = reader.read_all()?;
    std::fs::create_dir_all(&spec.out).map_err(JobError::write(&spec.out))?;
    progress.start(lightings.len() as u64, "frames");
    let mut busy = 0.0;
    for (f, lighting) in lightings.iter().enumerate() {
        let t = std::time::Instant::now();
        let image = relight(&field, &project_field(kernel, h.lattice.as_ref(), &grid, &lighting.on_grid(&grid)));
        busy += t.elapsed().as_secs_f64();
        write_frame(&spec.out, f, h.width, h.height, &image)?;
        progress.step();
    }
    progress.finish();
    Ok(Relit { frames: lightings.len(), seconds_per_frame: busy / lightings.len().max(1) as f64 })
}

fn write_frame(dir: &Path, f: usize, width: usize, height: usize, image: &[[f32; 3]]) -> Result<(), JobError> {
    write_exr(&dir.join(format!("frame_{f:04}.exr")), width, height, image)?;
    write_preview(&dir.join(format!("frame_{f:04}.png")), width, height, image)?;
    Ok(())
}
