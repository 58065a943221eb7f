//! Export of a capture to the RTI tools' formats (`../shared/rti-formats.md`): `.ptm`
//! (PTM 1.2 RGB), `.rti` (universal RTI, HSH) and relight's and OpenLIME's web folder,
//! each fitted in the camera's frame ([`fit`]); and `.lp` folders of the samples
//! themselves, for other fitters. Files are written beside their final name and put in
//! place whole; folders are built beside theirs and renamed into place.

pub mod coefficients;
pub mod fit;
pub mod lp;
pub mod ptm;
pub mod rti;
pub mod web;

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The dataset could not be read.
    #[error(transparent)]
    Read(#[from] crate::dataset::read::ReadError),
    /// A pixel's least-squares fit failed (its valid samples span too little).
    #[error("pixel {pixel}: {what}")]
    Fit { pixel: usize, what: String },
    /// Too few lights in front of the camera for the basis.
    #[error("{terms} terms need at least {terms} lights in front of the camera; the dataset has {lights} ({behind} more are behind the image plane)")]
    TooFewLights { terms: usize, lights: usize, behind: usize },
    /// The output could not be written.
    #[error("cannot write {}: {message}", .path.display())]
    Write { path: PathBuf, message: String },
    /// The image is too large for the format without tiles.
    #[error("{0}")]
    TooLarge(String),
    /// A `.ptm` file that is not one this module reads.
    #[error("{0}")]
    Malformed(String),
}

impl ExportError {
    /// Wraps an I/O error while writing `path`.
    pub fn write(path: &Path) -> impl Fn(std::io::Error) -> ExportError + '_ {
        move |e| ExportError::Write { path: path.to_path_buf(), message: e.to_string() }
    }
}

/// What a killed export left, as its next writer logs it.
const ABANDONED: &str = "the unfinished export of a writer that was killed";

/// Writes `path` whole or not at all: `body` writes into a temporary file beside it, which
/// is synced and renamed over `path`. The temporary is held (`flock`) while it is written,
/// and the next export of `path` removes one a killed export left.
pub fn write_atomically(path: &Path, body: impl FnOnce(&mut BufWriter<&std::fs::File>) -> std::io::Result<()>) -> Result<(), ExportError> {
    let write_error = ExportError::write(path);
    let folder = crate::dataset::folder_of(path);
    crate::dataset::remove_abandoned_of(path, ABANDONED);
    let file = crate::dataset::output_temporary(folder, &crate::dataset::temporary_prefix(path), ".partial").map_err(&write_error)?;
    let _unfinished = crate::dataset::unfinished::Unfinished::register(file.path());
    let _held = crate::dataset::held(file.reopen().map_err(&write_error)?).map_err(&write_error)?;
    let mut out = BufWriter::new(file.as_file());
    body(&mut out).map_err(&write_error)?;
    out.flush().map_err(&write_error)?;
    drop(out);
    file.as_file().sync_all().map_err(&write_error)?;
    file.persist(path).map_err(|e| write_error(e.error))?;
    crate::dataset::sync_dir(folder).map_err(|e| ExportError::Write { path: path.to_path_buf(), message: e.to_string() })?;
    Ok(())
}

/// A folder being built beside its final name, renamed into place by [`Staged::commit`];
/// dropped uncommitted, it is removed, so a failed export leaves nothing under the name.
pub struct Staged {
    dir: tempfile::TempDir,
    out: PathBuf,
    /// The folder, for a signal that ends the program to remove.
    _unfinished: crate::dataset::unfinished::Unfinished,
    /// Held while it is built, so that another export's sweep leaves it alone.
    _held: nix::fcntl::Flock<std::fs::File>,
}

impl Staged {
    /// Starts `out`. An existing `out` that is not an empty folder is refused unless
    /// `force`, in which case it is replaced at commit.
    pub fn new(out: &Path, force: bool) -> Result<Staged, ExportError> {
        if out.exists() {
            let empty = out.is_dir() && std::fs::read_dir(out).map_err(ExportError::write(out))?.next().is_none();
            if !out.is_dir() || (!empty && !force) {
                return Err(ExportError::Write {
                    path: out.to_path_buf(),
                    message: if out.is_dir() {
                        "the folder is not empty; give --force to replace it".into()
                    } else {
                        "something other than a folder is there".into()
                    },
                });
            }
        }
        crate::dataset::remove_abandoned_of(out, ABANDONED);
        let write_error = ExportError::write(out);
        let dir = tempfile::Builder::new()
            .prefix(&crate::dataset::temporary_prefix(out))
            .suffix(".partial")
            .tempdir_in(crate::dataset::folder_of(out))
            .map_err(&write_error)?;
        let unfinished = crate::dataset::unfinished::Unfinished::register(dir.path());
        let held = crate::dataset::held(std::fs::File::open(dir.path()).map_err(&write_error)?).map_err(&write_error)?;
        Ok(Staged { dir, out: out.to_path_buf(), _unfinished: unfinished, _held: held })
    }

    pub fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Puts the finished folder in place, replacing what was there. The folder replaced
    /// is first renamed aside under a temporary's name (`.NAME.old-….partial`), so that,
    /// should this program be killed before it is removed, the next export to `out`
    /// removes it as it removes any other temporary of `out`.
    pub fn commit(self) -> Result<(), ExportError> {
        let write_error = ExportError::write(&self.out);
        let built = self.dir.keep();
        // The folder replaced is held from before it is renamed until it is removed, so
        // that another export's sweep never takes it while it may still be put back.
        let old = if self.out.exists() {
            let held = crate::dataset::held(std::fs::File::open(&self.out).map_err(&write_error)?).map_err(&write_error)?;
            let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or_default();
            let aside = crate::dataset::folder_of(&self.out).join(format!(
                "{}old-{}-{stamp:09}.partial",
                crate::dataset::temporary_prefix(&self.out),
                std::process::id()
            ));
            std::fs::rename(&self.out, &aside).map_err(&write_error)?;
            Some((aside, held))
        } else {
            None
        };
        if let Err(e) = std::fs::rename(&built, &self.out) {
            if let Some((aside, _)) = &old {
                let _ = std::fs::rename(aside, &self.out);
            }
            let _ = std::fs::remove_dir_all(&built);
            return Err(write_error(e));
        }
        crate::dataset::sync_dir(crate::dataset::folder_of(&self.out)).map_err(|e| ExportError::Write { path: self.out.clone(), message: e.to_string() })?;
        if let Some((aside, _held)) = old {
            // The new folder is in place: the old one is a temporary now, which a signal
            // removes too.
            let _unfinished = crate::dataset::unfinished::Unfinished::register(&aside);
            crate::dataset::fault_injection::replaced();
            if let Err(e) = std::fs::remove_dir_all(&aside) {
                // The export itself is done; only the folder it replaced stays.
                tracing::warn!("could not remove {}, the folder this export replaced: {e}; remove it by hand", aside.display());
            }
        }
        Ok(())
    }
}
