//! `capture`: a session, fresh or resumed, on the rig or (a dry run) on the simulated rig,
//! steered through a control channel and reporting through a progress channel, so that
//! the foreground command and the daemon run it alike. A session that completes is handed
//! to the config's `[processing]`, off the runtime's threads.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use tokio::sync::watch;

use super::JobError;
use crate::capture::engine::{self, Command, HandOff, Outcome, PortPaths, Prepared, Progress};
use crate::dataset::Manifest;
use crate::devices::gphoto2::Gphoto2Camera;
use crate::jobs::process::{process, ProcessSpec};
use crate::rig::config::Runner;
use crate::rig::RigConfig;

/// Which dataset a session writes.
#[derive(Debug, Clone, PartialEq)]
pub enum Start {
    /// A new dataset in `out` (which must not hold one), captured as `config` says.
    New { config: PathBuf, out: PathBuf },
    /// The interrupted capture in `dataset`, under its manifest's own config unless
    /// `config` is given (which must not change the data). `verify` checks every written
    /// sample's sha256, not only its size.
    Resume { dataset: PathBuf, config: Option<PathBuf>, verify: bool },
}

/// A session to run.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureSpec {
    pub start: Start,
    /// On the simulated rig, started in-process on pseudo-terminals.
    pub dry_run: bool,
}

impl CaptureSpec {
    /// The spec of the options the command line and the daemon's requests take.
    pub fn from_options(config: Option<PathBuf>, out: Option<PathBuf>, resume: Option<PathBuf>, dry_run: bool, verify: bool) -> Result<CaptureSpec, JobError> {
        let start = match (config, out, resume) {
            (_, Some(_), Some(_)) => return Err(JobError::Invalid("give either --out DIR (a new capture) or --resume DIR, not both".into())),
            (Some(config), Some(out), None) => Start::New { config, out },
            (None, Some(_), None) => return Err(JobError::Invalid("a new capture needs --config FILE: the rig config".into())),
            (config, None, Some(dataset)) => Start::Resume { dataset, config, verify },
            (Some(_), None, None) => return Err(JobError::Invalid("give --out DIR for a new capture".into())),
            (None, None, None) => return Err(JobError::Invalid("give --config FILE (with --out DIR), or --resume DIR".into())),
        };
        Ok(CaptureSpec { start, dry_run })
    }

    /// The dataset's folder.
    pub fn dataset(&self) -> &Path {
        match &self.start {
            Start::New { out, .. } => out,
            Start::Resume { dataset, .. } => dataset,
        }
    }
}

/// The rig config a dataset's manifest holds, and its text. An import has none, and is
/// refused saying what the job (`lacks`, as for [`refuse_import`]) therefore cannot find.
pub fn dataset_config(dir: &Path, lacks: &str) -> Result<(RigConfig, String), JobError> {
    let manifest = Manifest::read(dir)?;
    refuse_import(dir, &manifest, lacks)?;
    let source = dir.join(crate::dataset::MANIFEST_CONFIG);
    Ok((RigConfig::parse(&source, &manifest.config_toml)?, manifest.config_toml))
}

/// Refuses a dataset made by `import` where a job needs the rig that captured it: an
/// import holds another rig's images and lights, and no rig config. `lacks` says what the
/// job therefore cannot find.
pub fn refuse_import(dir: &Path, manifest: &Manifest, lacks: &str) -> Result<(), JobError> {
    match manifest.imported_from() {
        Some(from) => Err(JobError::Invalid(format!(
            "{} was made by `reflectrig import` from {from}, another rig's images and lights, so it holds no rig config: {lacks}",
            dir.display()
        ))),
        None => Ok(()),
    }
}

/// What an import lacks to be resumed.
const NO_CAPTURE_TO_RESUME: &str = "there is no capture of this rig to resume";

/// Refuses to resume an import ([`refuse_import`]). No manifest yet is a capture killed
/// before it, started again from its config; a damaged one is for the resume to report.
pub fn refuse_resuming_import(dir: &Path) -> Result<(), JobError> {
    match Manifest::read(dir) {
        Ok(manifest) => refuse_import(dir, &manifest, NO_CAPTURE_TO_RESUME),
        Err(_) => Ok(()),
    }
}

