//! `reflectrig capture`: a session in the foreground, fresh or resumed, on the rig or
//! (`--dry-run`) on the simulated rig. Progress on a terminal, log lines otherwise;
//! SIGINT and SIGTERM stop it after the exposure in flight, lights off, resumable.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use tokio::sync::watch;

use crate::capture::dataset::Manifest;
use crate::capture::dry_run::DryRun;
use crate::capture::engine::{self, Command, Outcome, PortPaths, Prepared, Progress};
use crate::devices::gphoto2::Gphoto2Camera;
use crate::rig::RigConfig;

/// What `capture` was asked to do.
#[derive(Debug, Clone)]
pub struct CaptureArgs {
    pub config: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub resume: Option<PathBuf>,
    pub dry_run: bool,
    pub verify: bool,
}

/// Exit status of a session that stopped but can be resumed.
pub const EXIT_RESUMABLE: u8 = 3;

/// The config of a session and its text, from a file or (resuming) the dataset's manifest.
fn load_config(args: &CaptureArgs) -> Result<(RigConfig, String)> {
    match (&args.config, &args.resume) {
        (Some(path), _) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            Ok((RigConfig::parse(path, &text)?, text))
        }
        (None, Some(dir)) => dataset_config(dir),
        (None, None) => bail!("give --config FILE (with --out DIR), or --resume DIR"),
    }
}

/// The rig config a dataset's manifest holds, and its text.
fn dataset_config(dir: &Path) -> Result<(RigConfig, String)> {
    let manifest = Manifest::read(dir)?;
    let source = dir.join("manifest.toml#config_toml");
    Ok((RigConfig::parse(&source, &manifest.config_toml)?, manifest.config_toml))
}

/// Runs a session in the foreground: stops on SIGINT or SIGTERM, shows progress.
/// Returns the dataset folder and the outcome.
pub async fn run(args: CaptureArgs) -> Result<(PathBuf, Outcome)> {
    let (control_tx, control_rx) = watch::channel(Command::Run);
    let (progress_tx, progress_rx) = watch::channel(Progress::default());
    let signals = tokio::spawn(stop_on_signal(control_tx));
    let shown = tokio::spawn(show_progress(progress_rx));
    let result = run_with(args, control_rx, progress_tx).await;
    signals.abort();
    let _ = shown.await;
    result
}

/// Runs a session under the given control, reporting to `progress`: the part the
/// foreground command and the daemon share.
pub async fn run_with(args: CaptureArgs, control_rx: watch::Receiver<Command>, progress_tx: watch::Sender<Progress>) -> Result<(PathBuf, Outcome)> {
    let (config, text) = load_config(&args)?;
    let config = Arc::new(config);
    let dir = match (&args.out, &args.resume) {
        (Some(_), Some(_)) => bail!("give either --out DIR (a new capture) or --resume DIR, not both"),
        (Some(d), None) | (None, Some(d)) => d.clone(),
        (None, None) => bail!("give --out DIR for a new capture"),
    };
    if config.is_simulated() && !args.dry_run {
        bail!("{}: the camera is simulated; add --dry-run to capture on the simulated rig", config.source.display());
    }
    // Resuming a capture killed before its manifest was written is starting it.
    let nothing_yet = args.resume.is_some() && args.config.is_some() && !dir.join(crate::capture::dataset::MANIFEST).exists();
    let prepared = if args.resume.is_some() && !nothing_yet {
        Prepared::resume(&config, &dir, args.verify)?
    } else {
        Prepared::create(&config, &text, &dir)?
    };
    tracing::info!("{}: {} of {} samples to take", dir.display(), prepared.todo().len(), prepared.manifest.sample.len());

    let dry_run = if args.dry_run { Some(DryRun::start(&config)?) } else { None };
    let paths = match &dry_run {
        Some(d) => d.paths(),
        None => PortPaths { turntable: config.turntable.port.clone(), brace: config.brace.port.clone() },
    };
    if let Some(d) = &dry_run {
        d.write_classes(&dir).map_err(anyhow::Error::msg)?;
    }
    let session_config = if dry_run.is_some() { Arc::new(DryRun::scaled(&config)) } else { config.clone() };
    // Without a dry run the camera is gphoto2: a simulated one was refused above.
    let outcome = match &dry_run {
        Some(d) => engine::run_guarded(session_config, prepared, d.camera(), paths, control_rx, progress_tx).await,
        None => {
            let camera = Gphoto2Camera::new(&config.camera.command, std::env::temp_dir(), config.camera.capture_timeout);
            engine::run_guarded(session_config, prepared, camera, paths, control_rx, progress_tx).await
        }
    };
    let outcome = outcome?;
    if let (Outcome::Complete, Some(p)) = (&outcome, &config.processing) {
        hand_off(&dir, p).await;
    }
    Ok((dir, outcome))
}

