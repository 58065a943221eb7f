//! `export`: a dataset to the RTI tools' formats: `ptm` and `rti` files, the `web`
//! folder of relight and OpenLIME, and `lp` folders of the samples. Every option is
//! checked against the format before anything is read, and nothing is written under the
//! output's name until the export is whole.

use std::path::{Path, PathBuf};

use super::eval::Subset;
use super::JobError;
use crate::dataset::read::Captured;
use crate::export::fit::{self, Basis, FitReport, Lights};
use crate::export::lp::{self, Images};
use crate::export::{ptm, rti, web, Staged};
use crate::recon::hsh;

/// The formats `export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// PTM 1.2 `PTM_FORMAT_RGB`, for RTIViewer: a file.
    Ptm,
    /// Universal RTI, HSH, for RTIViewer 1.1: a file.
    Rti,
    /// relight's and OpenLIME's `info.json` and JPEG planes: a folder.
    Web,
    /// An `.lp` file and the samples' images, for other fitters: a folder.
    Lp,
}

impl std::str::FromStr for Format {
    type Err = String;

    fn from_str(s: &str) -> Result<Format, String> {
        match s {
            "ptm" => Ok(Format::Ptm),
            "rti" => Ok(Format::Rti),
            "web" => Ok(Format::Web),
            "lp" => Ok(Format::Lp),
            other => Err(format!("`{other}`: the formats are ptm, rti, web (relight and OpenLIME) and lp")),
        }
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Format::Ptm => "ptm",
            Format::Rti => "rti",
            Format::Web => "web",
            Format::Lp => "lp",
        })
    }
}

/// The basis of a web folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WebBasis {
    Ptm,
    Hsh,
}

impl std::str::FromStr for WebBasis {
    type Err = String;

    fn from_str(s: &str) -> Result<WebBasis, String> {
        match s {
            "ptm" => Ok(WebBasis::Ptm),
            "hsh" => Ok(WebBasis::Hsh),
            other => Err(format!("`{other}`: a web folder's basis is ptm or hsh")),
        }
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
    /// HSH terms (rti: 4 or 9, default 9; web hsh: 9).
    pub terms: Option<usize>,
    /// The web folder's basis (default hsh).
    pub basis: Option<WebBasis>,
    /// Deep-zoom tiles for the web folder.
    pub tiles: bool,
    /// The samples to export or fit (default all).
    pub subset: Option<Subset>,
    /// What an lp folder's images hold (default exr).
    pub images: Option<Images>,
    /// Replace a non-empty output folder.
    pub force: bool,
    /// The file (ptm, rti) or folder (web, lp) to write.
    pub out: PathBuf,
}

impl ExportSpec {
    /// A spec with every option at its default.
    pub fn new(dataset: &Path, format: Format, out: &Path) -> ExportSpec {
        ExportSpec {
            dataset: dataset.to_path_buf(),
            format,
            exposure: None,
            terms: None,
            basis: None,
            tiles: false,
            subset: None,
            images: None,
            force: false,
            out: out.to_path_buf(),
        }
    }

    /// The basis of a fitted format, with the options checked against the format; `None`
    /// for lp, which fits nothing.
    fn basis(&self) -> Result<Option<Basis>, JobError> {
        let invalid = |why: String| Err(JobError::Invalid(why));
        let f = self.format;
        if self.basis.is_some() && f != Format::Web {
            return invalid(format!("--basis is for --format web; --format {f} has its own basis"));
        }
        if self.tiles && f != Format::Web {
            return invalid(format!("--tiles is for --format web; --format {f} is not tiled"));
        }
        if self.images.is_some() && f != Format::Lp {
            return invalid(format!("--images is for --format lp; --format {f} stores fitted coefficients, not images"));
        }
        let hsh_terms = |allowed: &[usize], who: &str| -> Result<usize, JobError> {
            let terms = self.terms.unwrap_or(hsh::MAX_TERMS);
            if !allowed.contains(&terms) {
                // Only more terms than H8's nine are beyond every viewer.
                let beyond = if terms > hsh::MAX_TERMS {
                    "; the hemispherical harmonics past H8 are read by no common viewer (RTIViewer's arrays hold 9 terms)"
                } else {
                    ""
                };
                return Err(JobError::Invalid(format!("--terms {terms}: {who}{beyond}")));
            }
            Ok(terms)
        };
        Ok(match (f, self.basis.unwrap_or(WebBasis::Hsh)) {
            (Format::Lp, _) | (Format::Ptm, _) if self.terms.is_some() => {
                return invalid(format!(
                    "--terms is for --format rti and web with --basis hsh; --format {f} has {}",
                    if f == Format::Ptm { "six fixed terms" } else { "no fit" }
                ))
            }
            (Format::Lp, _) => None,
            (Format::Ptm, _) => Some(Basis::Ptm),
            (Format::Rti, _) => Some(Basis::Hsh { terms: hsh_terms(&hsh::TERM_COUNTS, "an .rti file holds 4 or 9 terms")? }),
            (Format::Web, WebBasis::Ptm) if self.terms.is_some_and(|t| t != crate::recon::ptm::TERMS) => {
                return invalid("--terms: a PTM web folder has six terms; --terms is for --basis hsh".into())
            }
            (Format::Web, WebBasis::Ptm) => Some(Basis::Ptm),
            (Format::Web, WebBasis::Hsh) => {
                Some(Basis::Hsh { terms: hsh_terms(&[hsh::MAX_TERMS], "OpenLIME's and relight's web viewers evaluate 9 HSH terms")? })
            }
        })
    }
}

/// What an export wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    pub width: usize,
    pub height: usize,
    pub exposure: f64,
    /// The basis fitted, for the fitted formats.
    pub basis: Option<Basis>,
    /// The fit's quality, for the fitted formats.
    pub fit: Option<FitReport>,
    /// Lights exported (lp) or fitted to, and lights left out behind the image plane.
    pub lights: usize,
    pub behind: usize,
    /// Bytes written: the file's, or every file's in the folder.
    pub bytes: u64,
}

