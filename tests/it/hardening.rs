//! Inputs a hostile or careless user (or a failing device) can send: each is refused with
//! a clear error and changes nothing, or handled; none makes the program panic, hang or
//! write where it should not. One test per defect found, named after it.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;

use common::{reflectrig, said, sim_small};
use reflectrig::rig::RigConfig;

/// A config error's text, or a panic if the config was accepted.
fn refused(text: &str) -> String {
    match RigConfig::parse(Path::new("test.toml"), text) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e.to_string(),
    }
}

/// The program ran to an ordinary end: an exit status, not a signal or a panic.
fn no_panic(out: &Output) {
    let text = said(out);
    assert!(out.status.code().is_some(), "killed by a signal: {text}");
    assert!(!text.contains("panicked"), "{text}");
}

/// A finished dry run of a 2 × 4 rig, made once and copied by the tests that edit it.
fn small_dataset() -> &'static Path {
    static DATASET: OnceLock<PathBuf> = OnceLock::new();
    DATASET.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap().keep();
        let config = dir.join("rig.toml");
        std::fs::write(&config, common::sim_small_reduced(2, 4)).unwrap();
        let data = dir.join("dataset");
        let out = reflectrig(&["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()]);
        assert!(out.status.success(), "{}", said(&out));
        data
    })
}

/// A copy of the small dataset in a fresh folder.
fn copy_of_small_dataset() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let to = dir.path().join("dataset");
    std::fs::create_dir_all(to.join("samples")).unwrap();
    let from = small_dataset();
    for name in ["manifest.toml", "journal.jsonl", "classes.png"] {
        std::fs::copy(from.join(name), to.join(name)).unwrap();
    }
    for e in std::fs::read_dir(from.join("samples")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join("samples").join(e.file_name())).unwrap();
    }
    (dir, to)
}

#[test]
fn timings_too_large_or_too_small_for_a_duration_are_refused_not_panicked_on() {
    for (from, to) in [
        ("reply_timeout_s = 2.0", "reply_timeout_s = 1e308"),
        ("move_timeout_s = 30.0", "move_timeout_s = 1e308"),
        ("settle_s = 0.05", "settle_s = 1e308"),
        ("readout_s = 0.05", "readout_s = 1e308"),
        ("reply_timeout_s = 0.5", "reply_timeout_s = 1e20"),
        ("max_rate_deg_per_min = 1800.0", "max_rate_deg_per_min = 1e-300"),
        ("exposures_s = [0.0005, 0.002, 0.008, 0.032]", "exposures_s = [1e-300, 0.002, 0.008, 0.032]"),
        ("time_scale = 0.0", "time_scale = 1e308"),
    ] {
        let text = sim_small();
        assert!(text.contains(from), "sim-small has no `{from}`");
        let e = refused(&text.replacen(from, to, 1));
        assert!(e.contains("expected"), "{to}: {e}");
    }
}

#[test]
fn a_config_that_is_not_a_regular_file_or_too_large_is_refused_without_reading_it_all() {
    let out = reflectrig(&["check-config", "/dev/zero"]);
    no_panic(&out);
    assert_eq!(out.status.code(), Some(2));
    assert!(said(&out).contains("not a regular file"), "{}", said(&out));
    let dir = tempfile::tempdir().unwrap();
    let big = dir.path().join("big.toml");
    std::fs::write(&big, format!("{}\n# {}\n", sim_small(), "x".repeat(2 << 20))).unwrap();
    let out = reflectrig(&["check-config", big.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(said(&out).contains("larger than"), "{}", said(&out));
}

#[test]
fn an_lp_file_that_lists_no_image_or_absurd_counts_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    for (text, want) in [("0\n", "at least one image"), ("18446744073709551615\n", "images"), ("1\na.png 1e308 1e308 1e308\n", "a.png")] {
        let lp = dir.path().join("l.lp");
        std::fs::write(&lp, text).unwrap();
        let out_dir = dir.path().join("out");
        let out = reflectrig(&["import", "--lp", lp.to_str().unwrap(), "--out", out_dir.to_str().unwrap()]);
        no_panic(&out);
        assert_eq!(out.status.code(), Some(1), "{text}: {}", said(&out));
        assert!(said(&out).contains(want), "{text}: {}", said(&out));
    }
    // A direction of huge but finite components is a direction, normalised without overflow.
    let lights = reflectrig::dataset::import::parse_lp(Path::new("l.lp"), "1\na.png 1e308 1e308 1e308\n").unwrap();
    let d = lights[0].direction;
    assert!((d[2] - 3f64.sqrt().recip()).abs() < 1e-12, "{d:?}");
}

/// A field file of `small_dataset`, written once.
fn small_field() -> &'static Path {
    static FIELD: OnceLock<PathBuf> = OnceLock::new();
    FIELD.get_or_init(|| {
        let field = small_dataset().with_file_name("small.field");
        let out = reflectrig(&["process", small_dataset().to_str().unwrap(), "--coeffs", "64", "--out", field.to_str().unwrap()]);
        assert!(out.status.success(), "{}", said(&out));
        field
    })
}