/// The built-in hand-off of a completed capture: reconstruct and compress as the config's
/// `[processing]` says, off the runtime's threads. A failure leaves the dataset complete
/// and says how to run it again.
async fn hand_off(dir: &Path, p: &crate::rig::config::Processing) {
    let (coeffs, threshold) = match p.selection {
        crate::field::Rule::Coeffs(k) => (Some(k), None),
        crate::field::Rule::Threshold(t) => (None, Some(t)),
    };
    let basis = super::field::Basis::from_name(&p.basis).unwrap_or(super::field::Basis::Cdf97);
    let args = super::field::ProcessArgs {
        dataset: dir.to_path_buf(),
        method: p.method.clone(),
        basis,
        coeffs,
        threshold,
        precision: crate::field::file::Precision::F16,
        out: super::field::processed_field(dir),
    };
    tracing::info!("[processing]: {} reconstruction, {} compression ({}) into {}", p.method, p.basis, p.selection, args.out.display());
    let out = args.out.clone();
    match tokio::task::spawn_blocking(move || super::field::process(&args)).await {
        Ok(Ok(done)) => tracing::info!("{}: {:.1} coefficients per pixel, {:.1} s", out.display(), done.average_coefficients, done.seconds),
        Ok(Err(e)) => tracing::error!("[processing] failed: {e:#}; the dataset is complete, run `reflectrig process {} …` again", dir.display()),
        Err(e) => tracing::error!("[processing] stopped: {e}; the dataset is complete, run `reflectrig process {} …` again", dir.display()),
    }
}

async fn stop_on_signal(control: watch::Sender<Command>) {
    use tokio::signal::unix::{signal, SignalKind};
    let (Ok(mut term), Ok(mut int)) = (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) else { return };
    tokio::select! {
        _ = term.recv() => tracing::warn!("SIGTERM: stopping after the exposure in flight"),
        _ = int.recv() => tracing::warn!("SIGINT: stopping after the exposure in flight"),
    }
    let _ = control.send(Command::Abort);
}

/// A progress bar on a terminal; a log line every 5 % otherwise.
async fn show_progress(mut progress: watch::Receiver<Progress>) {
    let terminal = std::io::stderr().is_terminal();
    let bar = indicatif::ProgressBar::new(0);
    if terminal {
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {msg:28} [{bar:40}] {pos}/{len} samples, ETA {eta}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.enable_steady_tick(Duration::from_millis(200));
    } else {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut last_logged = 0;
    while progress.changed().await.is_ok() {
        let p = progress.borrow_and_update().clone();
        bar.set_length(p.total as u64);
        bar.set_position(p.done as u64);
        let msg = match p.current {
            Some((n, k, i)) => format!("{} n={n} step {k} light {i}", p.state),
            None => p.state.clone(),
        };
        bar.set_message(msg);
        if !terminal && p.total > 0 && (p.done * 20 / p.total > last_logged || p.done == p.total) && p.done > 0 {
            last_logged = p.done * 20 / p.total;
            tracing::info!("{} / {} samples ({})", p.done, p.total, p.state);
        }
    }
    bar.finish_and_clear();
}

/// What to tell the user once a session has ended; the exit status goes with it.
pub fn report(dir: &Path, outcome: &Outcome, dry_run: bool) -> (String, u8) {
    let resume = format!("reflectrig capture --resume {}{}", dir.display(), if dry_run { " --dry-run" } else { "" });
    match outcome {
        Outcome::Complete => (format!("capture complete: {}", dir.display()), 0),
        Outcome::Paused(reason) => (format!("capture paused: {reason}\nthe dataset is safe; continue with: {resume}"), EXIT_RESUMABLE),
        Outcome::Aborted => (format!("capture stopped, lights off; the dataset is safe; continue with: {resume}"), EXIT_RESUMABLE),
    }
}

/// `lights-off`: switches every light of the brace of `rig` (a config, or a dataset whose
/// manifest holds one) off over a fresh connection; returns what to tell the user.
pub async fn lights_off(rig: &Path) -> Result<String> {
    let config = if rig.is_dir() { dataset_config(rig)?.0 } else { RigConfig::load(rig)? };
    if config.brace.port == "simulated" {
        bail!("{}: the brace is simulated; a dry run's lights end with its simulator, so there is nothing to switch off", config.source.display());
    }
    engine::emergency_lights_off(&config, &config.brace.port).await.map_err(|e| anyhow::anyhow!("{e}; switch the lights off at the brace's power"))?;
    Ok(format!("every light of the brace on {} is off", config.brace.port))
}
