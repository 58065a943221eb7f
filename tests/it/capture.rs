//! Capture on the simulated rig, end to end: the dataset it writes, that its samples are
//! the world's reflectance in physical units, that SIGKILL anywhere resumes to the very
//! same bytes, and that every fault ends in a complete dataset or a resumable pause.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, OnceLock};

use common::{reflectrig_with, sim_small};
use std::time::Duration;

use reflectrig::capture::dry_run::DryRun;
use reflectrig::capture::engine::{self, Command as Control, Outcome, Prepared, Progress};
use reflectrig::dataset::{self, Manifest};
use reflectrig::rig::RigConfig;
use tokio::sync::watch;

/// sim-small with short reply timeouts, so that injected faults cost little time.
fn quick(extra: &str) -> String {
    sim_small().replace("reply_timeout_s = 2.0", "reply_timeout_s = 0.3").replace("reply_timeout_s = 0.5", "reply_timeout_s = 0.3") + "\n" + extra
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir.join("samples")).unwrap() {
        let e = e.unwrap();
        out.insert(e.file_name().to_string_lossy().to_string(), std::fs::read(e.path()).unwrap());
    }
    out
}

/// An uninterrupted, fault-free dry run of sim-small: what every other run must equal.
fn reference() -> &'static (PathBuf, BTreeMap<String, Vec<u8>>) {
    static REFERENCE: OnceLock<(PathBuf, BTreeMap<String, Vec<u8>>)> = OnceLock::new();
    REFERENCE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap().keep().join("reference");
        let config = common::sim_small_path();
        let out = reflectrig_with(&["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", dir.to_str().unwrap()], &[]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let f = files(&dir);
        (dir, f)
    })
}

#[test]
fn a_dry_run_writes_1280_samples_a_full_manifest_and_journal_and_the_class_mask() {
    let (dir, samples) = reference();
    assert_eq!(samples.len(), 1280);
    let manifest = Manifest::read(dir).unwrap();
    assert_eq!(manifest.sample.len(), 1280);
    assert_eq!((manifest.width, manifest.height), (48, 36));
    let journal = std::fs::read_to_string(dir.join("journal.jsonl")).unwrap();
    assert_eq!(journal.lines().count(), 1280);
    assert!(dir.join("classes.png").exists());
    let (w, h, rgb) = dataset::read_sample_rgb(&dir.join("samples/0000.exr")).unwrap();
    assert_eq!((w, h, rgb.len()), (48, 36, 48 * 36 * 3));
    assert!(rgb.iter().all(|v| v.is_finite()));
}

#[test]
fn samples_are_the_worlds_reflectance_per_unit_irradiance() {
    let (dir, _) = reference();
    let manifest = Manifest::read(dir).unwrap();
    let config = RigConfig::parse(Path::new("sim-small.toml"), &sim_small()).unwrap();
    let world = reflectrig_sim::world::World::new(config.simulator.clone().unwrap());
    let mut ratios = Vec::new();
    for planned in manifest.sample.iter().step_by(37) {
        let (_, _, rgb) = dataset::read_sample_rgb(&dir.join(&planned.file)).unwrap();
        for p in 0..world.optics.pixels() {
            let truth = world.optics.reflectance(p, planned.direction);
            for c in 0..3 {
                // Well-lit pixels only: there the sensor noise is far below the light's spread.
                if truth[c] > 0.1 {
                    ratios.push(f64::from(rgb[3 * p + c]) / truth[c]);
                }
            }
        }
    }
    assert!(ratios.len() > 1000, "{} well-lit pixel samples", ratios.len());
    ratios.sort_by(f64::total_cmp);
    let median = ratios[ratios.len() / 2];
    let p01 = ratios[ratios.len() / 100];
    let p99 = ratios[ratios.len() * 99 / 100];
    // The world's lights differ from their calibration by up to 2 % (intensity_spread).
    assert!((median - 1.0).abs() < 0.02, "median ratio {median}");
    // Shot noise of the dimmest of these, at the longest exposure: about 2.5 %.
    assert!(p01 > 0.92 && p99 < 1.08, "1st and 99th percentile ratios {p01} {p99}");
}