#[test]
fn a_field_file_whose_table_lies_about_sizes_is_refused_before_any_allocation() {
    use reflectrig::field::file::Reader;
    let bytes = std::fs::read(small_field()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Trailing bytes after the last tile.
    let trailing = dir.path().join("trailing.field");
    std::fs::write(&trailing, [bytes.as_slice(), b"junk"].concat()).unwrap();
    let e = Reader::open(&trailing).err().expect("trailing bytes accepted").to_string();
    assert!(e.contains("after its last tile"), "{e}");
    // A directory given as a field file.
    let e = Reader::open(dir.path()).err().expect("a directory read as a field").to_string();
    assert!(e.contains("not a regular file"), "{e}");
}

#[test]
fn a_daemon_socket_path_that_holds_a_file_or_a_dangling_link_is_refused_and_left_alone() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("keep.txt");
    std::fs::write(&file, "precious").unwrap();
    let e = reflectrig::daemon::bind(&file).expect_err("bound over a regular file").to_string();
    assert!(e.contains("not a socket"), "{e}");
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "precious");
    let link = dir.path().join("dangling.sock");
    std::os::unix::fs::symlink(dir.path().join("nowhere"), &link).unwrap();
    let e = reflectrig::daemon::bind(&link).expect_err("bound over a dangling link").to_string();
    assert!(e.contains("symbolic link"), "{e}");
}

#[test]
fn a_manifest_whose_sample_names_leave_samples_is_refused() {
    let (_dir, data) = copy_of_small_dataset();
    let manifest = data.join("manifest.toml");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, text.replacen("file = \"samples/0000.exr\"", "file = \"../victim/keep.txt\"", 1)).unwrap();
    for args in
        [vec!["eval", data.to_str().unwrap(), "--subset", "all", "--methods", "linear"], vec!["capture", "--resume", data.to_str().unwrap(), "--dry-run"]]
    {
        let out = reflectrig(&args);
        no_panic(&out);
        assert_ne!(out.status.code(), Some(0), "{args:?}");
        assert!(said(&out).contains("../victim/keep.txt"), "{args:?}: {}", said(&out));
    }
}

#[test]
fn a_manifest_with_directions_that_are_not_unit_vectors_is_refused() {
    for bad in ["[nan, 0.0, 0.0]", "[0.0, 0.0, 0.0]", "[2.0, 0.0, 0.0]"] {
        let (_dir, data) = copy_of_small_dataset();
        let manifest = data.join("manifest.toml");
        let text = std::fs::read_to_string(&manifest).unwrap();
        let at = text.find("direction = [").unwrap();
        let end = at + text[at..].find(']').unwrap() + 1;
        std::fs::write(&manifest, format!("{}direction = {bad}{}", &text[..at], &text[end..])).unwrap();
        let out = reflectrig(&["eval", data.to_str().unwrap(), "--subset", "all", "--methods", "linear"]);
        no_panic(&out);
        assert_eq!(out.status.code(), Some(1), "{bad}: {}", said(&out));
        assert!(said(&out).contains("direction"), "{bad}: {}", said(&out));
    }
}