/// The config of a session and its text, from a file or (resuming) the dataset's manifest.
fn load_config(start: &Start) -> Result<(RigConfig, String), JobError> {
    let path = match start {
        Start::New { config, .. } => config,
        Start::Resume { dataset, config: Some(config), .. } => {
            refuse_resuming_import(dataset)?;
            config
        }
        Start::Resume { dataset, config: None, .. } => return dataset_config(dataset, NO_CAPTURE_TO_RESUME),
    };
    let text = crate::rig::config::read_text(path)?;
    let config = RigConfig::parse(path, &text)?;
    let snapshot = config.snapshot(&text).to_string();
    Ok((config, snapshot))
}

/// Runs a session under the given control, reporting to `progress`, until it completes,
/// pauses or is aborted. Returns the dataset folder and the outcome.
pub async fn run(spec: &CaptureSpec, control_rx: watch::Receiver<Command>, progress_tx: watch::Sender<Progress>) -> Result<(PathBuf, Outcome), JobError> {
    let (config, text) = load_config(&spec.start)?;
    let config = Arc::new(config);
    let dir = spec.dataset().to_path_buf();
    if config.is_simulated() && !spec.dry_run {
        return Err(JobError::Invalid(format!("{}: the camera is simulated; add --dry-run to capture on the simulated rig", config.source.display())));
    }
    let folder_existed = dir.exists();
    let (prepared, created) = match &spec.start {
        // Resuming a capture killed before its manifest was written is starting it.
        Start::Resume { config: Some(_), .. } if !dir.join(crate::dataset::MANIFEST).exists() => (Prepared::create(&config, &text, &dir)?, true),
        Start::Resume { verify, .. } => (Prepared::resume(&config, &dir, *verify)?, false),
        Start::New { .. } => (Prepared::create(&config, &text, &dir)?, true),
    };
    tracing::info!("{}: {} of {} samples to take", dir.display(), prepared.todo().len(), prepared.manifest.sample.len());
    let steering = control_rx.clone();
    let session = if spec.dry_run {
        dry_run(&config, &dir, prepared, control_rx, progress_tx.clone()).await
    } else {
        on_the_rig(&config, prepared, control_rx, progress_tx.clone()).await
    };
    let outcome = match session {
        Ok(outcome) => outcome,
        Err(e) => {
            // A session that failed before its first sample leaves no dataset that would
            // refuse the same command run again.
            if created && crate::dataset::discard_unstarted(&dir, !folder_existed) {
                tracing::info!("{}: no sample was taken, so the new dataset is removed", dir.display());
            }
            return Err(e);
        }
    };
    if let (Outcome::Complete, Some(p)) = (&outcome, &config.processing) {
        let report = |h: HandOff| progress_tx.send_modify(|p| p.processing = Some(h));
        hand_off(ProcessSpec::hand_off(&dir, p), &p.runner, steering, report).await;
    }
    Ok((dir, outcome))
}

#[cfg(feature = "simulated-rig")]
async fn dry_run(
    config: &Arc<RigConfig>,
    dir: &Path,
    prepared: Prepared,
    control_rx: watch::Receiver<Command>,
    progress_tx: watch::Sender<Progress>,
) -> Result<Outcome, JobError> {
    use crate::capture::dry_run::DryRun;
    let dry_run = DryRun::start(config)?;
    dry_run.write_classes(dir, &control_rx).await?;
    let scaled = Arc::new(DryRun::scaled(config));
    Ok(engine::run_guarded(scaled, prepared, dry_run.camera(), dry_run.paths(), control_rx, progress_tx).await?)
}

#[cfg(not(feature = "simulated-rig"))]
async fn dry_run(_: &Arc<RigConfig>, _: &Path, _: Prepared, _: watch::Receiver<Command>, _: watch::Sender<Progress>) -> Result<Outcome, JobError> {
    Err(JobError::Invalid("this reflectrig was built without the simulated rig (the `simulated-rig` feature), so it cannot make a dry run".into()))
}

async fn on_the_rig(
    config: &Arc<RigConfig>,
    prepared: Prepared,
    control_rx: watch::Receiver<Command>,
    progress_tx: watch::Sender<Progress>,
) -> Result<Outcome, JobError> {
    // A simulated camera was refused above, so the camera is gphoto2.
    let paths = PortPaths { turntable: config.turntable.port.clone(), brace: config.brace.port.clone() };
    let camera =
        Gphoto2Camera::new(&config.camera.command, config.camera.format, std::env::temp_dir(), config.camera.capture_timeout).keep_raw(config.capture.keep_raw);
    Ok(engine::run_guarded(config.clone(), prepared, camera, paths, control_rx, progress_tx).await?)
}