fn capture_until_done(dir: &Path, config: &Path, kills: &[&str]) -> usize {
    let mut runs = 0;
    for (n, kill) in kills.iter().enumerate() {
        let args: Vec<&str> = if n == 0 {
            vec!["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", dir.to_str().unwrap()]
        } else {
            // The config as well: the first kill may come before the manifest is written.
            vec!["capture", "--resume", dir.to_str().unwrap(), "--config", config.to_str().unwrap(), "--dry-run"]
        };
        let out = if let Some(ms) = kill.strip_prefix("after-ms:") {
            // SIGKILL from outside, at whatever the capture is doing then.
            let mut child = Command::new(common::reflectrig_bin()).args(&args).env("RUST_LOG", "warn").spawn().unwrap();
            std::thread::sleep(Duration::from_millis(ms.parse().unwrap()));
            let _ = child.kill();
            child.wait_with_output().unwrap()
        } else {
            reflectrig_with(&args, &[("REFLECTRIG_KILL_AT", kill)])
        };
        assert!(!out.status.success(), "run {n} ({kill}) was not killed: {}", String::from_utf8_lossy(&out.stdout));
        runs += 1;
    }
    let out = reflectrig_with(&["capture", "--resume", dir.to_str().unwrap(), "--dry-run", "--verify"], &[]);
    assert!(out.status.success(), "final resume: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    runs + 1
}

#[test]
#[cfg_attr(not(feature = "fault-injection"), ignore = "needs the fault-injection feature: run ./test.sh")]
fn a_capture_killed_at_ten_points_resumes_to_the_same_bytes() {
    let (_, expected) = reference();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("dataset");
    let config = common::sim_small_path();
    // Each kill counts from the start of its own run: a file write is the manifest or a
    // sample, a journal append a sample's line.
    // Counted kills add up to 492 samples and the timed ones to a few hundred at most,
    // so every kill lands before the capture could finish.
    let kills = [
        "file-write:1",
        "journal-append:40",
        "file-write:80",
        "after-ms:400",
        "journal-append:100",
        "file-write:120",
        "after-ms:600",
        "journal-append:1",
        "file-write:60",
        "journal-append:90",
    ];
    let runs = capture_until_done(&data, &config, &kills);
    assert_eq!(runs, 11);
    let got = files(&data);
    assert_eq!(got.len(), 1280, "leftover or missing files");
    for (name, bytes) in expected.iter() {
        assert!(got.get(name) == Some(bytes), "{name} differs from the uninterrupted capture");
    }
    let journal = std::fs::read_to_string(data.join("journal.jsonl")).unwrap();
    let indices: std::collections::BTreeSet<usize> =
        journal.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["index"].as_u64().unwrap() as usize).collect();
    assert_eq!(indices.len(), 1280);
}

/// A rig config's simulated world and a new dataset for it in `dir`, for a session run
/// in this process.
fn new_dry_run(text: &str, dir: &Path) -> (RigConfig, DryRun, Prepared) {
    let config = RigConfig::parse(Path::new("test.toml"), text).unwrap();
    let dry = DryRun::start(&config).unwrap();
    let prepared = Prepared::create(&config, text, dir).unwrap();
    (config, dry, prepared)
}

/// A capture in this process, on a world whose lights can be looked at afterwards.
async fn in_process(text: &str, dir: &Path, resume: bool, abort_after: Option<usize>) -> (Outcome, Arc<reflectrig_sim::world::World>) {
    let config = RigConfig::parse(Path::new("test.toml"), text).unwrap();
    let dry = DryRun::start(&config).unwrap();
    let prepared = if resume { Prepared::resume(&config, dir, false).unwrap() } else { Prepared::create(&config, text, dir).unwrap() };
    let (control_tx, control_rx) = watch::channel(Control::Run);
    let (progress_tx, mut progress_rx) = watch::channel(Progress::default());
    if let Some(n) = abort_after {
        tokio::spawn(async move {
            while progress_rx.changed().await.is_ok() {
                if progress_rx.borrow().done >= n {
                    let _ = control_tx.send(Control::Abort);
                    return;
                }
            }
        });
    } else {
        std::mem::forget(control_tx);
    }
    let outcome = engine::run(Arc::new(DryRun::scaled(&config)), prepared, dry.camera(), dry.paths(), control_rx, progress_tx).await.unwrap();
    (outcome, dry.served.world.clone())
}

