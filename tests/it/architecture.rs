//! The layers hold: the controller builds without the simulated rig, the simulator knows
//! nothing of the controller, the library has no command line, and the release build has
//! no test-only hooks.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The packages `cargo tree` lists for `args`, one name a line.
fn tree(args: &[&str]) -> Vec<String> {
    let out = Command::new(env!("CARGO"))
        .args(["tree", "-e", "normal", "--prefix", "none", "--format", "{p}", "--frozen"])
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(out.status.success(), "cargo tree {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().filter_map(|l| l.split_whitespace().next().map(String::from)).collect()
}

#[test]
fn the_controller_without_default_features_links_no_simulator() {
    let without = tree(&["-p", "reflectrig", "--no-default-features"]);
    assert!(without.iter().any(|p| p == "reflectrig-core"), "{without:?}");
    assert!(!without.iter().any(|p| p == "reflectrig-sim"), "reflectrig-sim is linked without the simulated-rig feature");
    let with = tree(&["-p", "reflectrig"]);
    assert!(with.iter().any(|p| p == "reflectrig-sim"), "the default build has the simulated rig for dry runs");
}

#[test]
fn the_simulator_depends_on_the_core_and_not_on_the_controller() {
    let sim = tree(&["-p", "reflectrig-sim"]);
    assert!(sim.iter().any(|p| p == "reflectrig-core"), "{sim:?}");
    assert!(!sim.iter().any(|p| p == "reflectrig"), "the simulator depends on the controller");
}

/// Every `.rs` file under `dir`.
fn sources(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(sources(&path));
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    out
}

#[test]
fn clap_and_the_cli_module_are_only_on_the_binary_side() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let binary_side = |p: &Path| p == src.join("main.rs") || p.starts_with(src.join("cli"));
    for file in sources(&src).into_iter().filter(|p| !binary_side(p)) {
        let text = std::fs::read_to_string(&file).unwrap();
        assert!(!text.contains("clap"), "{} uses clap: argument parsing belongs to the binary", file.display());
        assert!(!text.contains("cli::"), "{} reaches into the command line", file.display());
    }
    let lib = std::fs::read_to_string(src.join("lib.rs")).unwrap();
    assert!(!lib.contains("mod cli"), "the library exports the command line");
}

#[test]
fn fault_injection_is_behind_its_feature() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    for file in sources(&src) {
        let text = std::fs::read_to_string(&file).unwrap();
        if text.contains("REFLECTRIG_KILL_AT\")") || text.contains("REFLECTRIG_FAIL_WRITE_AT\")") {
            assert!(file.ends_with("dataset/fault_injection.rs"), "{} reads a fault-injection variable", file.display());
        }
    }
    let hooks = std::fs::read_to_string(src.join("dataset/fault_injection.rs")).unwrap();
    let reads = hooks.find("std::env::var(\"REFLECTRIG_KILL_AT\")").unwrap();
    let gated = hooks.find("#[cfg(feature = \"fault-injection\")]\nmod injected").unwrap();
    assert!(gated < reads, "the variables are read outside the feature-gated module");
}
