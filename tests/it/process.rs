//! `process` at scale: sharded runs merged into the very bytes of an unsharded one, merge's
//! refusals, the band reader's refusals of damaged samples, and memory that stays flat
//! as the image grows; and its options on sim-small's capture: K coefficients, the noise
//! rule in q9, specular lobes and the lobe study.

use crate::common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{reflectrig, said, sim_small_dataset as dataset};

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

/// Merges `parts` into `out` and asserts that it succeeds and gives the bytes of `whole`.
fn assert_merges_into(parts: &[PathBuf], out: &Path, whole: &[u8], what: &str) {
    let o = merge(parts, out);
    assert!(o.status.success(), "{what}: {}", said(&o));
    assert!(std::fs::read(out).unwrap() == whole, "{what}: the merged field differs from the unsharded one");
}

#[test]
fn sharded_runs_merge_into_the_bytes_of_an_unsharded_run_for_1_2_3_and_7_shards() {
    let dir = tempfile::tempdir().unwrap();
    for count in [1, 2, 3, 7] {
        let mut parts = parts(dir.path(), count, &[]);
        // Merge takes the parts in any order.
        parts.reverse();
        assert_merges_into(&parts, &dir.path().join(format!("merged-{count}.field")), whole(), &format!("{count} shards"));
    }
    // More shards than the image has tiles: the first holds none, which is said.
    let o = process(dataset(), &["--shard", "1/99"], &dir.path().join("empty.part"));
    let text = said(&o);
    assert!(o.status.success() && text.contains("shard 1/99 holds no tile") && text.contains(" 0 pixels") && !text.contains("per pixel)"), "{text}");
}

#[test]
fn without_a_rule_process_keeps_what_mba_9_7_and_the_0_2_percent_rule_keep_and_both_rules_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("default.field");
    let o = reflectrig(&["process", dataset().to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    assert!(std::fs::read(&out).unwrap() == *whole(), "the defaults' field differs from --method mba --basis cdf97 --threshold 0.002's");
    let both = dir.path().join("both.field");
    let o = reflectrig(&["process", dataset().to_str().unwrap(), "--coeffs", "5", "--threshold", "0.002", "--out", both.to_str().unwrap()]);
    assert!(!o.status.success() && said(&o).contains("cannot be used with") && !both.exists(), "{}", said(&o));
}

/// Asks to stop once `after` pixels are done.
struct StopAfter {
    after: u64,
    done: std::sync::atomic::AtomicU64,
}

impl reflectrig::jobs::ProgressSink for StopAfter {
    fn advance(&self, n: u64) {
        self.done.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
    }
    fn stopped(&self) -> bool {
        self.done.load(std::sync::atomic::Ordering::Relaxed) >= self.after
    }
}

#[test]
fn process_asked_to_stop_ends_at_its_next_block_and_leaves_nothing() {
    use reflectrig::jobs::process::{process, ProcessSpec};
    let dir = tempfile::tempdir().unwrap();
    let processing = reflectrig::rig::RigConfig::parse(Path::new("sim-small.toml"), &common::sim_small()).unwrap().processing.unwrap();
    let mut spec = ProcessSpec::hand_off(dataset(), &processing);
    spec.out = dir.path().join("stopped.field");
    let sink = StopAfter { after: 1, done: Default::default() };
    let stopped = process(&spec, &sink);
    assert!(matches!(stopped, Err(reflectrig::jobs::JobError::Stopped)), "{stopped:?}");
    // Stopped after its first blocks: a few pixels of sim-small's 872 were done, not all.
    let done = sink.done.into_inner();
    assert!((1..872).contains(&done), "{done} pixels done");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "the field's temporary is gone too");
    // Not asked, it runs to the end.
    let whole = process(&spec, &StopAfter { after: u64::MAX, done: Default::default() }).unwrap();
    assert_eq!(whole.pixels, 872);
    assert!(spec.out.is_file());
}

