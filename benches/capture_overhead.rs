//! How much longer a capture takes than the rig's hardware needs: a dry run on the
//! simulated rig at time scale 1 (real moves, settle times, exposures and readouts),
//! against the hardware time summed from the config, in the same run.
//!
//! `cargo bench --bench capture_overhead` runs a reduced rig (4 steps × 8 lights, about
//! 25 s); `REFLECTRIG_BENCH_FULL=1` runs all 1280 directions of `rig-configs/sim.toml`
//! (about 6 minutes). The target is a ratio of at most 1.03; below 1 is the readouts the
//! engine overlaps with switching and settling the next light.

use std::path::Path;
use std::time::Instant;

use reflectrig::capture::engine::{Command, Outcome, Progress, SessionState};
use reflectrig::jobs::capture::{run, CaptureSpec, Start};
use reflectrig::rig::timing::{hardware_time, human_duration};
use reflectrig::rig::RigConfig;
use tokio::sync::watch;

fn main() {
    let full = std::env::var_os("REFLECTRIG_BENCH_FULL").is_some();
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("rig-configs/sim.toml")).expect("rig-configs/sim.toml");
    let text = if full { text } else { text.replace("turntable_steps = 32", "turntable_steps = 4").replace("lights = 40", "lights = 8") };
    // The capture alone: the [processing] hand-off after it is no part of the rig's time.
    let text = without_section(&text, "processing");
    let dir = tempfile::tempdir().expect("temp dir");
    let config_path = dir.path().join("rig.toml");
    std::fs::write(&config_path, &text).expect("write config");
    let config = RigConfig::parse(&config_path, &text).expect("valid config");
    let hardware = hardware_time(&config);
    let spec = CaptureSpec { start: Start::New { config: config_path, out: dir.path().join("dataset") }, dry_run: true };
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("runtime");
    let (_control, control_rx) = watch::channel(Command::Run);
    let (progress_tx, mut progress) = watch::channel(Progress::default());
    let t0 = Instant::now();
    // The session starts when the engine does and ends when it reports its outcome: the
    // simulator's own start-up (tracing its view, classifying pixels) and shut-down are no
    // part of the rig's capture.
    let session = runtime.spawn(async move {
        let mut started = None;
        while progress.changed().await.is_ok() {
            let state = progress.borrow().state;
            match state {
                SessionState::Complete | SessionState::Paused | SessionState::Aborted | SessionState::LightsOn => return started.map(|s| (s, Instant::now())),
                // Starting, or what followed it if the watch skipped it.
                _ => started = started.or(Some(Instant::now())),
            }
        }
        None
    });
    let (_, outcome) = runtime.block_on(run(&spec, control_rx, progress_tx)).expect("capture");
    let (session_start, end) = runtime.block_on(session).expect("progress watcher").expect("the session reported its start and end");
    let startup = session_start - t0;
    let took = end - session_start;
    assert_eq!(outcome, Outcome::Complete);
    let samples = config.rig.turntable_steps * config.rig.lights;
    println!(
        "capture of {samples} directions on the simulated rig at time scale 1 ({} × {} pixels)",
        config.simulator.as_ref().map_or(0, |s| s.width),
        config.simulator.as_ref().map_or(0, |s| s.height)
    );
    println!(
        "  hardware's own time: {:>10} (moves {}, settling {}, exposures {}, readouts {})",
        human_duration(hardware.total()),
        human_duration(hardware.moves),
        human_duration(hardware.settles),
        human_duration(hardware.exposures),
        human_duration(hardware.readouts)
    );
    println!(
        "  capture took:        {:>10} ({:.3} s; the simulator's start-up before it: {:.2} s)",
        human_duration(took),
        took.as_secs_f64(),
        startup.as_secs_f64()
    );
    let ratio = took.as_secs_f64() / hardware.total().as_secs_f64();
    println!("  ratio:               {ratio:>10.4} (target ≤ 1.03)");
    // How close the engine comes to the best its overlap allows.
    let floor = hardware.pipelined();
    println!(
        "  pipelined floor:     {:>10} (each bracket's last readout overlapping the next light); capture / floor {:.4}",
        human_duration(floor),
        took.as_secs_f64() / floor.as_secs_f64()
    );
}

/// `text` without its `[name]` table.
fn without_section(text: &str, name: &str) -> String {
    let mut skipping = false;
    let mut out = String::new();
    for line in text.lines() {
        let trimmed = line.trim();
        if trimmed.starts_with('[') {
            skipping = trimmed == format!("[{name}]");
        }
        if !skipping {
            out += line;
            out.push('\n');
        }
    }
    out
}
