//! `reflectrig export`: a dataset to another tool's format. `ptm` is built; `rti` (HSH)
//! and `relight` (info.json) are not yet, and say so.

use std::path::PathBuf;

use anyhow::{bail, Result};

use crate::capture::read::Captured;
use crate::export::ptm;

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// A dataset (a capture, or one made by `import`).
    pub dataset: PathBuf,
    /// ptm: PTM 1.2 RGB for RTIViewer. (rti and relight are not built yet.)
    #[arg(long, default_value = "ptm")]
    pub format: String,
    /// The radiance per unit irradiance shown as white (default: the 99.5th percentile
    /// of the object's samples).
    #[arg(long)]
    pub exposure: Option<f64>,
    /// The file to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// What an export wrote.
pub struct Exported {
    pub width: usize,
    pub height: usize,
    pub exposure: f64,
    pub bytes: u64,
}

/// Runs `export`. `Ok(None)`: the format is one that is not built yet.
pub fn export(args: &ExportArgs) -> Result<Option<Exported>> {
    match args.format.as_str() {
        "ptm" => {}
        "rti" | "relight" => return Ok(None),
        other => bail!("--format {other}: the formats are ptm (built), rti and relight (not built yet)"),
    }
    if let Some(e) = args.exposure {
        if !(e.is_finite() && e > 0.0) {
            bail!("--exposure {e}: give the positive radiance per unit irradiance that is to show as white");
        }
    }
    let captured = Captured::open(&args.dataset)?;
    let object = captured.object_pixels();
    let exposure = match args.exposure {
        Some(e) => e,
        None => ptm::auto_exposure(&captured, &object)?,
    };
    let scratch = crate::capture::dataset::folder_of(&args.out);
    tracing::info!("fitting the PTM of {} pixels, white at {exposure:.4}", object.len());
    let fitted = ptm::fit(&captured, exposure, scratch)?;
    ptm::write(&fitted, &args.out)?;
    let bytes = std::fs::metadata(&args.out).map(|m| m.len()).unwrap_or(0);
    Ok(Some(Exported { width: fitted.width, height: fitted.height, exposure, bytes }))
}
