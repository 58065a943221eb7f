//! The jobs: what a user asks the program to do, as functions of typed specs that return
//! typed reports. The command line, the daemon, a capture's `[processing]` hand-off and
//! the benchmarks all call these same functions; none of them builds another's
//! arguments, and nothing here parses a command line or formats a report for a terminal.
//!
//! - `capture`: a capture session, fresh or resumed, on the rig or the simulated rig.
//! - `process`: reconstruct → transform → select → write a field, tile by tile.
//! - `relight`: a field under new lighting, frame by frame.
//! - `eval`: E_avg per method and pixel class; `inspect`: pictures of single pixels.
//! - `export`: a dataset to another tool's format.
//! - `remerge`: a dataset's samples rebuilt from its kept RAW files.
//! - `study`: the bracketing and compression studies.

use std::path::{Path, PathBuf};

pub mod calibrate;
pub mod capture;
pub mod eval;
pub mod export;
pub mod process;
pub mod relight;
pub mod remerge;
pub mod slurm;
pub mod study;

/// Where a long job reports how far it is. The command line draws a progress bar; the
/// daemon and the hand-off log instead ([`Silent`] reports nothing).
pub trait ProgressSink: Sync {
    /// The job has `total` steps of `unit` (`tiles`, `frames`, `methods`) ahead.
    fn start(&self, _total: u64, _unit: &'static str) {}
    /// What the job is working on now.
    fn message(&self, _message: &str) {}
    /// One more step is done.
    fn step(&self) {}
    /// `n` more steps are done.
    fn advance(&self, n: u64) {
        (0..n).for_each(|_| self.step());
    }
    /// The job is over.
    fn finish(&self) {}
    /// Whether the job is asked to stop: a job that asks ends at its next step with
    /// [`JobError::Stopped`], its unfinished output removed.
    fn stopped(&self) -> bool {
        false
    }
}

/// `Err(JobError::Stopped)` once `progress` asks the job to stop: what a job calls
/// between its steps.
pub fn go_on(progress: &dyn ProgressSink) -> Result<(), JobError> {
    if progress.stopped() {
        Err(JobError::Stopped)
    } else {
        Ok(())
    }
}

/// Reports nothing.
pub struct Silent;

impl ProgressSink for Silent {}

/// Why a job failed. Each variant is one layer's own error, said once.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// The rig config is invalid or unreadable.
    #[error(transparent)]
    Config(#[from] crate::rig::ConfigError),
    /// The dataset could not be set up, written or read.
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    /// The dataset's samples could not be read back.
    #[error(transparent)]
    Read(#[from] crate::dataset::read::ReadError),
    /// Another rig's images could not be imported.
    #[error(transparent)]
    Import(#[from] crate::dataset::import::ImportError),
    /// A reconstruction cannot be built on these samples.
    #[error(transparent)]
    Recon(#[from] crate::recon::ReconError),
    /// A field file could not be written or read.
    #[error(transparent)]
    Field(#[from] crate::field::file::FieldError),
    /// Partial fields could not be merged.
    #[error(transparent)]
    Merge(#[from] crate::field::merge::MergeError),
    /// A Slurm submission failed, or one of its jobs.
    #[error(transparent)]
    Slurm(#[from] slurm::SlurmError),
    /// The lighting cannot be made.
    #[error(transparent)]
    Relight(#[from] crate::relight::RelightError),
    /// An export failed.
    #[error(transparent)]
    Export(#[from] crate::export::ExportError),
    /// An image could not be read or written.
    #[error(transparent)]
    Image(#[from] reflectrig_core::image_io::ImageError),
    /// The capture session could not run.
    #[error(transparent)]
    Capture(#[from] crate::capture::engine::CaptureError),
    /// The simulated rig of a dry run could not start.
    #[cfg(feature = "simulated-rig")]
    #[error(transparent)]
    DryRun(#[from] crate::capture::dry_run::DryRunError),
    /// The request asks for something that cannot be done; the text says what to ask instead.
    /// The binary exits 2 for it, as for a bad config ([`JobError::is_bad_input`]).
    #[error("{0}")]
    Invalid(String),
    /// The job could not finish for a reason that is not the request's (a file that cannot
    /// be read, a merge that fails, a device that does not answer); the text says what failed.
    #[error("{0}")]
    Failed(String),
    /// A file or folder the job writes could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A chart or picture could not be drawn.
    #[error("{0}")]
    Draw(String),
    /// The job was asked to stop ([`ProgressSink::stopped`]) and did, writing nothing.
    #[error("stopped on request before the end; nothing was written")]
    Stopped,
}

impl JobError {
    /// Whether the request itself is wrong (an option, an output's path, the rig config),
    /// so that asking again differently is what the user must do: the binary's exit
    /// status 2.
    pub fn is_bad_input(&self) -> bool {
        use crate::capture::engine::CaptureError;
        use crate::dataset::import::ImportError;
        match self {
            JobError::Invalid(_) | JobError::Config(_) => true,
            JobError::Dataset(e) | JobError::Import(ImportError::Dataset(e)) | JobError::Capture(CaptureError::Dataset(e)) => e.is_bad_input(),
            _ => false,
        }
    }

    /// The error for a file that could not be written.
    pub fn write(path: &Path) -> impl FnOnce(std::io::Error) -> JobError + '_ {
        move |source| JobError::Write { path: path.to_path_buf(), source }
    }
}

/// Refuses the output folder `out` where a file has its name, before any work is done.
pub fn check_output_folder(out: &Path) -> Result<(), JobError> {
    if std::fs::metadata(out).is_ok_and(|m| !m.is_dir()) {
        return Err(JobError::Invalid(format!("--out {} is a file; this command writes a folder there: give a new or a folder's path", out.display())));
    }
    Ok(())
}

/// Makes the output folder `out` and its parents, or refuses a file of that name.
pub fn output_folder(out: &Path) -> Result<(), JobError> {
    check_output_folder(out)?;
    std::fs::create_dir_all(out).map_err(JobError::write(out))
}

/// Refuses the output file `out` where a folder has its name or its folder is missing,
/// before any work is done for it.
pub fn output_file(option: &str, out: &Path) -> Result<(), JobError> {
    if out.is_dir() {
        return Err(JobError::Invalid(format!("{option} {} is a folder; this command writes a file: give the file's path", out.display())));
    }
    let folder = crate::dataset::folder_of(out);
    if !folder.is_dir() {
        return Err(JobError::Invalid(format!("{option} {}: the folder {} does not exist; make it first", out.display(), folder.display())));
    }
    Ok(())
}

/// `path` made absolute with every link resolved, as far as it exists (an output that is
/// yet to be written resolves through its nearest existing folder).
fn resolved(path: &Path) -> PathBuf {
    let absolute = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    for base in absolute.ancestors() {
        if let Ok(real) = base.canonicalize() {
            // Not `real.join("")`, which ends in a separator.
            let rest = absolute.strip_prefix(base).unwrap_or(Path::new(""));
            return if rest.as_os_str().is_empty() { real } else { real.join(rest) };
        }
    }
    absolute
}

/// Refuses to write `out` (given as `option`) inside (or over) the dataset or file
/// `input`: no job writes over its own inputs. Nor inside another dataset
/// ([`refuse_output_in_dataset`]).
pub fn refuse_output_inside(option: &str, input: &Path, out: &Path) -> Result<(), JobError> {
    if resolved(out).starts_with(resolved(input)) {
        let what = if input.is_dir() { "inside the dataset" } else { "the file" };
        return Err(JobError::Invalid(format!(
            "{option} {} is {what} {} it reads; write it elsewhere (no command writes over its own inputs)",
            out.display(),
            input.display()
        )));
    }
    refuse_output_in_dataset(option, out)
}

/// Refuses to write `out` (given as `option`) in a dataset's folder, or as it: that folder
/// is its capture's alone (the manifest, the journal and the samples, which a resume and
/// `remerge` write), and a relit frame or a field among them is copied and archived as
/// part of the capture.
pub fn refuse_output_in_dataset(option: &str, out: &Path) -> Result<(), JobError> {
    match crate::dataset::dataset_holding(&resolved(out)) {
        Some(dataset) => Err(JobError::Invalid(format!(
            "{option} {} is inside the dataset {}, whose folder holds its capture alone; write it elsewhere",
            out.display(),
            dataset.display()
        ))),
        None => Ok(()),
    }
}

/// `<dir><suffix>` beside `dir`: where a dataset's field (`.field`) and chart go.
pub fn beside(dir: &Path, suffix: &str) -> PathBuf {
    let name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "dataset".into());
    dir.with_file_name(format!("{name}{suffix}"))
}

/// This process's peak resident memory so far, in MB: the kernel's high-water mark of this
/// program's own memory (`VmHWM` in `/proc/self/status`). Not getrusage's `ru_maxrss`,
/// which Linux carries over from before the exec: `process` started by a program that
/// held 500 MB said 510 MB, where its own peak was 83 MB.
pub fn peak_memory_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let high_water_kb =
        status.lines().find_map(|l| l.strip_prefix("VmHWM:")).and_then(|v| v.trim().strip_suffix("kB")).and_then(|kb| kb.trim().parse::<f64>().ok());
    // Without /proc, the carried-over figure is the best there is.
    high_water_kb.map_or_else(
        || nix::sys::resource::getrusage(nix::sys::resource::UsageWho::RUSAGE_SELF).map_or(f64::NAN, |u| u.max_rss() as f64 / 1024.0),
        |kb| kb / 1024.0,
    )
}
