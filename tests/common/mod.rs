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

/// The gphoto2 template's config text (its ports are real devices, missing here).
pub fn lightstage() -> String {
    std::fs::read_to_string(configs_dir().join("lightstage.toml")).unwrap()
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

/// Every file under `dir` with its bytes, sorted by path: what a refused command must leave
/// as it was.
pub fn files_under(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        if e.file_type().unwrap().is_dir() {
            out.extend(files_under(&e.path()));
        } else {
            out.push((e.path(), std::fs::read(e.path()).unwrap()));
        }
    }
    out.sort();
    out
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

/// sim-small's dry-run capture, made once for the whole test binary and shared by its
/// tests, which only read it: [`copy_of_sim_small`] gives a test a copy to damage.
pub fn sim_small_dataset() -> &'static Path {
    static DATASET: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DATASET.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("sim-small-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        capture_sim_small(&dir)
    })
}

/// A copy of [`sim_small_dataset`] in `dir/dataset`, for a test that changes its files.
pub fn copy_of_sim_small(dir: &Path) -> PathBuf {
    let (from, to) = (sim_small_dataset(), dir.join("dataset"));
    for sub in ["", "samples"] {
        std::fs::create_dir_all(to.join(sub)).unwrap();
        for entry in std::fs::read_dir(from.join(sub)).unwrap() {
            let path = entry.unwrap().path();
            if path.is_file() {
                std::fs::copy(&path, to.join(sub).join(path.file_name().unwrap())).unwrap();
            }
        }
    }
    to
}

/// A CSV file's rows, each a map from its header's names to the row's fields.
pub fn csv_rows(text: &str) -> Vec<std::collections::HashMap<String, String>> {
    let mut lines = text.lines();
    let head: Vec<String> = lines.next().unwrap_or_default().split(',').map(String::from).collect();
    lines.map(|l| head.iter().cloned().zip(l.split(',').map(String::from)).collect()).collect()
}

/// A world served by `reflectrig-sim serve` on ptys and a camera socket, stopped when
/// dropped.
pub struct ServedWorld {
    child: std::process::Child,
    pub dir: PathBuf,
    pub socket: String,
}

impl ServedWorld {
    /// Serves the world of `config` (a rig config's text) from files under `dir`.
    pub fn start(dir: &Path, config: &str) -> ServedWorld {
        use std::io::BufRead;
        let world_config = dir.join("world.toml");
        std::fs::write(&world_config, config).unwrap();
        let served = dir.join("served");
        let mut child = Command::new(sim_bin())
            .args(["serve", "--config", world_config.to_str().unwrap(), "--dir", served.to_str().unwrap()])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
        let announced: Vec<String> = (0..3).map(|_| lines.next().unwrap().unwrap()).collect();
        let socket = announced[2].strip_prefix("camera: ").unwrap().to_string();
        ServedWorld { child, dir: served, socket }
    }

    /// `config` turned into the controller's config for this world: the gphoto2 backend
    /// through `reflectrig-sim gphoto2`, the served ports, and `camera` added to `[camera]`.
    pub fn rig_config(&self, config: &str, camera: &str) -> String {
        let command = format!("backend = \"gphoto2\"\ncommand = \"{} gphoto2 --socket {}\"\n{camera}", sim_bin().display(), self.socket);
        config
            .replace("backend = \"simulated\"", command.trim_end())
            .replacen("port = \"simulated\"", &format!("port = \"{}\"", self.dir.join("turntable").display()), 1)
            .replacen("port = \"simulated\"", &format!("port = \"{}\"", self.dir.join("brace").display()), 1)
    }
}

impl Drop for ServedWorld {
    fn drop(&mut self) {
        let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.child.id() as i32), nix::sys::signal::Signal::SIGTERM);
        let _ = self.child.wait();
    }
}