/// The hand-off's progress: none reported, and a stop once the session's control says
/// abort (the daemon's abort and shutdown, the foreground command's SIGINT and SIGTERM),
/// which a long processing would otherwise hold up for as long as it runs.
struct Steered(watch::Receiver<Command>);

impl super::ProgressSink for Steered {
    fn stopped(&self) -> bool {
        *self.0.borrow() == Command::Abort
    }
}

/// The built-in hand-off of a completed capture: `process` as the config's `[processing]`
/// says, here (off the runtime's threads) or submitted to Slurm; each step goes to
/// `report`. A failure or a stop leaves the dataset complete and says how to run it again.
async fn hand_off(spec: ProcessSpec, runner: &Runner, steering: watch::Receiver<Command>, report: impl Fn(HandOff)) {
    tracing::info!("[processing]: {} reconstruction, {} compression ({}) into {}, {runner}", spec.method, spec.basis, spec.rule, spec.out.display());
    let out = spec.out.clone();
    let command = process_command(&spec);
    let again = |e: String| {
        tracing::error!("[processing] failed: {e}; the dataset is complete, process it with: {command}");
        report(HandOff::Failed { error: e, again: command.clone() });
    };
    match runner.clone() {
        Runner::Local => {
            report(HandOff::Processing { field: out.clone() });
            match tokio::task::spawn_blocking(move || process(&spec, &Steered(steering))).await {
                Ok(Ok(done)) => {
                    tracing::info!("{}: {:.1} coefficients per pixel, {:.1} s", out.display(), done.average_coefficients, done.seconds);
                    report(HandOff::Processed { field: out, seconds: done.seconds });
                }
                Ok(Err(JobError::Stopped)) => {
                    tracing::warn!("[processing] stopped, {} not written; the dataset is complete, process it with: {command}", out.display());
                    report(HandOff::Stopped { again: command.clone() });
                }
                Ok(Err(e)) => again(e.to_string()),
                Err(e) => again(e.to_string()),
            }
        }
        Runner::Slurm { shards, partition, time } => {
            let program = match std::env::current_exe() {
                Ok(p) => p,
                Err(e) => return again(format!("cannot name this program for the jobs: {e}")),
            };
            let spec = super::slurm::SlurmSpec { process: spec, shards, partition, time, program };
            match tokio::task::spawn_blocking(move || super::slurm::submit(&spec)).await {
                Ok(Ok(s)) => {
                    tracing::info!("[processing] submitted to Slurm: job array {} and merge job {} into {}", s.array_job, s.merge_job, s.out.display());
                    report(HandOff::Submitted { array_job: s.array_job, merge_job: s.merge_job, field: s.out, parts: s.parts });
                }
                Ok(Err(e)) => again(e.to_string()),
                Err(e) => again(e.to_string()),
            }
        }
    }
}

/// The `process` command that does what the hand-off `spec` does, quoted for sh.
fn process_command(spec: &ProcessSpec) -> String {
    match super::slurm::process_arguments(spec) {
        Ok(arguments) => format!("reflectrig {arguments} --out {}", super::slurm::quote_path(&spec.out)),
        // A method the command line cannot name: the dataset alone, the rest as the config says.
        Err(_) => format!("reflectrig process {} …", super::slurm::quote_path(&spec.dataset)),
    }
}

/// `lights-off`: switches every light of the brace of `rig` (a config, or a dataset whose
/// manifest holds one) off over a fresh connection; returns the brace's port.
pub async fn lights_off(rig: &Path) -> Result<String, JobError> {
    let config = if rig.is_dir() { dataset_config(rig, "it names no brace to switch off; give the rig's config")?.0 } else { RigConfig::load(rig)? };
    if config.brace.port == "simulated" {
        return Err(JobError::Invalid(format!(
            "{}: the brace is simulated; a dry run's lights end with its simulator, so there is nothing to switch off",
            config.source.display()
        )));
    }
    engine::emergency_lights_off(&config, &config.brace.port)
        .await
        .map_err(|e| JobError::Failed(format!("{e}; switch the lights off at the brace's power")))?;
    Ok(config.brace.port.clone())
}
