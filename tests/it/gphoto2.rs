//! The gphoto2 backend end to end: a capture that is not a dry run, over the served
//! world's ptys, with `reflectrig-sim gphoto2` as the camera program downloading 16-bit
//! PNGs, writes the same samples as a dry run of the same rig. (RAW downloads: `raw.rs`.)

use crate::common;

use std::process::Command;

/// A capture through `reflectrig-sim gphoto2` (`env` goes to it) of a world with
/// `faults`, against a dry run of the same rig; returns the capture's log.
fn gphoto2_capture_writes_what_a_dry_run_writes(faults: &str, env: &[(&str, &str)]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let world = common::sim_small_reduced(2, 4) + faults;
    let served = common::ServedWorld::start(dir.path(), &world);
    let world_config = dir.path().join("world.toml");
    let rig = served.rig_config(&world, "format = \"png\"");
    let rig_config = dir.path().join("rig.toml");
    std::fs::write(&rig_config, &rig).unwrap();
    let real = dir.path().join("real");
    let out = Command::new(common::reflectrig_bin())
        .args(["capture", "--config", rig_config.to_str().unwrap(), "--out", real.to_str().unwrap()])
        .env("RUST_LOG", "info")
        .envs(env.iter().copied())
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr).to_string();
    drop(served);
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    let dry = dir.path().join("dry");
    let out = Command::new(common::reflectrig_bin())
        .args(["capture", "--config", world_config.to_str().unwrap(), "--dry-run", "--out", dry.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success());
    for n in 0..8 {
        let name = format!("samples/{n:04}.exr");
        assert_eq!(std::fs::read(real.join(&name)).unwrap(), std::fs::read(dry.join(&name)).unwrap(), "{name}");
    }
    log
}

#[test]
fn a_gphoto2_capture_over_real_ptys_writes_what_a_dry_run_writes() {
    // The camera is busy at its 10th frame: the shell reports it, the frame is retaken.
    let log = gphoto2_capture_writes_what_a_dry_run_writes("\n[simulator.faults]\ncamera_busy_at_capture = [10]\n", &[]);
    assert!(log.contains("one --shell session for the capture"), "{log}");
    assert!(log.contains("camera busy"), "{log}");
}

#[test]
fn a_gphoto2_without_a_shell_is_run_once_per_frame_to_the_same_samples() {
    let log = gphoto2_capture_writes_what_a_dry_run_writes("", &[("REFLECTRIG_SIM_GPHOTO2_NO_SHELL", "1")]);
    assert!(log.contains("--shell would not start") && log.contains("once per frame"), "{log}");
}
