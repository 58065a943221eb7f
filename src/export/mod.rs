//! Export of a capture to other tools' formats. Built: `.ptm` (PTM_FORMAT_RGB, for
//! RTIViewer and every PTM reader). Not yet: `.rti` (HSH) and relight's `info.json`.

pub mod ptm;

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The dataset could not be read.
    #[error(transparent)]
    Read(#[from] crate::dataset::read::ReadError),
    /// A pixel's least-squares fit failed (its valid samples span too little).
    #[error("pixel {pixel}: {what}")]
    Fit { pixel: usize, what: String },
    /// The output could not be written.
    #[error("cannot write {}: {message}", .path.display())]
    Write { path: std::path::PathBuf, message: String },
    /// A `.ptm` file that is not one this module reads.
    #[error("{0}")]
    Malformed(String),
}