#[test]
fn no_command_writes_over_its_own_inputs() {
    let (_dir, data) = copy_of_small_dataset();
    let manifest = std::fs::read(data.join("manifest.toml")).unwrap();
    for args in [vec!["process", data.to_str().unwrap(), "--coeffs", "8"], vec!["export", data.to_str().unwrap()]] {
        let target = data.join("manifest.toml");
        let mut args = args.clone();
        args.extend(["--out", target.to_str().unwrap()]);
        let out = reflectrig(&args);
        no_panic(&out);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(said(&out).contains("inside the dataset"), "{args:?}: {}", said(&out));
        assert_eq!(std::fs::read(data.join("manifest.toml")).unwrap(), manifest);
    }
    // Nor eval's chart, inspect's drawings, or a model map over the field it maps.
    let (d, inside) = (data.to_str().unwrap(), data.join("samples"));
    let chart = inside.join("e.png");
    let samples = std::fs::read_dir(&inside).unwrap().count();
    for args in [
        vec!["eval", d, "--methods", "linear", "--chart", chart.to_str().unwrap()],
        vec!["inspect", d, "--pixel", "20,20", "--methods", "linear", "--out", inside.to_str().unwrap()],
    ] {
        let out = reflectrig(&args);
        no_panic(&out);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(said(&out).contains("inside the dataset"), "{args:?}: {}", said(&out));
    }
    assert_eq!(std::fs::read_dir(&inside).unwrap().count(), samples);
    let field = data.with_file_name("small.field");
    let out = reflectrig(&["process", d, "--coeffs", "8", "--out", field.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    let bytes = std::fs::read(&field).unwrap();
    let out = reflectrig(&["inspect", "--model-map", field.to_str().unwrap(), "--out", field.to_str().unwrap()]);
    assert_ne!(out.status.code(), Some(0));
    assert!(said(&out).contains("is the file"), "{}", said(&out));
    assert_eq!(std::fs::read(&field).unwrap(), bytes);
}

#[test]
fn no_command_writes_into_another_datasets_folder() {
    let (dir, data) = copy_of_small_dataset();
    let (_other, victim) = copy_of_small_dataset();
    let before = common::files_under(&victim);
    let field = dir.path().join("small.field");
    let out = reflectrig(&["process", data.to_str().unwrap(), "--coeffs", "8", "--out", field.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    let (d, f) = (data.to_str().unwrap(), field.to_str().unwrap());
    let into = |name: &str| victim.join(name).to_str().unwrap().to_string();
    let (v, frames, x_field, chart, lp) = (into(""), into("samples/relit"), into("x.field"), into("e.png"), into("lp"));
    for args in [
        vec!["relight", f, "--light", "dir:30:0", "--out", &v],
        vec!["relight", f, "--light", "dir:30:0", "--out", &frames],
        vec!["process", d, "--coeffs", "8", "--out", &x_field],
        vec!["eval", d, "--methods", "linear", "--subset", "all", "--chart", &chart],
        vec!["export", d, "--format", "lp", "--out", &lp],
        vec!["field", "merge", f, "--out", &x_field],
    ] {
        let out = reflectrig(&args);
        no_panic(&out);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", said(&out));
        assert!(said(&out).contains(&format!("is inside the dataset {}", victim.display())), "{args:?}: {}", said(&out));
    }
    assert_eq!(common::files_under(&victim), before, "the other dataset's folder is as it was");
}

#[test]
fn fields_and_exports_are_made_with_the_users_umask_not_owner_only() {
    use std::os::unix::fs::PermissionsExt;
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let umask = status.lines().find_map(|l| l.strip_prefix("Umask:")).map(|m| u32::from_str_radix(m.trim(), 8).unwrap()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Export's PTM needs more directions than the small dataset's 8.
    let (d, sim_small) = (small_dataset(), common::sim_small_dataset());
    let (field, ptm) = (dir.path().join("small.field"), dir.path().join("sim-small.ptm"));
    for args in [
        vec!["process", d.to_str().unwrap(), "--coeffs", "8", "--out", field.to_str().unwrap()],
        vec!["export", sim_small.to_str().unwrap(), "--out", ptm.to_str().unwrap()],
    ] {
        let out = reflectrig(&args);
        assert!(out.status.success(), "{args:?}: {}", said(&out));
    }
    for made in [&field, &ptm] {
        let mode = std::fs::metadata(made).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o666 & !umask, "{}: {mode:o} under umask {umask:o}", made.display());
    }
}

#[test]
fn import_refuses_the_root_non_empty_folders_and_folders_inside_a_dataset_with_exit_status_2() {
    let dir = tempfile::tempdir().unwrap();
    let lp = dir.path().join("l.lp");
    std::fs::write(&lp, "1\na.png 0 0 1\n").unwrap();
    let busy = dir.path().join("busy");
    std::fs::create_dir_all(&busy).unwrap();
    std::fs::write(busy.join("notes.txt"), "mine").unwrap();
    let inside = small_dataset().join("samples").join("sub");
    for out in [PathBuf::from("/"), busy.clone(), inside.clone()] {
        let o = reflectrig(&["import", "--lp", lp.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        no_panic(&o);
        assert_eq!(o.status.code(), Some(2), "{}", out.display());
        let text = said(&o);
        assert!(text.contains("not empty") || text.contains("inside the dataset"), "{}: {text}", out.display());
    }
    assert!(!inside.exists());
    assert_eq!(std::fs::read_dir(&busy).unwrap().count(), 1);
}

#[test]
fn a_second_writer_of_one_dataset_is_refused_naming_the_first() {
    let (_dir, data) = copy_of_small_dataset();
    let lock = reflectrig::dataset::lock(&data).unwrap();
    let out = reflectrig(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"]);
    no_panic(&out);
    // Not bad input: the same request succeeds once the other writer is done.
    assert_eq!(out.status.code(), Some(1));
    assert!(said(&out).contains(&format!("process {}", std::process::id())), "{}", said(&out));
    drop(lock);
    let out = reflectrig(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"]);
    assert!(out.status.success(), "{}", said(&out));
}

#[test]
fn a_journal_with_garbage_or_a_sample_outside_the_plan_is_refused() {
    for (line, want) in [("{not json}\n", "line"), ("{\"index\":99999,\"file\":\"samples/99999.exr\",\"size\":1,\"sha256\":\"\",\"exposures_s\":[],\"clipped_pixels\":0,\"started\":0,\"finished\":0,\"retries\":0,\"warnings\":[]}\n", "99999")] {
        let (_dir, data) = copy_of_small_dataset();
        let journal = data.join("journal.jsonl");
        let text = std::fs::read_to_string(&journal).unwrap();
        let mut lines: Vec<&str> = text.lines().collect();
        lines.insert(2, line.trim_end());
        std::fs::write(&journal, lines.join("\n") + "\n").unwrap();
        let out = reflectrig(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"]);
        no_panic(&out);
        assert_ne!(out.status.code(), Some(0), "{line}");
        assert!(said(&out).contains(want), "{line}: {}", said(&out));
    }
}

#[test]
fn a_resume_checks_every_samples_header_and_retakes_a_damaged_one() {
    let (_dir, data) = copy_of_small_dataset();
    let sample = data.join("samples/0003.exr");
    let mut bytes = std::fs::read(&sample).unwrap();
    let good = bytes.clone();
    // Same size, damaged header.
    bytes[..16].fill(0);
    std::fs::write(&sample, &bytes).unwrap();
    let out = reflectrig(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"]);
    assert!(out.status.success(), "{}", said(&out));
    assert_eq!(std::fs::read(&sample).unwrap(), good, "the damaged sample was not taken again");
}

#[test]
fn a_deleted_samples_folder_is_made_again_on_resume() {
    let (_dir, data) = copy_of_small_dataset();
    std::fs::remove_dir_all(data.join("samples")).unwrap();
    let out = reflectrig(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"]);
    assert!(out.status.success(), "{}", said(&out));
    assert_eq!(std::fs::read_dir(data.join("samples")).unwrap().count(), 8);
}

#[test]
fn exports_and_studies_refuse_what_they_cannot_measure() {
    let (_dir, data) = copy_of_small_dataset();
    let study = data.with_file_name("study");
    for (args, want) in [
        (vec!["study", "compression", data.to_str().unwrap(), "--frames", "0", "--out", study.to_str().unwrap()], "--frames"),
        (vec!["study", "compression", data.to_str().unwrap(), "--width", "0", "--out", study.to_str().unwrap()], "--width"),
        (vec!["study", "compression", data.to_str().unwrap(), "--width", "nan", "--out", study.to_str().unwrap()], "--width"),
        // Too few samples left by the subset: said as the subset's doing.
        (vec!["eval", data.to_str().unwrap(), "--methods", "linear", "--subset", "every:1000"], "--subset leaves 1 of the 8 samples"),
    ] {
        let out = reflectrig(&args);
        no_panic(&out);
        assert_ne!(out.status.code(), Some(0), "{args:?}");
        assert!(said(&out).contains(want), "{args:?}: {}", said(&out));
    }
    assert!(!study.exists());
    // A dataset of one sample cannot hold a six-term PTM.
    let dir = tempfile::tempdir().unwrap();
    let img = dir.path().join("a.png");
    image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_pixel(4, 3, image::Rgb([1000, 2000, 3000])).save(&img).unwrap();
    std::fs::write(dir.path().join("l.lp"), "1\na.png 0 0 1\n").unwrap();
    let one = dir.path().join("one");
    let out = reflectrig(&["import", "--lp", dir.path().join("l.lp").to_str().unwrap(), "--out", one.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    let ptm = dir.path().join("one.ptm");
    let out = reflectrig(&["export", one.to_str().unwrap(), "--out", ptm.to_str().unwrap()]);
    assert_ne!(out.status.code(), Some(0));
    assert!(said(&out).contains("at least 6 lights in front of the camera"), "{}", said(&out));
    assert!(!ptm.exists());
}

#[test]
fn an_error_and_its_cause_are_each_said_once() {
    let out = reflectrig(&["relight", "/no/such.field", "--light", "dir:0:0", "--out", "/tmp/unused-frames"]);
    let text = said(&out);
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(text.matches("No such file or directory").count(), 1, "{text}");
}

#[test]
fn a_relit_animation_writes_each_frame_as_it_is_made() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    let mut child = std::process::Command::new(common::reflectrig_bin())
        .args(["relight", small_field().to_str().unwrap(), "--light", "sliver-anim:100000:1", "--out", frames.to_str().unwrap()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !frames.join("frame_0001.png").exists() {
        assert!(child.try_wait().unwrap().is_none(), "relight ended before writing a frame");
        assert!(t0.elapsed() < std::time::Duration::from_secs(60), "no frame written within a minute");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    let _ = child.wait();
}

/// A map near f32's largest value relit to a frame of infinities and NaN (a black PNG),
/// with exit status 0.
#[test]
fn a_lighting_too_bright_for_f32_is_refused_and_writes_no_frame() {
    let dir = tempfile::tempdir().unwrap();
    let (bright, dim) = (dir.path().join("blinding.exr"), dir.path().join("bright.exr"));
    reflectrig_core::image_io::write_exr(&bright, 64, 32, &vec![[3e38; 3]; 64 * 32]).unwrap();
    reflectrig_core::image_io::write_exr(&dim, 64, 32, &vec![[1e30; 3]; 64 * 32]).unwrap();
    let field = small_field().to_str().unwrap();
    let out = dir.path().join("frames");
    let light = format!("env:{}", bright.display());
    let o = reflectrig(&["relight", field, "--light", &light, "--out", out.to_str().unwrap()]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(2), "{}", said(&o));
    assert!(said(&o).contains("frame 0: pixel") && said(&o).contains("too bright for this field"), "{}", said(&o));
    assert_eq!(std::fs::read_dir(&out).map(|d| d.count()).unwrap_or(0), 0, "a frame was written");
    // A map of 1e30 is still relit, finite.
    let light = format!("env:{}", dim.display());
    let o = reflectrig(&["relight", field, "--light", &light, "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let (_, _, frame) = reflectrig_core::image_io::read_exr_rgb(&out.join("frame_0000.exr"), 1 << 20).unwrap();
    assert!(frame.iter().flatten().all(|v| v.is_finite()) && frame.iter().flatten().any(|&v| v > 1e28));
}

#[test]
fn a_relight_into_an_earlier_relights_frames_is_refused_unless_forced_and_then_leaves_only_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    let field = small_field().to_str().unwrap();
    let relight = |light: &str, force: bool| {
        let mut args = vec!["relight", field, "--light", light, "--out", frames.to_str().unwrap()];
        if force {
            args.push("--force");
        }
        reflectrig(&args)
    };
    let listing = || {
        let mut names: Vec<String> = std::fs::read_dir(&frames).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        names
    };
    let out = relight("sliver-anim:3:20", false);
    assert!(out.status.success(), "{}", said(&out));
    // The lab's own files in the folder are not frames.
    std::fs::write(frames.join("notes.txt"), "turntable video").unwrap();
    std::fs::write(frames.join("frame_0001.txt"), "not a frame").unwrap();
    let before: Vec<Vec<u8>> = listing().iter().map(|n| std::fs::read(frames.join(n)).unwrap()).collect();
    let out = relight("dir:30:0", false);
    assert_eq!(out.status.code(), Some(2), "{}", said(&out));
    assert!(said(&out).contains("holds 3 frames of an earlier relight (frame_0000 to frame_0002)") && said(&out).contains("--force"), "{}", said(&out));
    let after: Vec<Vec<u8>> = listing().iter().map(|n| std::fs::read(frames.join(n)).unwrap()).collect();
    assert_eq!(before, after, "a refused relight changed the folder");
    // And the unfinished frame of a relight that was killed (SIGKILL) an hour ago.
    let killed = frames.join(".frame_0003.png.AbC123.partial");
    std::fs::File::create(&killed).unwrap().set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(3600)).unwrap();
    let out = relight("dir:30:0", true);
    assert!(out.status.success(), "{}", said(&out));
    assert_eq!(listing(), ["frame_0000.exr", "frame_0000.png", "frame_0001.txt", "notes.txt"]);
    assert!(said(&out).contains("an unfinished frame of a relight that was killed"), "{}", said(&out));
}

#[test]
fn an_export_removes_what_a_killed_export_of_the_same_output_left() {
    let dir = tempfile::tempdir().unwrap();
    let an_hour_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
    // A .ptm's temporary file and a web folder's temporary folder, as a SIGKILL leaves them.
    let file = dir.path().join(".x.ptm.AbC123.partial");
    std::fs::write(&file, b"half a ptm").unwrap();
    std::fs::File::open(&file).unwrap().set_modified(an_hour_ago).unwrap();
    let folder = dir.path().join(".web.DeF456.partial");
    std::fs::create_dir(&folder).unwrap();
    std::fs::write(folder.join("plane_0.jpg"), b"half a plane").unwrap();
    std::fs::File::open(&folder).unwrap().set_modified(an_hour_ago).unwrap();
    let data = common::sim_small_dataset();
    let data = data.to_str().unwrap();
    for (format, out) in [("ptm", "x.ptm"), ("web", "web")] {
        let out = dir.path().join(out);
        let o = reflectrig(&["export", data, "--format", format, "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{}", said(&o));
        assert!(said(&o).contains("the unfinished export of a writer that was killed"), "{}", said(&o));
    }
    let mut names: Vec<String> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["web", "x.ptm"]);
}

#[test]
fn an_export_killed_while_it_removes_the_folder_it_replaced_leaves_it_for_the_next_export_to_remove() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let data = common::sim_small_dataset();
    let data = data.to_str().unwrap();
    let out = dir.path().join("web");
    let export = |env: &[(&str, &str)]| common::reflectrig_with(&["export", data, "--format", "web", "--out", out.to_str().unwrap(), "--force"], env);
    let names = || {
        let mut names: Vec<String> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        names
    };
    assert!(export(&[]).status.success());
    // Killed with the new folder in place and the old one not yet removed.
    let o = export(&[("REFLECTRIG_KILL_AT", "replace:1")]);
    assert_eq!(o.status.signal(), Some(9), "{}", said(&o));
    assert!(out.join("info.json").is_file());
    let left = names();
    assert_eq!(left.len(), 2, "{left:?}");
    let aside = dir.path().join(left.iter().find(|n| *n != "web").unwrap());
    assert!(aside.join("info.json").is_file(), "the folder replaced is what stays aside");
    // An export of long ago, as the folder it replaced may be.
    std::fs::File::open(&aside).unwrap().set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(3600)).unwrap();
    let o = export(&[]);
    assert!(o.status.success(), "{}", said(&o));
    assert!(said(&o).contains("the unfinished export of a writer that was killed"), "{}", said(&o));
    assert_eq!(names(), ["web"]);
}

#[test]
fn a_field_whose_header_claims_a_huge_image_with_valid_hashes_is_refused_before_allocating() {
    use sha2::{Digest, Sha256};
    let bytes = std::fs::read(small_field()).unwrap();
    let n = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let json = String::from_utf8(bytes[16..16 + n].to_vec()).unwrap();
    let (w, h) = (json.split("\"width\":").nth(1).unwrap(), json.split("\"height\":").nth(1).unwrap());
    let (w, h) = (w.split(',').next().unwrap(), h.split(',').next().unwrap());
    let tile_pixels = json.split("\"tile_pixels\":").nth(1).unwrap().trim_end_matches('}');
    // 2^20 × 2^20 pixels in tiles of 2^39: as many tiles as the table has entries.
    let huge = json.replacen(&format!("\"width\":{w}"), "\"width\":1048576", 1).replacen(&format!("\"height\":{h}"), "\"height\":1048576", 1).replacen(
        &format!("\"tile_pixels\":{tile_pixels}"),
        "\"tile_pixels\":549755813888",
        1,
    );
    let mut edited = bytes[..12].to_vec();
    edited.extend((huge.len() as u32).to_le_bytes());
    edited.extend(huge.as_bytes());
    let tiles_at = 16 + n;
    let tiles = u32::from_le_bytes(bytes[tiles_at..tiles_at + 4].try_into().unwrap()) as usize;
    let table_end = tiles_at + 4 + tiles * 24;
    edited.extend(&bytes[tiles_at..table_end]);
    let hash = Sha256::digest(&edited);
    edited.extend(hash);
    edited.extend(&bytes[table_end + 32..]);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.field");
    std::fs::write(&path, edited).unwrap();
    match reflectrig::field::file::Reader::open(&path) {
        Ok(mut reader) => panic!("a 2^40-pixel field was opened (reading it: {:?})", reader.read_all().err()),
        Err(e) => assert!(e.to_string().contains("invalid"), "{e}"),
    }
    // A tile whose offset and length wrap past the end of the file, hashes valid.
    let mut wrapped = bytes.clone();
    let entry = tiles_at + 4;
    wrapped[entry + 8..entry + 16].copy_from_slice(&(u64::MAX - 100).to_le_bytes());
    let hash = Sha256::digest(&wrapped[..table_end]);
    wrapped[table_end..table_end + 32].copy_from_slice(&hash);
    let path = dir.path().join("wrapped.field");
    std::fs::write(&path, wrapped).unwrap();
    match reflectrig::field::file::Reader::open(&path) {
        Ok(mut reader) => panic!("a tile past the end was accepted (reading it: {:?})", reader.read_all().err()),
        Err(e) => assert!(e.to_string().contains("truncated"), "{e}"),
    }
}

#[test]
fn a_manifest_edited_after_the_capture_says_so_without_a_debug_dump_or_advice_about_config() {
    let (_dir, data) = copy_of_small_dataset();
    let manifest = data.join("manifest.toml");
    let text = std::fs::read_to_string(&manifest).unwrap();
    // The config the manifest holds (after its own `width`), with its world's width changed.
    let own = text.find("width = 48").unwrap() + 1;
    let at = own + text[own..].find("width = 48").expect("the manifest's config holds the simulator's width");
    std::fs::write(&manifest, format!("{}width = 50{}", &text[..at], &text[at + "width = 48".len()..])).unwrap();
    let out = reflectrig(&["capture", "--resume", data.to_str().unwrap(), "--dry-run"]);
    let text = said(&out);
    assert_ne!(out.status.code(), Some(0), "{text}");
    assert!(text.contains("width: 48") && text.contains("width: 50"), "{text}");
    assert!(!text.contains("SimConfig {"), "{text}");
    assert!(text.contains("manifest.toml was edited") && !text.contains("leave out --config"), "{text}");
}

#[test]
fn relighting_by_the_cut_stays_within_half_a_percent_of_exact_and_a_bad_cut_is_refused() {
    use reflectrig_core::image_io::read_exr_rgb;
    let dir = tempfile::tempdir().unwrap();
    let (cut, exact) = (dir.path().join("cut"), dir.path().join("exact"));
    let field = small_field().to_str().unwrap();
    for (out, extra) in [(&cut, None), (&exact, Some("--exact"))] {
        let mut args = vec!["relight", field, "--light", "sliver-anim:4:11.25", "--out", out.to_str().unwrap()];
        args.extend(extra);
        let o = reflectrig(&args);
        assert!(o.status.success(), "{}", said(&o));
        let says = if extra.is_some() { "exact" } else { "lighting cut" };
        assert!(said(&o).contains(says), "{}", said(&o));
    }
    for f in 0..4 {
        let name = format!("frame_{f:04}.exr");
        let (a, b) = (read_exr_rgb(&cut.join(&name), 1 << 20).unwrap().2, read_exr_rgb(&exact.join(&name), 1 << 20).unwrap().2);
        let num: f64 = a.iter().zip(&b).flat_map(|(x, y)| (0..3).map(move |c| f64::from(x[c] - y[c]).powi(2))).sum();
        let den: f64 = b.iter().flat_map(|y| y.iter().map(|&v| f64::from(v).powi(2))).sum();
        assert!(den > 0.0 && (num / den).sqrt() < 0.005, "frame {f}: {}", (num / den).sqrt());
    }
    let nowhere = dir.path().join("bad");
    for bad in [&["--cut", "1.5"][..], &["--cut", "-0.1"], &["--cut", "0.01", "--exact"]] {
        let mut args = vec!["relight", field, "--light", "dir:0:0", "--out", nowhere.to_str().unwrap()];
        args.extend(bad);
        let o = reflectrig(&args);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", said(&o));
        assert!(!nowhere.exists());
    }
}

/// An output folder where a file is, an output file where a folder is, or a file in a
/// missing folder: each was an OS error's bare text ("File exists (os error 17)", "Is a
/// directory", a temporary file's name), some only after the work was done.
#[test]
fn an_output_of_the_wrong_kind_or_in_a_missing_folder_is_refused_saying_so_with_exit_status_2() {
    let dir = tempfile::tempdir().unwrap();
    let (folder, file) = (dir.path().join("folder"), dir.path().join("file"));
    std::fs::create_dir(&folder).unwrap();
    std::fs::write(&file, "kept").unwrap();
    let missing = dir.path().join("missing").join("out");
    let (data, field) = (small_dataset().to_str().unwrap(), small_field().to_str().unwrap());
    let (folder_s, file_s, missing_s) = (folder.to_str().unwrap(), file.to_str().unwrap(), missing.to_str().unwrap());
    let config = common::sim_small_path();
    let config_s = config.to_str().unwrap();
    let cases: [(Vec<&str>, &str); 12] = [
        (vec!["capture", "--config", config_s, "--dry-run", "--out", file_s], "is a file, not a folder"),
        (vec!["process", data, "--coeffs", "8", "--out", folder_s], "is a folder; this command writes a file"),
        (vec!["process", data, "--coeffs", "8", "--out", missing_s], "does not exist; make it first"),
        (vec!["field", "merge", field, "--out", folder_s], "is a folder; this command writes a file"),
        (vec!["eval", data, "--methods", "linear", "--chart", folder_s], "is a folder"),
        (vec!["export", data, "--format", "ptm", "--out", missing_s], "does not exist"),
        (vec!["inspect", "--model-map", field, "--out", folder_s], "is a folder"),
        (vec!["relight", field, "--light", "dir:0:0", "--out", file_s], "is a file; this command writes a folder there"),
        (vec!["inspect", data, "--pixel", "1,1", "--out", file_s], "is a file"),
        (vec!["study", "compression", data, "--out", file_s], "is a file"),
        (vec!["study", "lobes", data, "--out", file_s], "is a file"),
        (vec!["study", "tradeoff", data, "--out", file_s], "is a file"),
    ];
    for (args, says) in cases {
        let out = reflectrig(&args);
        no_panic(&out);
        assert!(out.status.code() == Some(2) && said(&out).contains(says), "{args:?}: {:?} {}", out.status, said(&out));
    }
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "kept");
    assert_eq!(std::fs::read_dir(&folder).unwrap().count(), 0);
    assert!(!missing.parent().unwrap().exists());
}

/// A negative number given to an option (`--denoise -1`) was taken by clap for an unknown
/// flag `-1`, whose message named no range; it now reaches the option's own check.
#[test]
fn a_negative_number_given_to_an_option_reaches_the_options_own_check_and_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("out");
    let (data, out_s) = (small_dataset().to_str().unwrap(), out_path.to_str().unwrap());
    let cases: [(Vec<&str>, &str); 6] = [
        (vec!["process", data, "--threshold", "-1", "--out", out_s], "--threshold -1.0: a fraction between 0 and 1"),
        (vec!["process", data, "--threshold", "0.01", "--denoise", "-1", "--out", out_s], "--denoise -1.0: give S"),
        (vec!["process", data, "--method", "auto", "--target", "-0.5", "--threshold", "0.01", "--out", out_s], "--target -0.5: a fraction from 0 to 10"),
        (vec!["export", data, "--format", "lp", "--exposure", "-2", "--out", out_s], "--exposure -2.0: give the positive radiance"),
        (vec!["inspect", data, "--pixel", "-1,2", "--out", out_s], "a pixel is X,Y with whole numbers, got `-1,2`"),
        (vec!["study", "compression", data, "--width", "-3", "--out", out_s], "--width -3.0: give the sliver's width in degrees"),
    ];
    for (args, says) in cases {
        let out = reflectrig(&args);
        no_panic(&out);
        let text = said(&out);
        assert!(out.status.code() == Some(2) && text.contains(says) && !text.contains("unexpected argument"), "{args:?}: {:?} {text}", out.status);
    }
    assert!(!out_path.exists());
}

/// `camera.azimuth_deg = 1e300` and a simulator's noise or light jitter of 1e300 passed
/// `check-config`: the azimuth lost its angle in the conversion to radians, the noise read
/// as ambient light and the jitter as dark lights, each only once the capture ran.
#[test]
fn an_azimuth_beyond_two_turns_and_noise_or_jitter_no_rig_has_are_refused_naming_the_range() {
    for (from, to, says) in [
        ("azimuth_deg = 0.0", "azimuth_deg = 1e300", "an azimuth in degrees, from -720 to 720"),
        ("azimuth_deg = 0.0", "azimuth_deg = -721.0", "an azimuth in degrees, from -720 to 720"),
        ("read_noise_dn = 3.0", "read_noise_dn = 1e300", "at most 65535"),
        ("light_jitter_deg = 0.0", "light_jitter_deg = 1e300", "at most 90"),
    ] {
        let text = sim_small();
        assert!(text.contains(from), "sim-small has no `{from}`");
        let e = refused(&text.replacen(from, to, 1));
        assert!(e.contains(says), "{to}: {e}");
    }
    let text = sim_small().replacen("azimuth_deg = 0.0", "azimuth_deg = -720.0", 1);
    assert!(RigConfig::parse(Path::new("test.toml"), &text).is_ok(), "two turns back is an azimuth");
}

/// A new capture whose turntable port was wrong left a manifest and an empty journal, so
/// that the same command, run again once the port was mended, said "already holds a
/// dataset" of a dataset with no sample. A session that fails before its first sample now
/// removes what it made; a folder that was there before stays.
#[test]
fn a_new_capture_that_fails_before_its_first_sample_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let not_a_port = dir.path().join("not-a-port");
    std::fs::write(&not_a_port, "").unwrap();
    let text = common::lightstage();
    let from = "port = \"/dev/serial/by-id/usb-Arduino_Uno-if00\"";
    assert!(text.contains(from), "lightstage.toml has no `{from}`");
    let config = dir.path().join("rig.toml");
    std::fs::write(&config, text.replacen(from, &format!("port = {:?}", not_a_port.to_str().unwrap()), 1)).unwrap();
    let (new_folder, empty_folder) = (dir.path().join("new"), dir.path().join("empty"));
    std::fs::create_dir(&empty_folder).unwrap();
    for out in [&new_folder, &empty_folder] {
        for _ in 0..2 {
            let run = reflectrig(&["capture", "--config", config.to_str().unwrap(), "--out", out.to_str().unwrap()]);
            no_panic(&run);
            let text = said(&run);
            assert!(!run.status.success() && text.contains("turntable") && !text.contains("already holds a dataset"), "{text}");
        }
    }
    assert!(!new_folder.exists(), "the folder the capture made is removed");
    assert_eq!(std::fs::read_dir(&empty_folder).unwrap().count(), 0, "the folder given stays, empty");
}

/// Starts `reflectrig ARGS`, waits until `folder` holds an entry whose name starts with
/// `prefix` (the output's temporary), sends `signal`, and returns how it ended.
fn signalled_while_writing(args: &[&str], folder: &Path, prefix: &str, signal: nix::sys::signal::Signal) -> Output {
    let child = std::process::Command::new(common::reflectrig_bin())
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    let writing = || std::fs::read_dir(folder).unwrap().any(|e| e.unwrap().file_name().to_string_lossy().starts_with(prefix));
    while !writing() {
        assert!(std::time::Instant::now() < deadline, "no temporary {prefix}… appeared in {}", folder.display());
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    // The temporary is registered for removal just after it is made.
    std::thread::sleep(std::time::Duration::from_millis(50));
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), signal).unwrap();
    child.wait_with_output().unwrap()
}

/// `reflectrig relight` of `small_field` under `light` into `out`, with its stdout and
/// stderr piped; the caller closes the one it tests.
fn relight_piped(light: &str, out: &Path) -> std::process::Child {
    std::process::Command::new(common::reflectrig_bin())
        .args(["relight", small_field().to_str().unwrap(), "--light", light, "--out", out.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// A command whose stdout was a closed pipe (`reflectrig … | head`) did its work and then
/// panicked printing its summary: "failed printing to stdout: Broken pipe", exit 101.
#[test]
fn a_command_whose_stdout_is_a_closed_pipe_does_its_work_and_succeeds() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frames");
    let mut child = relight_piped("dir:30:0", &out);
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success() && !said(&o).contains("panicked"), "{}", said(&o));
    assert!(out.join("frame_0000.exr").is_file() && out.join("frame_0000.png").is_file());
}

/// With its stderr a closed pipe (`… 2>&1 | head`, a terminal that hung up), the signal
/// watcher's message panicked its thread, and the command ran on, deaf to every signal.
#[test]
fn a_signal_ends_a_batch_command_whose_stderr_is_gone() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frames");
    let mut child = relight_piped("sliver-anim:100000:5", &out);
    drop(child.stderr.take());
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while !out.join("frame_0000.png").is_file() {
        assert!(std::time::Instant::now() < deadline, "no frame was written");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGTERM).unwrap();
    let mut status = None;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while status.is_none() && std::time::Instant::now() < deadline {
        status = child.try_wait().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let Some(status) = status else {
        let _ = child.kill();
        let _ = child.wait();
        panic!("relight ran on 30 s after SIGTERM");
    };
    assert_eq!((status.code(), status.signal()), (Some(128 + 15), None));
}

#[test]
fn a_signal_ends_process_and_export_at_once_removing_their_unfinished_output() {
    use nix::sys::signal::Signal;
    let dir = tempfile::tempdir().unwrap();
    // Every pixel an object pixel: 19,200 take `process` seconds here, so the signal comes
    // while it writes.
    let data = dir.path().join("synthetic");
    reflectrig::dataset::synthetic::write(&data, 160, 120).unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    let field = out.join("x.field");
    let o =
        signalled_while_writing(&["process", data.to_str().unwrap(), "--coeffs", "64", "--out", field.to_str().unwrap()], &out, ".x.field.", Signal::SIGTERM);
    let text = said(&o);
    assert_eq!(o.status.code(), Some(128 + 15), "{text}");
    assert!(text.contains("SIGTERM: stopped; removed the unfinished") && text.contains(".x.field."), "{text}");
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "{text}");
    // A folder being exported, with its writers still at work when the signal comes.
    let o =
        signalled_while_writing(&["export", data.to_str().unwrap(), "--format", "lp", "--out", out.join("lp").to_str().unwrap()], &out, ".lp.", Signal::SIGINT);
    let text = said(&o);
    assert_eq!(o.status.code(), Some(128 + 2), "{text}");
    assert!(text.contains("SIGINT: stopped; removed the unfinished"), "{text}");
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "{text}");
}