#[test]
fn a_band_being_read_stops_before_its_next_sample_file_once_asked() {
    use reflectrig::dataset::read::Captured;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let captured = Captured::open(dataset()).unwrap();
    let pixels = captured.object_pixels();
    let asked = AtomicUsize::new(0);
    // Asked before each of the 1280 files; says stop at the tenth.
    let stopped = captured.stack_unless(&pixels, &|| asked.fetch_add(1, Ordering::Relaxed) >= 10).unwrap();
    assert!(stopped.is_none());
    let asked = asked.into_inner();
    // Each of the pool's threads asks once more at most after the stop.
    assert!(asked < 10 + 2 * rayon::current_num_threads(), "asked {asked} times");
    // Never asked to stop, it reads what `stack` reads.
    let whole = captured.stack_unless(&pixels, &|| false).unwrap().unwrap();
    let stack = captured.stack(&pixels).unwrap();
    assert_eq!((whole.values, whole.valid), (stack.values, stack.valid));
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
    let copy = common::copy_of_sim_small(dir.path());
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

#[test]
fn process_reports_its_own_peak_memory_not_that_of_the_program_that_started_it() {
    let dir = tempfile::tempdir().unwrap();
    // This test program holds 512 MB more, every page touched, while it starts `process`
    // (a lab's pipeline, a notebook). Linux's getrusage carries a parent's high-water
    // mark over the exec; `process`'s own peak on sim-small is under 100 MB.
    // Spawning returns once the exec is done; then the memory goes.
    let held = vec![1u8; 512 << 20];
    let child = std::process::Command::new(common::reflectrig_bin())
        .args(["process", dataset().to_str().unwrap(), "--out", dir.path().join("x.field").to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn();
    assert_eq!(held.iter().step_by(4096).map(|&b| usize::from(b)).sum::<usize>(), held.len() / 4096);
    drop(held);
    let o = child.unwrap().wait_with_output().unwrap();
    assert!(o.status.success(), "{}", said(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let peak: f64 = stdout.split("peak memory ").nth(1).and_then(|s| s.split(' ').next()).and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("{stdout}"));
    assert!(peak < 300.0, "process said its peak memory was {peak} MB");
}

/// `process --method auto --target 0.2` of [`dataset`] into `out` (`extra` added).
fn process_auto(extra: &[&str], out: &Path) -> std::process::Output {
    let mut args = vec!["process", dataset().to_str().unwrap(), "--method", "auto", "--target", "0.2", "--threshold", "0.002", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    reflectrig(&args)
}

/// How the pixels of an `auto` field compare with `mba`'s ([`against_mba`]).
struct Against {
    /// At the full depth.
    full: usize,
    /// Of those, how many kept fewer coefficients than `mba`'s.
    fewer: usize,
    /// Of those, how many kept none (with lobes, a smooth rest under the loosened rule's
    /// allowance), which a background pixel is too.
    emptied: usize,
    /// Keeping a lattice.
    shallow: usize,
}

/// Every pixel of the `auto` field `auto` against the `mba` field `mba`: a full-depth one
/// must keep mba's coefficients, or fewer of them where its held-out error loosened the
/// rule, with the same values; a lattice one goes to `lattice`, and a background one is
/// empty in both.
fn against_mba(auto: &Path, mba: &Path, mut lattice: impl FnMut(&reflectrig::field::Sparse)) -> Against {
    use reflectrig::field::file::Reader;
    let (mut a, mut m) = (Reader::open(auto).unwrap(), Reader::open(mba).unwrap());
    let cells = a.header.grid_cols * a.header.grid_rows;
    let mut seen = Against { full: 0, fewer: 0, emptied: 0, shallow: 0 };
    for t in 0..a.tiles() {
        for (pa, pm) in a.tile(t).unwrap().iter().zip(m.tile(t).unwrap()) {
            match pa.indices.first() {
                Some(&i) if i as usize >= cells => {
                    lattice(pa);
                    seen.shallow += 1;
                }
                Some(_) => {
                    for (k, i) in pa.indices.iter().enumerate() {
                        let at = pm.indices.binary_search(i).unwrap_or_else(|_| panic!("a full-depth pixel keeps {i}, which mba's does not"));
                        assert_eq!(pa.values[3 * k..3 * k + 3], pm.values[3 * at..3 * at + 3], "coefficient {i}");
                    }
                    seen.fewer += usize::from(pa.indices.len() < pm.indices.len());
                    seen.full += 1;
                }
                None if pm.indices.is_empty() => {}
                None => {
                    seen.emptied += 1;
                    seen.fewer += 1;
                    seen.full += 1;
                }
            }
        }
    }
    seen
}

#[test]
fn auto_keeps_full_depth_pixels_as_mba_cut_by_their_held_out_error_and_the_rest_as_lattices() {
    use reflectrig::field::file::Reader;
    let dir = tempfile::tempdir().unwrap();
    let (auto, mba) = (dir.path().join("auto.field"), dir.path().join("mba.field"));
    std::fs::write(&mba, whole()).unwrap();
    let o = process_auto(&[], &auto);
    assert!(o.status.success(), "{}", said(&o));
    assert!(said(&o).contains("pixels per model"), "{}", said(&o));
    let version = |p: &Path| u32::from_le_bytes(std::fs::read(p).unwrap()[8..12].try_into().unwrap());
    assert_eq!((version(&auto), version(&mba)), (5, 5), "both in the current version");
    let header = Reader::open(&auto).unwrap().header;
    let lattices = header.lattice.expect("an auto field records its lattices");
    assert_eq!(header.method, "auto:0.2");
    let cells = header.grid_cols * header.grid_rows;
    let Against { full, fewer, emptied, shallow } = against_mba(&auto, &mba, |pa| {
        // One level's controls, all of them, in order.
        let level = lattices.level_of(pa.indices[0] as usize - cells).unwrap();
        let first = cells + lattices.offset(level);
        assert!(level < lattices.levels && pa.indices.iter().enumerate().all(|(k, &i)| i as usize == first + k));
        assert_eq!(pa.indices.len(), lattices.controls(level));
    });
    assert!(full > 0 && fewer > 0 && shallow > 0, "{full} full-depth ({fewer} of them with fewer coefficients) and {shallow} lattice pixels");
    assert_eq!(emptied, 0, "without lobes, no object pixel may keep nothing");
    // process says how many took a looser threshold: at least every one that kept fewer.
    let loosened: usize = said(&o)
        .lines()
        .find_map(|l| l.split_once(" full-depth pixels (").filter(|(_, rest)| rest.contains("took a threshold looser than the rule's")))
        .and_then(|(n, _)| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("{}", said(&o)));
    assert!((fewer..=full).contains(&loosened), "{loosened} loosened, {fewer} of {full} with fewer coefficients");
    // The model map says the same: white for the full depth, colours for the lattices.
    let map = dir.path().join("models.png");
    let o = reflectrig(&["inspect", "--model-map", auto.to_str().unwrap(), "--out", map.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let image = image::open(&map).unwrap().to_rgb8();
    let white = image.pixels().filter(|p| p.0 == [255, 255, 255]).count();
    let coloured = image.pixels().filter(|p| p.0 != [255, 255, 255] && p.0 != [0, 0, 0]).count();
    assert_eq!((white, coloured), (full, shallow));
    // It relights, lattices and all.
    let frames = dir.path().join("frames");
    let o = reflectrig(&["relight", auto.to_str().unwrap(), "--light", "sliver:30:20", "--out", frames.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let auto_merged = dir.path().join("merged.field");
    let parts: Vec<PathBuf> = (1..=2)
        .map(|i| {
            let part = dir.path().join(format!("auto-{i}.field"));
            let o = process_auto(&["--shard", &format!("{i}/2")], &part);
            assert!(o.status.success(), "{}", said(&o));
            part
        })
        .collect();
    assert_merges_into(&parts, &auto_merged, &std::fs::read(&auto).unwrap(), "auto shards");
}

/// Under a rule of K coefficients, `auto` keeps a lattice only where it has at most K
/// controls: a pixel whose lattice has more takes the full depth, cut to K as `mba`'s is,
/// so the field holds no more than `mba`'s (on sim-small at this target, lattices of
/// 1225 and 361 controls would otherwise make it twice `mba`'s size).
#[test]
fn auto_under_a_number_of_coefficients_keeps_no_lattice_of_more_controls_than_it() {
    let dir = tempfile::tempdir().unwrap();
    let (auto, mba) = (dir.path().join("auto.field"), dir.path().join("mba.field"));
    let o = reflectrig(&["process", dataset().to_str().unwrap(), "--method", "auto", "--target", "0.2", "--coeffs", "256", "--out", auto.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let o = process(dataset(), &["--coeffs", "256"], &mba);
    assert!(o.status.success(), "{}", said(&o));
    let mut largest = 0;
    let Against { full, fewer, shallow, .. } = against_mba(&auto, &mba, |pa| largest = largest.max(pa.indices.len()));
    assert!(full > 0 && shallow > 0, "{full} full-depth and {shallow} lattice pixels");
    assert!(largest <= 256, "a lattice of {largest} controls under a rule of 256 coefficients");
    assert_eq!(fewer, 0, "a rule of K keeps K at the full depth");
    let kept = |path: &Path| {
        let mut reader = reflectrig::field::file::Reader::open(path).unwrap();
        (0..reader.tiles()).map(|t| reader.tile(t).unwrap().iter().map(|p| p.indices.len()).sum::<usize>()).sum::<usize>()
    };
    assert!(kept(&auto) <= kept(&mba), "auto keeps {} values, mba {}", kept(&auto), kept(&mba));
}

/// `auto` makes its full-depth pixels pooled from many blocks (and, with lobes, from the
/// blocks' samples with the lobes taken off): each must still be its own.
#[test]
fn auto_with_lobes_keeps_every_lobe_and_full_depth_pixel_as_mba_with_lobes() {
    let dir = tempfile::tempdir().unwrap();
    let (auto, mba) = (dir.path().join("auto.field"), dir.path().join("mba.field"));
    let o = process(dataset(), &["--lobes"], &mba);
    assert!(o.status.success(), "{}", said(&o));
    let o = process_auto(&["--lobes"], &auto);
    assert!(o.status.success(), "{}", said(&o));
    let Against { full, fewer, emptied, shallow } = against_mba(&auto, &mba, |_| {});
    assert!(full > 16 && fewer > 0 && shallow > 0, "{full} full-depth ({fewer} of them with fewer coefficients) and {shallow} lattice pixels");
    // A pixel of lobes alone is no background on the model map: both maps have the same
    // object pixels, white in mba's.
    assert!(emptied > 0, "no pixel kept its lobes alone");
    let map = |field: &Path| {
        let map = dir.path().join("models.png");
        let o = reflectrig(&["inspect", "--model-map", field.to_str().unwrap(), "--out", map.to_str().unwrap()]);
        assert!(o.status.success(), "{}", said(&o));
        let image = image::open(&map).unwrap().to_rgb8();
        let white = image.pixels().filter(|p| p.0 == [255, 255, 255]).count();
        (white, image.pixels().filter(|p| p.0 != [255, 255, 255] && p.0 != [0, 0, 0]).count())
    };
    let ((white, coloured), (mba_white, mba_coloured)) = (map(&auto), map(&mba));
    assert_eq!((white + coloured, coloured, mba_coloured), (mba_white, shallow, 0), "{emptied} of lobes alone");
    let lobes = |p: &Path| reflectrig::field::mapped::open(p).unwrap().lobes;
    let (with_auto, with_mba) = (lobes(&auto), lobes(&mba));
    assert!(!with_mba.is_empty());
    assert_eq!(with_auto, with_mba);
}

#[test]
fn target_is_refused_for_methods_other_than_auto_and_out_of_range() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("f.field");
    let o = process(dataset(), &["--target", "0.1"], &out);
    assert!(!o.status.success() && said(&o).contains("--target is for --method auto"), "{}", said(&o));
    let o = reflectrig(&["process", dataset().to_str().unwrap(), "--method", "auto", "--target", "11", "--threshold", "0.002", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && said(&o).contains("--target 11.0: a fraction from 0 to 10"), "{}", said(&o));
    // A huge value is echoed as given, not as its 301 digits.
    let o =
        reflectrig(&["process", dataset().to_str().unwrap(), "--method", "auto", "--target", "1e300", "--threshold", "0.002", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && said(&o).contains("--target 1e300: a fraction"), "{}", said(&o));
    assert!(!out.exists());
}

#[test]
fn study_auto_measures_mba_and_each_target_through_process_in_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("study");
    let o = reflectrig(&["study", "auto", dataset().to_str().unwrap(), "--targets", "0.02,1", "--frames", "8", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    assert!(said(&o).contains("auto:1 against mba"), "{}", said(&o));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("auto.json")).unwrap()).unwrap();
    let pixels = report["pixels"].as_u64().unwrap();
    let lattices = |side: &serde_json::Value| -> u64 {
        let models = side["models"].as_array().unwrap();
        assert_eq!(models.iter().map(|m| m[1].as_u64().unwrap()).sum::<u64>(), pixels, "{side}");
        models.iter().filter(|m| m[0] != "mba").map(|m| m[1].as_u64().unwrap()).sum()
    };
    let (mba, autos) = (&report["mba"], report["auto"].as_array().unwrap());
    assert_eq!((lattices(mba), autos.len()), (0, 2));
    assert!(lattices(&autos[1]) >= lattices(&autos[0]), "a looser target keeps at least as many lattices");
    for side in std::iter::once(mba).chain(autos) {
        for key in ["e_avg", "l2_truth", "h1_truth", "seconds"] {
            assert!(side[key].as_f64().is_some_and(|v| v.is_finite() && v > 0.0), "{key} of {side}");
        }
    }
    for field in ["mba.field", "auto.field", "auto-1.field"] {
        assert!(out.join(field).is_file(), "{field}");
    }
}

#[test]
fn k_coefficients_in_f32_and_the_noise_rule_in_q9_are_kept_and_relit_and_a_bad_noise_factor_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (data, field) = (dataset(), reflectrig::jobs::process::processed_field(dataset()));
    // K coefficients in f32.
    let small = dir.path().join("k64.field");
    let out = reflectrig(&["process", data.to_str().unwrap(), "--basis", "haar", "--coeffs", "64", "--precision", "f32", "--out", small.to_str().unwrap()]);
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("64.0 coefficients per pixel"), "{}", said(&out));
    let out = reflectrig(&["process", data.to_str().unwrap(), "--coeffs", "0", "--out", small.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--coeffs 0: keep from 1 to 16384"), "{}", said(&out));
    // The noise-aware rule, in q9: fewer coefficients than the rule alone, recorded in the
    // header, and relit; a nonsensical S is refused before anything is written.
    let denoised = dir.path().join("denoised.field");
    let out = process(data, &["--denoise", "2", "--precision", "q9"], &denoised);
    assert!(out.status.success(), "{}", said(&out));
    let header = reflectrig::field::file::Reader::open(&denoised).unwrap().header;
    assert_eq!((header.denoise, header.precision), (Some(2.0), reflectrig::field::file::Precision::Q9));
    let plain = reflectrig::field::file::Reader::open(&field).unwrap().header;
    assert_eq!((plain.denoise, &plain.rule, plain.value), (None, &header.rule, header.value), "the capture's own field: the same rule without denoising");
    let coefficients = |f: &std::path::Path| reflectrig::field::file::Reader::open(f).unwrap().read_all().unwrap().average_coefficients();
    assert!(coefficients(&denoised) < 0.8 * coefficients(&field), "{} against {}", coefficients(&denoised), coefficients(&field));
    assert!(std::fs::metadata(&denoised).unwrap().len() * 2 < std::fs::metadata(&field).unwrap().len(), "q9 and denoised: under half the bytes");
    let out = reflectrig(&["relight", denoised.to_str().unwrap(), "--light", "dir:30:45", "--out", dir.path().join("relit-q9").to_str().unwrap()]);
    assert!(out.status.success() && dir.path().join("relit-q9/frame_0000.exr").is_file(), "{}", said(&out));
    for bad in ["0", "-1", "nan", "1e9"] {
        let refused = dir.path().join(format!("bad{bad}.field"));
        let out = process(data, &[&format!("--denoise={bad}")], &refused);
        assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--denoise"), "{bad}: {}", said(&out));
        assert!(!refused.exists());
    }
}

#[test]
fn lobes_are_fitted_at_the_highlights_relit_alike_by_both_paths_drawn_by_inspect_and_merged_from_shards() {
    let dir = tempfile::tempdir().unwrap();
    let (data, field) = (dataset(), reflectrig::jobs::process::processed_field(dataset()));
    // Specular lobes: fitted where the spheres' highlights are, kept in a version-6 field
    // with the camera they are seen from, relit by both paths alike, and sharded runs
    // merge into the same bytes.
    let lobed = dir.path().join("lobes.field");
    let out = process(data, &["--lobes"], &lobed);
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("specular lobes: "), "{}", said(&out));
    let reader = reflectrig::field::file::Reader::open(&lobed).unwrap();
    assert_eq!(reader.version, 6);
    assert!(reader.header.lobes.is_some_and(|m| m.rule == reflectrig::recon::lobe::Rule::DEFAULT));
    let with = reflectrig::field::mapped::open(&lobed).unwrap();
    assert!(!with.lobes.is_empty(), "no lobe on sim-small's spheres: {}", said(&out));
    let (p, lobe) = *with.lobes.iter().find(|(_, l)| l.centre[2] > 0.3).expect("a lobe well above the horizon");
    let (theta, phi) = reflectrig_core::sphere::theta_phi(lobe.centre);
    let light = format!("dir:{}:{}", theta.to_degrees().min(90.0), phi.to_degrees());
    let frame = |field: &std::path::Path, name: &str, exact: bool| {
        let out_dir = dir.path().join(name);
        let mut args = vec!["relight", field.to_str().unwrap(), "--light", &light, "--out", out_dir.to_str().unwrap()];
        if exact {
            args.push("--exact");
        }
        let out = reflectrig(&args);
        assert!(out.status.success(), "{}", said(&out));
        reflectrig_core::image_io::read_exr_rgb(&out_dir.join("frame_0000.exr"), 1 << 24).unwrap().2
    };
    let (cut, exact, plain) = (frame(&lobed, "lobes-cut", false), frame(&lobed, "lobes-exact", true), frame(&field, "plain-at-lobe", true));
    assert!((cut[p][1] - exact[p][1]).abs() <= 0.02 * exact[p][1].abs(), "cut {:?} against exact {:?}", cut[p], exact[p]);
    assert!(exact.iter().flatten().all(|v| v.is_finite()));
    // Under a light at its own centre, the lobe's pixel holds at least the lobe's height.
    assert!(f64::from(exact[p][1]) >= 0.8 * lobe.rgb[1], "{:?} for a lobe {lobe:?} (without lobes: {:?})", exact[p], plain[p]);
    // inspect draws that pixel's lobe over its function, fitted as process fitted it.
    let (x, y) = (p % reader.header.width, p / reader.header.width);
    let drawn = dir.path().join("inspect-lobes");
    let out = reflectrig(&["inspect", data.to_str().unwrap(), "--pixel", &format!("{x},{y}"), "--methods", "mba", "--lobes", "--out", drawn.to_str().unwrap()]);
    let stdout_i = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout_i.contains(&format!("pixel {x},{y}: ")) && stdout_i.contains("a lobe at θ"), "{}", said(&out));
    assert!(drawn.join(format!("x{x}_y{y}_mba.png")).is_file() && drawn.join(format!("x{x}_y{y}_mba+lobes.png")).is_file());
    let magenta = |name: &str| image::open(drawn.join(format!("x{x}_y{y}_{name}.png"))).unwrap().to_rgb8().pixels().filter(|p| p.0 == [255, 0, 255]).count();
    assert!(magenta("mba+lobes") >= 16 && magenta("mba") == 0, "the lobe is not marked");
    let csv = std::fs::read_to_string(drawn.join("lobes.csv")).unwrap();
    let line = csv.lines().find(|l| l.starts_with(&format!("{x},{y},")) && l.split(',').nth(3) == Some("0")).unwrap_or_else(|| panic!("{csv}"));
    let theta_drawn: f64 = line.split(',').nth(4).unwrap().parse().unwrap();
    assert!((theta_drawn - theta.to_degrees()).abs() < 0.01, "inspect's lobe at θ {theta_drawn}°, the field's at {}°", theta.to_degrees());
    let mut parts = parts(dir.path(), 2, &["--lobes"]);
    parts.reverse();
    assert_merges_into(&parts, &dir.path().join("lobes.merged"), &std::fs::read(&lobed).unwrap(), "shards with lobes");
}

/// The lobe study holds R on the grid for one chunk of pixels at a time. Chunks that end in
/// the middle of a 16-pixel tile and of an image row must find what one chunk of every
/// pixel finds, to the bit: every variant's errors, the lobes and the pixels they made
/// worse.
#[test]
fn the_lobe_study_fed_in_chunks_finds_what_it_finds_in_one() {
    use reflectrig::jobs::study::lobes::{lobes, LobesSpec};
    let dir = tempfile::tempdir().unwrap();
    let run = |chunk_pixels: usize| {
        let spec = LobesSpec {
            dataset: dataset().to_path_buf(),
            method: "mba".parse().unwrap(),
            frames: 4,
            width_deg: 11.25,
            chunk_pixels,
            out: dir.path().join(format!("chunks-of-{chunk_pixels}")),
        };
        lobes(&spec).unwrap()
    };
    let (whole, chunked) = (run(1 << 20), run(101));
    assert_eq!(whole.rows.len(), 5 * 4);
    assert!(whole.rows.iter().any(|r| r.pixels > 4 * 101), "too few pixels for chunks");
    for (a, b) in whole.rows.iter().zip(&chunked.rows) {
        assert_eq!((&a.variant, &a.class, a.pixels), (&b.variant, &b.class, b.pixels));
        let bits = |e: &reflectrig::eval::compression::Errors| [e.l2, e.h1, e.jitter].map(f64::to_bits);
        assert_eq!(bits(&a.errors), bits(&b.errors), "{a:?} in one chunk, {b:?} in chunks of 101");
    }
    assert!(whole.lobes > 0, "sim-small has highlights");
    assert_eq!((whole.lobes, &whole.outcomes, whole.worst_growth.to_bits()), (chunked.lobes, &chunked.outcomes, chunked.worst_growth.to_bits()));
    assert_eq!(whole.worst_pixels, chunked.worst_pixels);
}

#[test]
fn the_lobe_study_measures_every_variant_and_lobes_do_not_worsen_the_specular_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset();
    let study = dir.path().join("lobe-study");
    let out = reflectrig(&["study", "lobes", data.to_str().unwrap(), "--frames", "4", "--out", study.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    let csv = std::fs::read_to_string(study.join("lobes.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 5 * 4, "{csv}");
    let l2 = |variant: &str| -> f64 {
        let line = csv.lines().find(|l| l.starts_with(&format!("{variant},specular,"))).unwrap_or_else(|| panic!("{variant}: {csv}"));
        line.split(',').nth(3).unwrap().parse().unwrap()
    };
    assert!(l2("mba + lobes") <= l2("mba") && l2("mba").is_finite(), "{csv}");
}
