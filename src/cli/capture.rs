//! `reflectrig capture` in the foreground: the capture job with SIGINT and SIGTERM wired to
//! stop it after the exposure in flight (lights off, resumable), a progress bar on a
//! terminal (a log line every 5 % otherwise), and what to tell the user at the end.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Duration;

use reflectrig::capture::engine::{Command, Outcome, Progress};
use reflectrig::jobs::capture::CaptureSpec;
use tokio::sync::watch;

/// Exit status of a session that stopped but can be resumed.
pub const EXIT_RESUMABLE: u8 = 3;
/// Exit status of a session that stopped with a light that may still be on.
pub const EXIT_LIGHTS_ON: u8 = 4;

/// Runs a session in the foreground; returns the dataset folder and the outcome.
pub async fn run(spec: &CaptureSpec) -> anyhow::Result<(PathBuf, Outcome)> {
    let (control_tx, control_rx) = watch::channel(Command::Run);
    let (progress_tx, progress_rx) = watch::channel(Progress::default());
    let signals = tokio::spawn(stop_on_signal(control_tx, progress_rx.clone()));
    let shown = tokio::spawn(show_progress(progress_rx));
    let result = reflectrig::jobs::capture::run(spec, control_rx, progress_tx).await;
    signals.abort();
    let _ = shown.await;
    Ok(result?)
}

async fn stop_on_signal(control: watch::Sender<Command>, progress: watch::Receiver<Progress>) {
    let (name, _) = super::first_signal(false).await;
    // A complete capture's [processing] hand-off stops at its next block of pixels.
    let processing = progress.borrow().processing.is_some();
    tracing::warn!("{name}: stopping {}", if processing { "the processing" } else { "after the exposure in flight" });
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
            Some(c) => format!("{} n={} step {} light {}", p.state, c.index, c.step, c.light),
            None => p.state.to_string(),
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
        Outcome::LightsOn { reason, error } => (
            format!(
                "capture stopped ({reason}), but the lights could NOT be switched off ({error}): a light may be on.\n\
                 switch the brace off: reflectrig lights-off {}, or at the brace's power\n\
                 the dataset is safe; continue with: {resume}",
                dir.display()
            ),
            EXIT_LIGHTS_ON,
        ),
    }
}
