//! `export`: a dataset to another tool's format. `ptm` is built; `rti` (HSH) and `relight`
//! (info.json) are named so that asking for them says they are not built yet.

use std::path::PathBuf;

use super::JobError;
use crate::dataset::read::Captured;
use crate::export::ptm;

/// The formats `export` knows of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// PTM 1.2 `PTM_FORMAT_RGB`, for RTIViewer.
    Ptm,
    /// Universal RTI, HSH (not built yet).
    Rti,
    /// relight's and OpenLIME's `info.json` folder (not built yet).
    Relight,
}

impl std::str::FromStr for Format {
    type Err = String;

    fn from_str(s: &str) -> Result<Format, String> {
        match s {
            "ptm" => Ok(Format::Ptm),
            "rti" => Ok(Format::Rti),
            "relight" => Ok(Format::Relight),
            other => Err(format!("`{other}`: the formats are ptm (built), rti and relight (not built yet)")),
        }
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Format::Ptm => "ptm",
            Format::Rti => "rti",
            Format::Relight => "relight",
        })
    }
}

#[derive(Debug, Clone)]
pub struct ExportSpec {
    /// A dataset (a capture, or one made by `import`).
    pub dataset: PathBuf,
    pub format: Format,
    /// The radiance per unit irradiance shown as white (default: the 99.5th percentile of
    /// the object's samples).
    pub exposure: Option<f64>,
    /// The file to write.
    pub out: PathBuf,
}

/// What an export wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    pub width: usize,
    pub height: usize,
    pub exposure: f64,
    pub bytes: u64,
}

/// Runs `export`. `Ok(None)`: the format is one that is not built yet, and nothing was done.
pub fn export(spec: &ExportSpec, progress: &dyn super::ProgressSink) -> Result<Option<Exported>, JobError> {
    if spec.format != Format::Ptm {
        return Ok(None);
    }
    if let Some(e) = spec.exposure {
        if !(e.is_finite() && e > 0.0) {
            return Err(JobError::Invalid(format!("--exposure {e}: give the positive radiance per unit irradiance that is to show as white")));
        }
    }
    super::refuse_output_inside(&spec.dataset, &spec.out)?;
    let captured = Captured::open(&spec.dataset)?;
    if captured.manifest.sample.len() < crate::recon::ptm::TERMS {
        return Err(JobError::Invalid(format!(
            "{}: a PTM has {} coefficients per channel, so it needs at least {} samples; the dataset has {}",
            spec.dataset.display(),
            crate::recon::ptm::TERMS,
            crate::recon::ptm::TERMS,
            captured.manifest.sample.len()
        )));
    }
    let object = captured.object_pixels();
    let exposure = match spec.exposure {
        Some(e) => e,
        None => ptm::auto_exposure(&captured, &object)?,
    };
    tracing::info!("fitting the PTM of {} pixels, white at {exposure:.4}", object.len());
    ptm::export(&captured, exposure, &spec.out, progress)?;
    let bytes = std::fs::metadata(&spec.out).map(|m| m.len()).unwrap_or(0);
    Ok(Some(Exported { width: captured.width, height: captured.height, exposure, bytes }))
}