fn assert_same_as_reference(dir: &Path) {
    let (_, expected) = reference();
    let got = files(dir);
    assert_eq!(got.len(), 1280);
    for (name, bytes) in expected {
        assert!(got.get(name) == Some(bytes), "{name} differs from the fault-free capture");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbled_dropped_and_late_serial_bytes_are_retried_to_the_same_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let text = quick("[simulator.faults]\nseed = 3\ngarble_rate = 0.0003\ndrop_rate = 0.0003\ndelay_rate = 0.0005\ndelay_s = 0.4\n");
    let (outcome, world) = in_process(&text, dir.path(), false, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert!(!world.any_light_on());
    assert_same_as_reference(dir.path());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alarms_resets_and_a_vanished_turntable_port_are_rehomed_and_retaken() {
    let dir = tempfile::tempdir().unwrap();
    let text = quick("[simulator.faults]\nalarm_at_move = [5]\nreset_at_move = [12]\nvanish_at_command = [60]\nvanish_s = 0.3\n");
    let (outcome, world) = in_process(&text, dir.path(), false, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert!(!world.any_light_on());
    let journal = std::fs::read_to_string(dir.path().join("journal.jsonl")).unwrap();
    assert!(journal.contains("ALARM:1") && journal.contains("reset"), "the faults are in the journal's warnings");
    assert_same_as_reference(dir.path());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn brace_errors_and_a_vanished_brace_port_are_retried() {
    let dir = tempfile::tempdir().unwrap();
    let text = quick("[simulator.faults]\nbrace_error_at_command = [30, 31, 500]\nvanish_at_command = [700]\nvanish_port = \"brace\"\nvanish_s = 0.3\n");
    let (outcome, world) = in_process(&text, dir.path(), false, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert!(!world.any_light_on());
    assert_same_as_reference(dir.path());
}

/// An abort while a port that vanished mid-session was reopened waited out every attempt's
/// retries of the port (some 14 s each, a minute in all); now it ends the session at once,
/// with every light off.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_while_a_vanished_port_is_reopened_ends_the_session_at_once() {
    let dir = tempfile::tempdir().unwrap();
    // The turntable's port vanishes for a minute at its 12th command, a few moves in.
    let text = quick("[simulator.faults]\nvanish_at_command = [12]\nvanish_s = 60\n");
    let (config, dry, prepared) = new_dry_run(&text, dir.path());
    let paths = dry.paths();
    let (control_tx, control_rx) = watch::channel(Control::Run);
    let (progress_tx, _progress_rx) = watch::channel(Progress::default());
    let link = PathBuf::from(&paths.turntable);
    let aborted = tokio::spawn(async move {
        while link.exists() {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let at = std::time::Instant::now();
        let _ = control_tx.send(Control::Abort);
        at
    });
    let outcome = engine::run(Arc::new(DryRun::scaled(&config)), prepared, dry.camera(), paths, control_rx, progress_tx).await.unwrap();
    let took = aborted.await.unwrap().elapsed();
    assert_eq!(outcome, Outcome::Aborted);
    assert!(took < Duration::from_secs(5), "the session ended {took:?} after the abort");
    assert!(!dry.served.world.any_light_on());
}

/// A table left 170° from home takes some 7 s to home as the session starts; an abort
/// meanwhile waited for the homing (and so for up to the move timeout); now it ends the
/// session at once, with every light off.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_while_the_table_homes_at_the_start_ends_the_session_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let text = quick("table_start_deg = 170.0\n").replace("time_scale = 0.0", "time_scale = 1.0");
    let (config, dry, prepared) = new_dry_run(&text, dir.path());
    let (control_tx, control_rx) = watch::channel(Control::Run);
    let (progress_tx, _progress_rx) = watch::channel(Progress::default());
    let world = dry.served.world.clone();
    let aborted = tokio::spawn(async move {
        while world.snapshot().0 > 160.0 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let at = std::time::Instant::now();
        let _ = control_tx.send(Control::Abort);
        at
    });
    let outcome = engine::run(Arc::new(DryRun::scaled(&config)), prepared, dry.camera(), dry.paths(), control_rx, progress_tx).await.unwrap();
    let took = aborted.await.unwrap().elapsed();
    assert_eq!(outcome, Outcome::Aborted);
    assert!(took < Duration::from_secs(2), "the session ended {took:?} after the abort");
    let (table_deg, _) = dry.served.world.snapshot();
    assert!(table_deg > 20.0, "the session waited for the homing: the table is at {table_deg}°");
    assert!(!dry.served.world.any_light_on());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_busy_camera_a_wrong_exposure_and_a_dark_light_are_retried() {
    let dir = tempfile::tempdir().unwrap();
    let text = quick("[simulator.faults]\ncamera_busy_at_capture = [7, 300]\nignore_exposure_at_capture = [42]\ndark_lights = [9]\ndark_light_tries = 1\n");
    let (outcome, world) = in_process(&text, dir.path(), false, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert!(!world.any_light_on());
    let journal = std::fs::read_to_string(dir.path().join("journal.jsonl")).unwrap();
    assert!(journal.contains("did not come on") && journal.contains("camera busy"), "warnings journaled");
    assert_same_as_reference(dir.path());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_light_that_stays_dark_pauses_the_session_and_a_resume_finishes_it() {
    let dir = tempfile::tempdir().unwrap();
    // Light 9 stays dark for more tries than the retries allow.
    let text = quick("[simulator.faults]\ndark_lights = [9]\ndark_light_tries = 10\n");
    let (outcome, world) = in_process(&text, dir.path(), false, None).await;
    let Outcome::Paused(reason) = outcome else { panic!("{outcome:?}") };
    assert!(reason.contains("light 9 did not come on"), "{reason}");
    assert!(!world.any_light_on(), "lights off on a pause");
    // The light is fixed: the same rig without the fault resumes to a complete dataset.
    let (outcome, _) = in_process(&quick(""), dir.path(), true, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert_same_as_reference(dir.path());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_aborted_session_switches_the_lights_off_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let (outcome, world) = in_process(&sim_small(), dir.path(), false, Some(100)).await;
    assert_eq!(outcome, Outcome::Aborted);
    assert!(!world.any_light_on());
    let (outcome, _) = in_process(&sim_small(), dir.path(), true, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert_same_as_reference(dir.path());
}

#[test]
#[cfg_attr(not(feature = "fault-injection"), ignore = "needs the fault-injection feature: run ./test.sh")]
fn a_full_disk_pauses_with_a_clear_message_and_no_partial_sample_is_taken() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("dataset");
    let config = common::sim_small_path();
    let out = reflectrig_with(
        &["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()],
        &[("REFLECTRIG_FAIL_WRITE_AT", "300")],
    );
    assert_eq!(out.status.code(), Some(3), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("capture paused") && stdout.contains("No space left on device") && stdout.contains("--resume"), "{stdout}");
    // Sample files are either whole and journaled, or absent; no temporary is left.
    let journal = std::fs::read_to_string(data.join("journal.jsonl")).unwrap();
    assert_eq!(journal.lines().count(), files(&data).len());
    let out = reflectrig_with(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"], &[]);
    assert!(out.status.success());
    assert_same_as_reference(&data);
}

#[test]
#[cfg_attr(not(feature = "fault-injection"), ignore = "needs the fault-injection feature: run ./test.sh")]
fn a_resume_refuses_a_config_that_changes_the_data_and_takes_one_that_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("dataset");
    let config = common::sim_small_path();
    let out = reflectrig_with(
        &["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()],
        &[("REFLECTRIG_KILL_AT", "journal-append:5")],
    );
    assert!(!out.status.success());
    let other = dir.path().join("other.toml");
    std::fs::write(&other, sim_small().replace("seed = 1", "seed = 2")).unwrap();
    let out = reflectrig_with(&["capture", "--resume", data.to_str().unwrap(), "--config", other.to_str().unwrap(), "--dry-run"], &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("differs from the one") && stderr.contains("simulator: dataset seed: 1, config seed: 2\n"), "{stderr}");
    // A fresh capture into it is refused too.
    let out = reflectrig_with(&["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()], &[]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("already holds a dataset"));
    // Where the table stands at power-on does not change the data: that config resumes,
    // into the dataset an uninterrupted capture writes.
    std::fs::write(&other, sim_small().replace("seed = 1", "seed = 1\ntable_start_deg = 45")).unwrap();
    let out = reflectrig_with(&["capture", "--resume", data.to_str().unwrap(), "--config", other.to_str().unwrap(), "--dry-run"], &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_same_as_reference(&data);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn too_much_ambient_light_pauses_before_any_sample_is_taken() {
    let dir = tempfile::tempdir().unwrap();
    // [simulator] is the last section of sim-small: this key lands in it.
    let text = sim_small() + "ambient = 2.0\n";
    let (outcome, world) = in_process(&text, dir.path(), false, None).await;
    let Outcome::Paused(reason) = outcome else { panic!("{outcome:?}") };
    assert!(reason.contains("ambient light") && reason.contains("darken the room"), "{reason}");
    assert!(!world.any_light_on());
    assert_eq!(std::fs::read_dir(dir.path().join("samples")).unwrap().count(), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn adaptive_bracketing_takes_fewer_exposures_and_resumes_to_the_same_bytes() {
    // 8 steps × 10 lights: the bracket's choice is per sample, so a tenth of the rig shows it.
    let text = common::sim_small_reduced(8, 10).replace("bracketing = \"full\"", "bracketing = \"adaptive\"");
    let whole = tempfile::tempdir().unwrap();
    let (outcome, _) = in_process(&text, whole.path(), false, None).await;
    assert_eq!(outcome, Outcome::Complete);
    let journal = std::fs::read_to_string(whole.path().join("journal.jsonl")).unwrap();
    let taken: usize = journal.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["exposures_s"].as_array().unwrap().len()).sum();
    assert!(taken < 80 * 4, "adaptive took {taken} exposures, the full bracket 320");
    let split = tempfile::tempdir().unwrap();
    let (outcome, _) = in_process(&text, split.path(), false, Some(30)).await;
    assert_eq!(outcome, Outcome::Aborted);
    let (outcome, _) = in_process(&text, split.path(), true, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert_eq!(files(whole.path()), files(split.path()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_real_time_the_rig_moves_on_during_readouts_but_never_during_an_exposure() {
    // 2 steps × 4 lights, in real time at a quarter of the speed, against the same rig at
    // time scale 0. Exposures long enough that a light switched early would fall in one,
    // readouts long enough that a loaded machine still switches within one.
    let tiny = sim_small()
        .replace("turntable_steps = 32", "turntable_steps = 2")
        .replace("lights = 40", "lights = 4")
        .replace("exposures_s = [0.0005, 0.002, 0.008, 0.032]", "exposures_s = [0.04, 0.08, 0.16, 0.32]")
        .replace("readout_s = 0.05", "readout_s = 0.2");
    let instant = tempfile::tempdir().unwrap();
    let (outcome, _) = in_process(&tiny, instant.path(), false, None).await;
    assert_eq!(outcome, Outcome::Complete);
    let timed = tempfile::tempdir().unwrap();
    let (outcome, world) = in_process(&tiny.replace("time_scale = 0.0", "time_scale = 0.25"), timed.path(), false, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert_eq!(world.disturbed_exposures(), 0, "a light changed while the shutter was open");
    assert!(world.changes_in_readout() > 0, "the lights never changed during a readout: nothing overlapped");
    assert_eq!(files(instant.path()), files(timed.path()));
}

/// The simulator's camera, but it panics at its `at`-th exposure, saying whether a light was on.
struct PanickingCamera {
    inner: reflectrig::capture::dry_run::SimulatedCamera,
    world: Arc<reflectrig_sim::world::World>,
    exposures: usize,
    at: usize,
}

impl reflectrig::devices::camera::Camera for PanickingCamera {
    async fn expose(&mut self, exposure_s: f64) -> Result<reflectrig::devices::camera::Readout, reflectrig::devices::camera::CameraError> {
        self.exposures += 1;
        if self.exposures == self.at {
            panic!("injected camera panic, a light on: {}", self.world.any_light_on());
        }
        self.inner.expose(exposure_s).await
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_in_the_session_still_switches_every_light_off() {
    let dir = tempfile::tempdir().unwrap();
    let text = sim_small();
    let (config, dry, prepared) = new_dry_run(&text, dir.path());
    let world = dry.served.world.clone();
    // The dark bracket is 4 exposures; the 30th is inside a lit sample's bracket.
    let camera = PanickingCamera { inner: dry.camera(), world: world.clone(), exposures: 0, at: 30 };
    let (_control, control_rx) = watch::channel(Control::Run);
    let (progress_tx, _progress) = watch::channel(Progress::default());
    let result = engine::run_guarded(Arc::new(DryRun::scaled(&config)), prepared, camera, dry.paths(), control_rx, progress_tx).await;
    let Err(engine::CaptureError::Panicked { message, lights_off }) = result else { panic!("{result:?}") };
    assert_eq!(message, "injected camera panic, a light on: true");
    assert!(lights_off);
    assert!(!world.any_light_on());
    // What was written before the panic is sound: a resume completes the same dataset.
    let (outcome, _) = in_process(&text, dir.path(), true, None).await;
    assert_eq!(outcome, Outcome::Complete);
    assert_same_as_reference(dir.path());
}

#[test]
fn sigint_stops_a_foreground_capture_resumably() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("dataset");
    let config = common::sim_small_path();
    let child = Command::new(common::reflectrig_bin())
        .args(["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(data.join("journal.jsonl")).map(|j| j.lines().count()).unwrap_or(0) < 50 {
        assert!(t0.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(10));
    }
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGINT).unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(3));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("capture stopped, lights off") && stdout.contains("--resume"), "{stdout}");
    let out = reflectrig_with(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"], &[]);
    assert!(out.status.success());
    assert_same_as_reference(&data);
}

/// A foreground dry run of sim-small's scene at `width` × `height` into `data`, sent
/// SIGINT once its log has a line holding `at`: its exit status, stdout and log, and how
/// long it took to end after the signal.
fn sigint_at_a_log_line(dir: &Path, width: u32, height: u32, at: &str) -> (Option<i32>, String, String, Duration) {
    use std::io::BufRead as _;
    let data = dir.join("dataset");
    let config = dir.join("sized.toml");
    std::fs::write(&config, sim_small().replace("width = 48", &format!("width = {width}")).replace("height = 36", &format!("height = {height}"))).unwrap();
    let mut child = Command::new(common::reflectrig_bin())
        .args(["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()])
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut log = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    while !line.contains(at) {
        line.clear();
        assert!(log.read_line(&mut line).unwrap() > 0, "the capture ended before its log said `{at}`");
    }
    let sent = std::time::Instant::now();
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGINT).unwrap();
    // The rest of the log, so that the child never blocks on a full pipe.
    let rest = std::thread::spawn(move || std::io::read_to_string(log).unwrap());
    let out = child.wait_with_output().unwrap();
    let took = sent.elapsed();
    (out.status.code(), String::from_utf8_lossy(&out.stdout).into_owned(), rest.join().unwrap(), took)
}

#[test]
fn sigint_while_a_large_simulated_view_is_classified_stops_the_dry_run_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("dataset");
    // sim.toml's view: classifying its pixels takes seconds of both cores (9 s here).
    let (code, stdout, stderr, took) = sigint_at_a_log_line(dir.path(), 256, 192, "classifying the simulated view's 49152 pixels");
    assert_eq!(code, Some(3), "{stdout}\n{stderr}");
    assert!(took < Duration::from_secs(3), "the dry run ended {took:?} after SIGINT: it waited for the classification");
    assert!(stdout.contains("capture stopped, lights off") && stdout.contains("--resume"), "{stdout}");
    // Nothing half-made: no mask and no sample; the resume writes both.
    assert!(!data.join("classes.png").exists());
    assert_eq!(std::fs::read_to_string(data.join("journal.jsonl")).unwrap(), "");
}

#[test]
fn sigint_during_the_hand_off_stops_the_processing_and_says_how_to_process_the_complete_capture() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("dataset");
    // Four times sim-small's pixels, so that its [processing] takes a while.
    let (code, stdout, stderr, _) = sigint_at_a_log_line(dir.path(), 96, 72, "[processing]:");
    assert_eq!(code, Some(5), "{stdout}\n{stderr}");
    assert!(stdout.contains("capture complete") && stdout.contains("its processing was stopped"), "{stdout}");
    let field = reflectrig::jobs::process::processed_field(&data);
    assert!(!field.exists());
    assert_eq!(std::fs::read_to_string(data.join("journal.jsonl")).unwrap().lines().count(), 1280);
    // The command it gives processes the capture as its [processing] would have.
    let again = stdout.lines().find_map(|l| l.strip_prefix("process it with: reflectrig ")).unwrap_or_else(|| panic!("{stdout}"));
    let bin = common::reflectrig_bin();
    let out = Command::new("sh").arg("-c").arg(format!("'{}' {again}", bin.display())).output().unwrap();
    assert!(out.status.success(), "{again}: {}", String::from_utf8_lossy(&out.stderr));
    assert!(field.is_file());
}

#[test]
fn lights_off_switches_off_what_a_killed_controller_left_on() {
    let dir = tempfile::tempdir().unwrap();
    let sim = RigConfig::parse(Path::new("sim-small.toml"), &sim_small()).unwrap().simulator.unwrap();
    let served = reflectrig_sim::serve::Served::start(sim, &dir.path().join("served")).unwrap();
    let (turntable, brace) = served.links();
    served.world.brace_feed(b"L 3 255\n");
    assert!(served.world.any_light_on());
    let rig = sim_small().replacen("port = \"simulated\"", &format!("port = \"{}\"", turntable.display()), 1).replacen(
        "port = \"simulated\"",
        &format!("port = \"{}\"", brace.display()),
        1,
    );
    let config = dir.path().join("rig.toml");
    std::fs::write(&config, rig).unwrap();
    let out = reflectrig_with(&["lights-off", config.to_str().unwrap()], &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("is off"));
    assert!(!served.world.any_light_on());

    // A dry run's dataset names no real brace: said, and nothing is opened.
    let (dataset, _) = reference();
    let out = reflectrig_with(&["lights-off", dataset.to_str().unwrap()], &[]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("the brace is simulated"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// The simulator's camera, but the frame that its `short`-th exposure reads out is cut
/// short by a row, as a camera switched to another image size would deliver it.
struct ShortFrameCamera {
    inner: reflectrig::capture::dry_run::SimulatedCamera,
    exposures: usize,
    short: usize,
}

impl reflectrig::devices::camera::Camera for ShortFrameCamera {
    async fn expose(&mut self, exposure_s: f64) -> Result<reflectrig::devices::camera::Readout, reflectrig::devices::camera::CameraError> {
        self.exposures += 1;
        let readout = self.inner.expose(exposure_s).await?;
        if self.exposures != self.short {
            return Ok(readout);
        }
        let mut frame = readout.frame().await?;
        frame.height -= 1;
        frame.data.truncate(frame.width * frame.height * 3);
        Ok(reflectrig::devices::camera::Readout::done(frame))
    }
}

/// A capture whose `short`-th exposure gives a frame a row short: it must end complete
/// with every sample journaled and the same bytes as a fault-free capture.
async fn a_short_frame_is_retaken(short: usize) {
    let dir = tempfile::tempdir().unwrap();
    let text = sim_small();
    let (config, dry, prepared) = new_dry_run(&text, dir.path());
    let camera = ShortFrameCamera { inner: dry.camera(), exposures: 0, short };
    let (_control, control_rx) = watch::channel(Control::Run);
    let (progress_tx, _progress) = watch::channel(Progress::default());
    let outcome = engine::run_guarded(Arc::new(DryRun::scaled(&config)), prepared, camera, dry.paths(), control_rx, progress_tx).await.unwrap();
    assert_eq!(outcome, Outcome::Complete);
    let journal = std::fs::read_to_string(dir.path().join("journal.jsonl")).unwrap();
    assert_eq!(journal.lines().count(), 1280, "complete, but not every sample is journaled");
    assert!(!dry.served.world.any_light_on());
    assert_same_as_reference(dir.path());
}

// 4 dark exposures, then 4 per sample, longest first.

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_frame_in_the_last_bracket_is_retaken_and_complete_means_every_sample_journaled() {
    // The last bracket's first (longest) exposure: merged with full frames, it used to
    // make the writer panic, and the session read complete with 1279 samples.
    a_short_frame_is_retaken(4 + 1279 * 4 + 1).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_frame_read_out_after_the_rig_moved_on_is_retaken_not_written() {
    // The last exposure of a bracket in the middle, read out while the next light settles:
    // it used to be merged into a sample of the wrong size.
    a_short_frame_is_retaken(4 + 640 * 4).await;
}

#[test]
#[cfg_attr(not(feature = "fault-injection"), ignore = "needs the fault-injection feature: run ./test.sh")]
fn a_dataset_writer_that_panics_pauses_the_session_instead_of_reporting_it_complete() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("dataset");
    let config = common::sim_small_path();
    let out = reflectrig_with(
        &["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()],
        &[("REFLECTRIG_PANIC_AT", "writer:1280")],
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{}", common::said(&out));
    assert!(stdout.contains("capture paused: the dataset writer failed unexpectedly") && stdout.contains("--resume"), "{stdout}");
    let journal = std::fs::read_to_string(data.join("journal.jsonl")).unwrap();
    assert_eq!(journal.lines().count(), 1279);
    let out = reflectrig_with(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"], &[]);
    assert!(out.status.success(), "{}", common::said(&out));
    assert_same_as_reference(&data);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pause_whose_lights_cannot_be_switched_off_says_so_and_the_session_goes_on_after_it() {
    use reflectrig::capture::engine::SessionState;
    let dir = tempfile::tempdir().unwrap();
    // The brace's first two commands start it (ID?, OFF); it refuses the next twelve: every
    // try of the pause's lights-off (OFF, then a reopened brace's ID?) fails.
    let text = quick("[simulator.faults]\nbrace_error_at_command = [3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14]\n");
    let (config, dry, prepared) = new_dry_run(&text, dir.path());
    // Paused from the start: the session stops before its first sample.
    let (control_tx, control_rx) = watch::channel(Control::Pause);
    let (progress_tx, mut progress_rx) = watch::channel(Progress::default());
    let watcher = tokio::spawn(async move {
        while progress_rx.changed().await.is_ok() {
            let p = progress_rx.borrow().clone();
            if p.state == SessionState::LightsOn {
                let _ = control_tx.send(Control::Run);
                return (p.state, p.lights_off_error);
            }
            if p.state == SessionState::Paused {
                let _ = control_tx.send(Control::Run);
                return (p.state, None);
            }
        }
        (SessionState::Failed, None)
    });
    let outcome = engine::run(Arc::new(DryRun::scaled(&config)), prepared, dry.camera(), dry.paths(), control_rx, progress_tx).await.unwrap();
    let (state, error) = watcher.await.unwrap();
    assert_eq!(state, SessionState::LightsOn, "a pause whose lights-off failed read as an ordinary pause");
    let error = error.expect("the reason the lights could not be switched off");
    assert!(error.contains("LED driver fault"), "{error}");
    assert_eq!(outcome, Outcome::Complete);
    assert!(!dry.served.world.any_light_on());
    assert_same_as_reference(dir.path());
}

#[test]
fn a_capture_whose_lights_cannot_be_switched_off_after_brace_faults_says_so_and_exits_4() {
    let dir = tempfile::tempdir().unwrap();
    // From its 20th command on, the brace refuses everything: the sample in flight fails,
    // and so does every try to switch the lights off at the end.
    let refused: Vec<String> = (20..=200).map(|n| n.to_string()).collect();
    let config = dir.path().join("rig.toml");
    std::fs::write(&config, quick(&format!("[simulator.faults]\nbrace_error_at_command = [{}]\n", refused.join(", ")))).unwrap();
    let data = dir.path().join("dataset");
    let out = reflectrig_with(&["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()], &[]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(4), "{}", common::said(&out));
    assert!(stdout.contains("could NOT be switched off") && stdout.contains("reflectrig lights-off"), "{stdout}");
    assert!(!stdout.contains("lights off;"), "{stdout}");
}

/// A small seeded generator for the soak's kill points (xorshift64*).
struct Seeded(u64);

impl Seeded {
    fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) % n
    }
}

#[test]
#[cfg_attr(not(feature = "fault-injection"), ignore = "needs the fault-injection feature: run ./test.sh")]
fn a_capture_killed_at_random_moments_resumes_each_time_to_the_same_bytes() {
    // 10 kills here; REFLECTRIG_SOAK_KILLS=100 for the long soak. The seed is printed, and
    // REFLECTRIG_SOAK_SEED repeats a run. The rig is sim-small cut to 8 steps × 10 lights
    // (80 samples, a 16th of its time): every kill point and resume path is the same, and
    // ten kills cost what one of the whole rig did.
    let kills: u64 = std::env::var("REFLECTRIG_SOAK_KILLS").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
    let seed: u64 = std::env::var("REFLECTRIG_SOAK_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(20261215);
    println!("soak: {kills} kills, seed {seed}");
    let mut rng = Seeded(seed.max(1));
    let work = tempfile::tempdir().unwrap();
    let config = work.path().join("rig.toml");
    std::fs::write(&config, common::sim_small_reduced(8, 10)).unwrap();
    let capture = |data: &Path| ["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()].map(String::from);
    let reference_dir = work.path().join("reference");
    let out = reflectrig_with(&capture(&reference_dir).each_ref().map(String::as_str), &[]);
    assert!(out.status.success(), "{}", common::said(&out));
    let reference = files(&reference_dir);
    assert_eq!(reference.len(), 80);
    for k in 0..kills {
        let kill = match rng.below(3) {
            0 => format!("file-write:{}", 1 + rng.below(81)),
            1 => format!("journal-append:{}", 1 + rng.below(80)),
            // The whole capture takes about 1.5 s here.
            _ => format!("after-ms:{}", 20 + rng.below(1500)),
        };
        println!("soak kill {k}: {kill}");
        let data = work.path().join(format!("dataset-{k}"));
        let args = capture(&data);
        let args = args.each_ref().map(String::as_str);
        let out = if let Some(ms) = kill.strip_prefix("after-ms:") {
            let mut child = Command::new(common::reflectrig_bin()).args(args).env("RUST_LOG", "warn").stdout(std::process::Stdio::null()).spawn().unwrap();
            std::thread::sleep(Duration::from_millis(ms.parse().unwrap()));
            let _ = child.kill();
            child.wait_with_output().unwrap()
        } else {
            reflectrig_with(&args, &[("REFLECTRIG_KILL_AT", &kill)])
        };
        // A late timed kill may find the capture already complete: then there is nothing to resume.
        if !out.status.success() {
            let resumed = if data.join("manifest.toml").exists() {
                reflectrig_with(&["capture", "--resume", data.to_str().unwrap(), "--dry-run", "--verify"], &[])
            } else {
                reflectrig_with(&["capture", "--resume", data.to_str().unwrap(), "--config", config.to_str().unwrap(), "--dry-run"], &[])
            };
            assert!(resumed.status.success(), "kill {k} ({kill}, seed {seed}): the resume failed: {}", common::said(&resumed));
        }
        assert!(files(&data) == reference, "kill {k} ({kill}, seed {seed}): the samples differ from the fault-free capture");
    }
}

/// An abort (Ctrl-C, the daemon's abort) while a missing port was retried waited out the
/// retries, some 14 s, before the session ended; now it ends the session at once.
#[tokio::test(start_paused = true)]
async fn an_abort_while_a_missing_port_is_retried_ends_the_session_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let text = sim_small();
    let data = dir.path().join("dataset");
    let (config, dry, prepared) = new_dry_run(&text, &data);
    let missing = dir.path().join("no-such-port").to_str().unwrap().to_string();
    let paths = engine::PortPaths { turntable: missing.clone(), brace: missing };
    let (control_tx, control_rx) = watch::channel(Control::Run);
    let (progress_tx, _progress_rx) = watch::channel(Progress::default());
    tokio::spawn(async move {
        tokio::time::sleep(Duration::from_secs(1)).await;
        let _ = control_tx.send(Control::Abort);
    });
    let started = tokio::time::Instant::now();
    let outcome = engine::run(Arc::new(DryRun::scaled(&config)), prepared, dry.camera(), paths, control_rx, progress_tx).await.unwrap();
    assert_eq!(outcome, Outcome::Aborted);
    let took = started.elapsed();
    assert!(took >= Duration::from_secs(1) && took < Duration::from_millis(1100), "the abort took {took:?}");
}
