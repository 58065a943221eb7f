//! `process` at scale: sharded runs merged into the very bytes of an unsharded one, merge's
//! refusals, the band reader's refusals of damaged samples, and memory that stays flat
//! as the image grows.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{reflectrig, said};

/// sim-small's dry-run capture, made once for this file's tests.
fn dataset() -> &'static Path {
    static DATASET: OnceLock<PathBuf> = OnceLock::new();
    DATASET.get_or_init(|| common::capture_sim_small(&tempfile::tempdir().unwrap().keep()))
}

/// `process` with MBA, 9/7 and the 0.2 % rule, unless `extra` gives `--coeffs`.
fn process(data: &Path, extra: &[&str], out: &Path) -> std::process::Output {
    let mut args = vec!["process", data.to_str().unwrap(), "--method", "mba", "--basis", "cdf97", "--out", out.to_str().unwrap()];
    if !extra.contains(&"--coeffs") {
        args.extend(["--threshold", "0.002"]);
    }
    args.extend_from_slice(extra);
    reflectrig(&args)
}

/// The unsharded field of [`dataset`].
fn whole() -> &'static Vec<u8> {
    static WHOLE: OnceLock<Vec<u8>> = OnceLock::new();
    WHOLE.get_or_init(|| {
        let out = tempfile::tempdir().unwrap().keep().join("whole.field");
        let o = process(dataset(), &[], &out);
        assert!(o.status.success(), "{}", said(&o));
        std::fs::read(out).unwrap()
    })
}

fn parts(dir: &Path, count: usize, extra: &[&str]) -> Vec<PathBuf> {
    (1..=count)
        .map(|i| {
            let part = dir.join(format!("part-{i}-of-{count}.field"));
            let shard = format!("{i}/{count}");
            let mut args = vec!["--shard", shard.as_str()];
            args.extend_from_slice(extra);
            let o = process(dataset(), &args, &part);
            assert!(o.status.success(), "{}", said(&o));
            part
        })
        .collect()
}

fn merge(parts: &[PathBuf], out: &Path) -> std::process::Output {
    let mut args = vec!["field", "merge"];
    args.extend(parts.iter().map(|p| p.to_str().unwrap()));
    args.extend(["--out", out.to_str().unwrap()]);
    reflectrig(&args)
}

#[test]
fn sharded_runs_merge_into_the_bytes_of_an_unsharded_run_for_1_2_3_and_7_shards() {
    let dir = tempfile::tempdir().unwrap();
    for count in [1, 2, 3, 7] {
        let mut parts = parts(dir.path(), count, &[]);
        // Merge takes the parts in any order.
        parts.reverse();
        let out = dir.path().join(format!("merged-{count}.field"));
        let o = merge(&parts, &out);
        assert!(o.status.success(), "{count} shards: {}", said(&o));
        assert!(std::fs::read(&out).unwrap() == *whole(), "{count} shards: the merged field differs from the unsharded one");
    }
}

#[test]
fn a_part_is_not_a_field_and_relight_says_to_merge_it() {
    let dir = tempfile::tempdir().unwrap();
    let parts = parts(dir.path(), 2, &[]);
    let o = reflectrig(&["relight", parts[0].to_str().unwrap(), "--light", "dir:30:40", "--out", dir.path().join("frames").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(said(&o).contains("part 1 of 2") && said(&o).contains("field merge"), "{}", said(&o));
}

#[test]
fn merge_refuses_other_runs_missing_or_repeated_shards_truncated_parts_and_whole_fields_naming_each() {
    let dir = tempfile::tempdir().unwrap();
    let three = parts(dir.path(), 3, &[]);
    let out = dir.path().join("out.field");
    let other_rule = dir.path().join("coeffs");
    std::fs::create_dir(&other_rule).unwrap();
    let coeffs = parts(&other_rule, 3, &["--coeffs", "64"]);
    let two = parts(dir.path(), 2, &[]);
    let truncated = dir.path().join("truncated.field");
    let bytes = std::fs::read(&three[1]).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let whole_field = dir.path().join("whole.field");
    std::fs::write(&whole_field, whole()).unwrap();
    let cases: Vec<(Vec<PathBuf>, String)> = vec![
        (vec![three[0].clone(), three[2].clone()], "shard(s) 2 of 3 missing".into()),
        (vec![three[0].clone(), three[1].clone(), three[1].clone(), three[2].clone()], "shard 2 of 3 given twice".into()),
        (vec![three[0].clone(), three[1].clone(), coeffs[2].clone()], format!("{}: the rule is", coeffs[2].display())),
        (vec![three[0].clone(), two[1].clone()], format!("{}: the shard count is 2", two[1].display())),
        (vec![three[0].clone(), truncated.clone(), three[2].clone()], format!("{}: truncated", truncated.display())),
        (vec![three[0].clone(), whole_field.clone()], format!("{}: a whole field", whole_field.display())),
        (vec![three[0].clone(), three[1].clone(), three[2].clone(), three[0].clone()], "shard 1 of 3 given twice".into()),
    ];
    for (given, want) in cases {
        let o = merge(&given, &out);
        assert!(!o.status.success(), "{given:?}");
        assert!(said(&o).contains(&want), "{given:?}: wanted {want:?} in {}", said(&o));
        assert!(!out.exists(), "{given:?}: an output was written");
    }
}

#[test]
fn a_sample_truncated_in_the_middle_is_refused_naming_it_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("dataset");
    std::fs::create_dir_all(copy.join("samples")).unwrap();
    for entry in std::fs::read_dir(dataset()).unwrap().chain(std::fs::read_dir(dataset().join("samples")).unwrap()) {
        let path = entry.unwrap().path();
        if path.is_file() {
            std::fs::copy(&path, copy.join(path.strip_prefix(dataset()).unwrap())).unwrap();
        }
    }
    let victim = copy.join("samples/0700.exr");
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let out = dir.path().join("out.field");
    let o = process(&copy, &[], &out);
    assert!(!o.status.success());
    assert!(said(&o).contains("samples/0700.exr"), "{}", said(&o));
    assert!(!out.exists());
    std::fs::remove_file(&victim).unwrap();
    let o = process(&copy, &[], &out);
    assert!(!o.status.success());
    assert!(said(&o).contains("0700.exr"), "{}", said(&o));
    assert!(!out.exists());
}

/// `reflectrig process` on a synthetic dataset of `width` × `height` with small bands:
/// its peak memory in MB, as it reports it.
fn peak_memory(dir: &Path, width: usize, height: usize) -> f64 {
    let data = dir.join(format!("synthetic-{width}x{height}"));
    reflectrig::dataset::synthetic::write(&data, width, height).unwrap();
    let out = dir.join(format!("{width}x{height}.field"));
    // Few coefficients, so that the band of samples, not the tiles in flight, is what
    // memory holds.
    let o = process(&data, &["--band-mb", "8", "--coeffs", "64"], &out);
    assert!(o.status.success(), "{}", said(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let peak = stdout.split("peak memory ").nth(1).and_then(|s| s.split(' ').next()).and_then(|v| v.parse().ok());
    std::fs::remove_dir_all(&data).unwrap();
    peak.unwrap_or_else(|| panic!("no peak memory in {stdout}"))
}

#[test]
fn peak_memory_stays_flat_when_the_image_grows_four_times() {
    let dir = tempfile::tempdir().unwrap();
    let small = peak_memory(dir.path(), 96, 64);
    let large = peak_memory(dir.path(), 192, 128);
    assert!(large <= 1.10 * small, "peak memory {small:.0} MB at 96×64, {large:.0} MB at 192×128");
}
