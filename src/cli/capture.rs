//! `reflectrig capture` in the foreground: the capture job with SIGINT and SIGTERM wired to
//! stop it after the exposure in flight (lights off, resumable), a progress bar on a
//! terminal (a log line every 5 % otherwise), and what to tell the user at the end.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

use reflectrig::capture::engine::{Command, HandOff, Outcome, Progress};
use reflectrig::jobs::capture::CaptureSpec;
use tokio::sync::watch;

/// Exit status of a session that stopped but can be resumed.
pub const EXIT_RESUMABLE: u8 = 3;
/// Exit status of a session that stopped with a light that may still be on.
pub const EXIT_LIGHTS_ON: u8 = 4;
/// Exit status of a complete capture whose `[processing]` hand-off failed or was stopped.
pub const EXIT_NOT_PROCESSED: u8 = 5;

/// How a session in the foreground ended.
pub struct Ended {
    pub dir: PathBuf,
    pub outcome: Outcome,
    /// What the `[processing]` hand-off of a complete capture did, if it has one.
    pub processing: Option<HandOff>,
}

/// Runs a session in the foreground, until it and its hand-off end.
pub async fn run(spec: &CaptureSpec) -> anyhow::Result<Ended> {
    let (control_tx, control_rx) = watch::channel(Command::Run);
    let (progress_tx, progress_rx) = watch::channel(Progress::default());
    let signals = tokio::spawn(stop_on_signal(control_tx, progress_rx.clone()));
    let shown = tokio::spawn(show_progress(progress_rx.clone()));
    let result = reflectrig::jobs::capture::run(spec, control_rx, progress_tx).await;
    signals.abort();
    let _ = shown.await;
    let (dir, outcome) = result?;
    let processing = progress_rx.borrow().processing.clone();
    Ok(Ended { dir, outcome, processing })
}

async fn stop_on_signal(control: watch::Sender<Command>, progress: watch::Receiver<Progress>) {
    let (name, _) = super::first_signal(false).await;
    // A complete capture's [processing] hand-off stops at its next block of pixels or sample file.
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
pub fn report(ended: &Ended, dry_run: bool) -> (String, u8) {
    let dir = &ended.dir;
    let resume = format!("reflectrig capture --resume {}{}", dir.display(), if dry_run { " --dry-run" } else { "" });
    match &ended.outcome {
        Outcome::Complete => match &ended.processing {
            None => (format!("capture complete: {}", dir.display()), 0),
            Some(HandOff::Processed { field, seconds }) => {
                (format!("capture complete: {}, processed into {} in {seconds:.1} s", dir.display(), field.display()), 0)
            }
            Some(HandOff::Submitted { array_job, merge_job, field, .. }) => {
                (format!("capture complete: {}, submitted to Slurm (job array {array_job}, merge job {merge_job}) into {}", dir.display(), field.display()), 0)
            }
            Some(HandOff::Failed { error, again }) => {
                (format!("capture complete: {}, but its processing failed: {error}\nprocess it with: {again}", dir.display()), EXIT_NOT_PROCESSED)
            }
            Some(HandOff::Stopped { again }) => (
                format!("capture complete: {}, but its processing was stopped; no field was written\nprocess it with: {again}", dir.display()),
                EXIT_NOT_PROCESSED,
            ),
            // The hand-off reports how it ends before the session's end is seen.
            Some(HandOff::Processing { field }) => {
                (format!("capture complete: {}, but its processing into {} did not end", dir.display(), field.display()), EXIT_NOT_PROCESSED)
            }
        },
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
