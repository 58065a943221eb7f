//! What the integration tests share: the shipped rig configs, the binaries, and runners.
//! Each test file takes what it needs with `mod common;`.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The folder of the shipped rig configs.
pub fn configs_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("rig-configs")
}

/// The small simulated rig's config file.
pub fn sim_small_path() -> PathBuf {
    configs_dir().join("sim-small.toml")
}

/// The small simulated rig's config text.
pub fn sim_small() -> String {
    std::fs::read_to_string(sim_small_path()).unwrap()
}

/// sim-small reduced to `steps` turntable steps × `lights` lights.
pub fn sim_small_reduced(steps: u32, lights: u32) -> String {
    sim_small().replace("turntable_steps = 32", &format!("turntable_steps = {steps}")).replace("lights = 40", &format!("lights = {lights}"))
}

/// The `reflectrig` binary under test.
pub fn reflectrig_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_reflectrig"))
}

/// The simulator's binary, beside ours in the target folder; built if a lone
/// `cargo test -p reflectrig` left it out.
pub fn sim_bin() -> PathBuf {
    let sim = reflectrig_bin().with_file_name("reflectrig-sim");
    if !sim.exists() {
        // `cargo test --workspace` builds it; a lone `cargo test -p reflectrig` may not.
        let status = Command::new(env!("CARGO")).args(["build", "--release", "-p", "reflectrig-sim"]).status().unwrap();
        assert!(status.success(), "cannot build reflectrig-sim");
    }
    sim
}

/// Runs `reflectrig` with `args` (logging at `warn`) and `env`; returns what it did.
pub fn reflectrig_with(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(reflectrig_bin());
    cmd.args(args).env("RUST_LOG", "warn");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().unwrap()
}

/// Runs `reflectrig` with `args`.
pub fn reflectrig(args: &[&str]) -> Output {
    reflectrig_with(args, &[])
}

/// A command's stdout and stderr, for assertion messages.
pub fn said(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

/// A dry-run capture of the whole small simulated rig (1280 samples) into `dir/dataset`.
pub fn capture_sim_small(dir: &Path) -> PathBuf {
    let data = dir.join("dataset");
    let out = reflectrig(&["capture", "--config", sim_small_path().to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    data
}