impl ExportSpec {
    /// Checks the options against each other, without touching a file: what a bad command
    /// line gets told before anything is read.
    pub fn check(&self) -> Result<(), JobError> {
        self.basis()?;
        if let Some(e) = self.exposure {
            if !(e.is_finite() && e > 0.0) {
                return Err(JobError::Invalid(format!("--exposure {e:?}: give the positive radiance per unit irradiance that is to show as white")));
            }
        }
        if !self.is_folder() && self.force {
            return Err(JobError::Invalid(format!("--force is for the folder formats (web, lp); --format {} replaces its file whole", self.format)));
        }
        Ok(())
    }

    fn is_folder(&self) -> bool {
        matches!(self.format, Format::Web | Format::Lp)
    }
}

/// Runs `export`.
pub fn export(spec: &ExportSpec, progress: &dyn super::ProgressSink) -> Result<Exported, JobError> {
    spec.check()?;
    let basis = spec.basis()?;
    super::refuse_output_inside("--out", &spec.dataset, &spec.out)?;
    let folder = spec.is_folder();
    if !folder {
        super::output_file("--out", &spec.out)?;
    }
    // Refused before the dataset is read, so that a wrong output costs nothing.
    let staged = if folder { Some(Staged::new(&spec.out, spec.force)?) } else { None };
    let captured = Captured::open(&spec.dataset)?;
    let samples = match spec.subset {
        Some(subset) => subset.indices(&captured)?,
        None => (0..captured.manifest.sample.len()).collect(),
    };
    let lights = Lights::in_front(&captured, &captured.camera_frame()?, &samples);
    tracing::info!("{} of {} lights in front of the camera ({} behind the image plane, left out)", lights.samples.len(), samples.len(), lights.behind);
    if spec.format == Format::Lp && lights.samples.len() > lp::RELIGHT_MAX_LIGHTS {
        tracing::warn!("{} lights: relight's .lp reader refuses more than {}; give --subset 320 for it", lights.samples.len(), lp::RELIGHT_MAX_LIGHTS);
    }
    let exposure = match spec.exposure {
        Some(e) => e,
        None => fit::auto_exposure(&captured, &captured.object_pixels())?,
    };
    let fit = match (spec.format, basis) {
        (Format::Ptm, _) => Some(ptm::export(&captured, &lights, exposure, &spec.out, progress)?),
        (Format::Rti, Some(Basis::Hsh { terms })) => Some(rti::export(&captured, &lights, terms, exposure, &spec.out, progress)?),
        (Format::Web, Some(basis)) => {
            Some(web::export(&captured, &lights, basis, exposure, spec.tiles, staged.as_ref().map_or(&spec.out, |s| s.path()), progress)?)
        }
        (Format::Lp, _) => {
            lp::export(&captured, &lights, spec.images.unwrap_or(Images::Exr), exposure, staged.as_ref().map_or(&spec.out, |s| s.path()), progress)?;
            None
        }
        (format, basis) => return Err(JobError::Invalid(format!("--format {format} with basis {basis:?}"))),
    };
    if let Some(staged) = staged {
        staged.commit()?;
    }
    Ok(Exported {
        width: captured.width,
        height: captured.height,
        exposure,
        basis,
        fit,
        lights: lights.samples.len(),
        behind: lights.behind,
        bytes: bytes_under(&spec.out),
    })
}

/// The bytes of a file, or of every file under a folder.
fn bytes_under(path: &Path) -> u64 {
    match std::fs::metadata(path) {
        Ok(m) if m.is_dir() => std::fs::read_dir(path).into_iter().flatten().flatten().map(|e| bytes_under(&e.path())).sum(),
        Ok(m) => m.len(),
        Err(_) => 0,
    }
}
