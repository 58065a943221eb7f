//! Importing another rig's captures (`.lp` + 16-bit PNG) and evaluating them.

use crate::common;

use std::path::Path;
use std::process::Command;

use common::reflectrig;

/// 120 irregular directions (a spiral over the hemisphere) and Lambertian pixels of
/// different normals, as 16-bit PNGs; one light clips pixel (0, 0).
fn write_rti_folder(dir: &Path) {
    write_rti_folder_of(dir, 120, 1)
}

/// [`write_rti_folder`] with `n` directions, of which `clipping` (from the 8th on, round
/// to the first) clip pixel (0, 0).
fn write_rti_folder_of(dir: &Path, n: usize, clipping: usize) {
    let (w, h) = (6u32, 4u32);
    let mut lp = format!("{n}\n");
    for i in 0..n {
        let z = 0.05 + 0.95 * (i as f64 + 0.5) / n as f64;
        let phi = i as f64 * 2.399_963; // golden angle: no lattice
        let r = (1.0 - z * z).sqrt();
        let d = [r * phi.cos(), r * phi.sin(), z];
        let img = image::ImageBuffer::from_fn(w, h, |x, y| {
            let nx = (x as f64 - 2.5) * 0.15;
            let ny = (y as f64 - 1.5) * 0.15;
            let nz = (1.0 - nx * nx - ny * ny).sqrt();
            let v = 0.8 * (nx * d[0] + ny * d[1] + nz * d[2]).max(0.0);
            let v = if (i + n - 7) % n < clipping && x == 0 && y == 0 { 1.0 } else { v };
            image::Rgb([(v * 65535.0) as u16, (v * 0.5 * 65535.0) as u16, (v * 0.25 * 65535.0) as u16])
        });
        let name = format!("img_{i:03}.png");
        img.save(dir.join(&name)).unwrap();
        lp += &format!("{name} {} {} {}\n", d[0], d[1], d[2]);
    }
    std::fs::write(dir.join("lights.lp"), lp).unwrap();
}

/// Imports `dir`'s `lights.lp` (as [`write_rti_folder_of`] writes it) into `dir/dataset`.
fn import_folder(dir: &Path) -> (std::path::PathBuf, std::process::Output) {
    let data = dir.join("dataset");
    let o = reflectrig(&["import", "--lp", dir.join("lights.lp").to_str().unwrap(), "--out", data.to_str().unwrap()]);
    (data, o)
}

#[test]
fn an_lp_folder_imports_and_evaluates_with_the_methods_that_take_irregular_directions() {
    let dir = tempfile::tempdir().unwrap();
    write_rti_folder(dir.path());
    let lp = dir.path().join("lights.lp");
    let out = dir.path().join("dataset");
    let o = reflectrig(&["import", "--lp", lp.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("imported 120 samples"));
    assert_eq!(std::fs::read_dir(out.join("samples")).unwrap().count(), 120);

    let chart = dir.path().join("e.png");
    let o = reflectrig(&[
        "eval",
        out.to_str().unwrap(),
        "--subset",
        "every:3",
        "--methods",
        "linear,mba,sh5",
        "--format",
        "csv",
        "--chart",
        chart.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // No class mask: only `all`. Lambertian pixels: small errors.
    let rows: Vec<&str> = stdout.lines().skip(1).collect();
    assert_eq!(rows.len(), 3, "{stdout}");
    for row in rows {
        let f: Vec<&str> = row.split(',').collect();
        assert_eq!(f[1], "all");
        let e: f64 = f[2].parse().unwrap();
        assert!(e < 0.1, "{row}");
    }

    // The regular subset and wavelet interpolation need the rig's lattice, and say so.
    let o = reflectrig(&["eval", out.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--subset every:4"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = reflectrig(&["eval", out.to_str().unwrap(), "--subset", "all", "--methods", "wavelet53", "--chart", chart.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("regular lattice") && stderr.contains("linear or mba"), "{stderr}");

    // `all` skips the lattice methods on irregular directions, and runs the rest.
    let o = reflectrig(&["eval", out.to_str().unwrap(), "--subset", "every:2", "--format", "csv", "--chart", chart.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && stdout.contains("mba,all") && !stdout.contains("wavelet53"), "{stdout}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("skipping wavelet53"));

    // Importing over a dataset is refused, and changes nothing.
    let o = reflectrig(&["import", "--lp", lp.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("already holds a dataset"));
}

/// A small import was told to evaluate `--subset every:4`, which leaves ptm and hsh9 too
/// few samples, and `--methods all` then refused the whole evaluation for them.
#[test]
fn a_small_import_is_told_a_subset_it_can_evaluate_and_all_skips_the_fits_it_cannot_make() {
    let dir = tempfile::tempdir().unwrap();
    write_rti_folder_of(dir.path(), 20, 1);
    let (out, o) = import_folder(dir.path());
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && stdout.contains("imported 20 samples") && stdout.ends_with("--subset every:2\n"), "{}", common::said(&o));
    let chart = dir.path().join("e.png");
    let eval = |subset: &str, methods: &str| {
        reflectrig(&["eval", out.to_str().unwrap(), "--subset", subset, "--methods", methods, "--format", "csv", "--chart", chart.to_str().unwrap()])
    };
    // The suggested subset runs every method that takes irregular directions.
    let o = eval("every:2", "all");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && stdout.contains("ptm,all") && stdout.contains("hsh9,all"), "{}", common::said(&o));
    // Every 4th leaves 5 samples: `all` skips the fits that need more, and says so.
    let o = eval("every:4", "all");
    let (stdout, said) = (String::from_utf8_lossy(&o.stdout), common::said(&o));
    assert!(o.status.success() && stdout.contains("mba,all") && !stdout.contains("ptm") && !stdout.contains("hsh9"), "{said}");
    assert!(said.contains("skipping ptm") && said.contains("skipping hsh9"), "{said}");
    // Asked for by name, it is refused.
    let o = eval("every:4", "ptm");
    assert!(!o.status.success() && common::said(&o).contains("give a subset with more"), "{}", common::said(&o));
    // The regular subset is refused with the same suggestion.
    let o = reflectrig(&["eval", out.to_str().unwrap(), "--chart", chart.to_str().unwrap()]);
    assert!(!o.status.success() && common::said(&o).contains("use --subset every:2 or --subset all"), "{}", common::said(&o));
}

/// `study tradeoff` of an import with its default captures failed on `regular` (exit 2),
/// and `steps:2` ran on every sample (an import's are all step 0) under the name of half.
#[test]
fn the_tradeoff_study_of_an_import_compares_the_captures_it_has_and_skips_the_rigs_plan() {
    let dir = tempfile::tempdir().unwrap();
    let data = imported_of(dir.path(), 40);
    let study = |out: &str, captures: Option<&str>| {
        let out = dir.path().join(out);
        let mut args = vec!["study", "tradeoff", data.to_str().unwrap(), "--methods", "mba", "--bases", "cdf97", "--rules", "coeffs:64", "--frames", "2"];
        if let Some(c) = captures {
            args.extend(["--captures", c]);
        }
        args.extend(["--out", out.to_str().unwrap()]);
        (reflectrig(&args), out)
    };
    let (o, out) = study("default", None);
    let said = common::said(&o);
    assert!(o.status.success(), "{said}");
    for capture in ["steps:2", "regular"] {
        assert!(said.contains(&format!("skipped {capture}: needs the rig's plan")) && said.contains("an import"), "{said}");
    }
    assert!(said.contains("no capture times: an import records no rig") && !said.contains("rig: missing"), "{said}");
    // No truth: the errors it cannot measure are `-`, not NaN.
    assert!(!String::from_utf8_lossy(&o.stdout).contains("NaN"), "{said}");
    let csv = std::fs::read_to_string(out.join("tradeoff.csv")).unwrap();
    let captures: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(captures, ["all", "every:4"], "{csv}");
    // Asked for by name, a part of the plan is refused.
    for capture in ["steps:2", "regular"] {
        let (o, _) = study(capture, Some(capture));
        assert_eq!(o.status.code(), Some(2), "{capture}: {}", common::said(&o));
        assert!(common::said(&o).contains(&format!("--captures {capture}: needs the rig's plan")), "{}", common::said(&o));
    }
}

/// With no ground truth to score against, `study compression` and `study auto` printed
/// "NaN%" for the relit errors, and `auto` claimed "relit errors against the ground truth".
#[test]
fn the_studies_of_an_import_print_the_errors_they_cannot_measure_as_a_dash() {
    let dir = tempfile::tempdir().unwrap();
    let data = imported_of(dir.path(), 40);
    for study in ["compression", "auto"] {
        let out = dir.path().join(study);
        let o = reflectrig(&["study", study, data.to_str().unwrap(), "--frames", "2", "--out", out.to_str().unwrap()]);
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{study}: {}", common::said(&o));
        assert!(!stdout.contains("NaN") && stdout.contains(" - "), "{study}: {stdout}");
        if study == "auto" {
            assert!(stdout.contains("no ground truth") && !stdout.contains("against the truth"), "{stdout}");
        }
    }
}

/// An import has no rig config: resuming it failed with "rig: missing; add it", or with a
/// page of config differences under --config, and calibrate searched it for a sphere.
#[test]
fn the_jobs_that_need_the_rig_that_captured_a_dataset_refuse_an_import_saying_so() {
    let dir = tempfile::tempdir().unwrap();
    let data = imported_of(dir.path(), 20);
    // The writer's lock holds the last writer's process id: a refusal must not take it.
    let before = common::files_under(&data);
    let (d, config, cal) = (data.to_str().unwrap(), common::sim_small_path(), dir.path().join("cal.toml"));
    for (args, lacks) in [
        (vec!["capture", "--resume", d, "--dry-run"], "no capture of this rig to resume"),
        (vec!["capture", "--resume", d, "--config", config.to_str().unwrap(), "--dry-run"], "no capture of this rig to resume"),
        (vec!["remerge", d], "no RAW files"),
        (vec!["calibrate", d, "--out", cal.to_str().unwrap()], "this rig's lights"),
        (vec!["lights-off", d], "no brace to switch off"),
    ] {
        let o = reflectrig(&args);
        let said = common::said(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {said}");
        assert!(said.contains("was made by `reflectrig import`") && said.contains(lacks), "{args:?}: {said}");
    }
    // The daemon refuses the resume at once, rather than start a session that fails.
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let socket = dir.path().join("d.sock");
        let (stop, server) = crate::daemon::serve_until_stopped(reflectrig::daemon::bind(&socket).unwrap());
        let (code, body) =
            reflectrig::daemon::client::request(&socket, "POST", "/sessions", Some(serde_json::json!({"resume": data, "dry_run": true}))).await.unwrap();
        assert_eq!(code, 400, "{body}");
        assert!(body["error"].as_str().unwrap().contains("no capture of this rig to resume"), "{body}");
        let (code, _) = reflectrig::daemon::client::request(&socket, "GET", "/sessions/current", None).await.unwrap();
        assert_eq!(code, 404, "no session was started");
        let _ = stop.send(());
        server.await.unwrap().unwrap();
    });
    assert_eq!(common::files_under(&data), before, "the import is as it was");
    assert!(!cal.exists());
}

/// `inspect` of an import with its default `--methods all` failed on the first lattice
/// method ("wavelet53 needs the rig's regular lattice of directions").
#[test]
fn inspect_of_an_import_draws_every_method_the_directions_take_and_skips_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    write_rti_folder(dir.path());
    let (data, o) = import_folder(dir.path());
    assert!(o.status.success(), "{}", common::said(&o));
    let out = dir.path().join("inspect");
    let o = reflectrig(&["inspect", data.to_str().unwrap(), "--pixel", "2,1", "--out", out.to_str().unwrap()]);
    let said = common::said(&o);
    assert!(o.status.success() && said.contains("skipping wavelet53") && said.contains("skipping wavelet97"), "{said}");
    let mut drawn: Vec<String> = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    drawn.sort();
    let want = [
        "contact-sheet",
        "x2_y1_hsh4",
        "x2_y1_hsh9",
        "x2_y1_idw",
        "x2_y1_linear",
        "x2_y1_mba",
        "x2_y1_ptm",
        "x2_y1_sh15",
        "x2_y1_sh25",
        "x2_y1_sh5",
        "x2_y1_zoh",
    ];
    assert_eq!(drawn, want.map(|n| format!("{n}.png")), "{said}");
    // Asked for by name, a lattice method is refused.
    let o = reflectrig(&["inspect", data.to_str().unwrap(), "--pixel", "2,1", "--methods", "mba,wavelet53", "--out", dir.path().join("i2").to_str().unwrap()]);
    assert!(!o.status.success() && common::said(&o).contains("wavelet53 needs the rig's regular lattice"), "{}", common::said(&o));
}

/// A pixel clipped under all but 4 of 20 lights failed the whole export ("pixel 0: 4
/// valid samples in front of the camera for 9 terms").
#[test]
fn an_export_fits_a_pixel_clipped_under_most_lights_through_the_samples_it_has_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    write_rti_folder_of(dir.path(), 20, 16);
    let (data, o) = import_folder(dir.path());
    assert!(o.status.success(), "{}", common::said(&o));
    for (format, out) in [("rti", "x.rti"), ("ptm", "x.ptm"), ("web", "web")] {
        let out = dir.path().join(out);
        let o = reflectrig(&["export", data.to_str().unwrap(), "--format", format, "--out", out.to_str().unwrap()]);
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success() && out.exists(), "{format}: {}", common::said(&o));
        assert!(stdout.contains("note: 1 object pixel (the first: 0, 0) has fewer valid samples than the fit's terms"), "{format}: {stdout}");
    }
}

#[test]
fn an_8_bit_image_is_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    image::RgbImage::new(4, 4).save(dir.path().join("a.png")).unwrap();
    std::fs::write(dir.path().join("l.lp"), "1\na.png 0 0 1\n").unwrap();
    let out = dir.path().join("dataset");
    let o = reflectrig(&["import", "--lp", dir.path().join("l.lp").to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("16-bit"), "{stderr}");
    assert!(!out.exists());
}

/// The RTI folder of [`write_rti_folder`] imported into `dir/dataset`.
fn imported(dir: &Path) -> std::path::PathBuf {
    imported_of(dir, 120)
}

/// The RTI folder of [`write_rti_folder_of`] with `n` directions (one clipping pixel (0, 0))
/// imported into `dir/dataset`.
fn imported_of(dir: &Path, n: usize) -> std::path::PathBuf {
    write_rti_folder_of(dir, n, 1);
    let (data, o) = import_folder(dir);
    assert!(o.status.success(), "{}", common::said(&o));
    data
}

/// A sample file that holds infinities or NaNs (an image so written, or a gain f32 could
/// not hold) is read with those values dropped, and the log says so naming the file.
#[test]
fn non_finite_samples_are_dropped_and_said_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let data = imported(dir.path());
    let eval = |data: &Path| reflectrig(&["eval", data.to_str().unwrap(), "--subset", "all", "--methods", "mba", "--format", "csv"]);
    let clean = eval(&data);
    assert!(clean.status.success() && !String::from_utf8_lossy(&clean.stderr).contains("NaN"), "{}", common::said(&clean));
    let (w, h) = (6, 4);
    let mut pixels = vec![[0.25f32; 3]; w * h];
    pixels[3] = [f32::INFINITY, 0.1, 0.1];
    pixels[9] = [f32::NAN; 3];
    let damaged = data.join("samples").join("0005.exr");
    reflectrig_core::image_io::write_exr(&damaged, w, h, &pixels).unwrap();
    let o = eval(&data);
    let said = common::said(&o);
    assert!(o.status.success(), "{said}");
    assert!(said.contains("1 of 120 sample files hold infinite or NaN values") && said.contains(damaged.to_str().unwrap()), "{said}");
    assert_eq!(said.matches("infinite or NaN").count(), 1, "said once: {said}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(!stdout.to_lowercase().contains("nan") && !stdout.contains("inf"), "no NaN escapes: {stdout}");
}

/// EXR images may hold infinities and NaNs: the import says how many images do, naming
/// the first, and imports them (processing drops those values, as clipped ones).
#[test]
fn an_import_of_images_with_non_finite_values_says_so_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let mut lp = String::from("4\n");
    for (i, d) in [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [-0.6, 0.0, 0.8]].iter().enumerate() {
        let mut pixels = vec![[0.5f32; 3]; 6];
        if i >= 2 {
            pixels[i] = [f32::NAN, f32::INFINITY, 0.5];
        }
        reflectrig_core::image_io::write_exr(&dir.path().join(format!("{i}.exr")), 3, 2, &pixels).unwrap();
        lp += &format!("{i}.exr {} {} {}\n", d[0], d[1], d[2]);
    }
    std::fs::write(dir.path().join("l.lp"), lp).unwrap();
    let out = dir.path().join("dataset");
    let o = reflectrig(&["import", "--lp", dir.path().join("l.lp").to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let said = common::said(&o);
    assert!(o.status.success(), "{said}");
    assert!(said.contains("2 of 4 images hold infinite or NaN values") && said.contains(&format!("{}", dir.path().join("2.exr").display())), "{said}");
}

#[test]
fn bands_split_tiles_by_the_memory_budget_and_read_the_same_samples_as_the_whole() {
    use reflectrig::dataset::read::{Bands, BAND_BYTES_PER_SAMPLE};
    let dir = tempfile::tempdir().unwrap();
    let out = imported(dir.path());
    let captured = reflectrig::dataset::read::Captured::open(&out).unwrap();
    let samples = captured.manifest.sample.len();
    // 24 pixels in tiles of 8; the middle tile is background (no object pixels).
    let object: Vec<usize> = (0..8).chain(16..24).collect();
    let whole = captured.stack(&object).unwrap();
    // A budget of one full tile's samples: the empty tile joins the first band.
    let bands = Bands::new(&object, 24, 8, 0..3, samples, 8 * samples * BAND_BYTES_PER_SAMPLE);
    assert_eq!(bands.bands, vec![0..2, 2..3]);
    assert_eq!(bands.band_pixels(0), &object[..8]);
    assert!(bands.tile_pixels(1).is_empty());
    assert_eq!(bands.in_band(0, 1), 8..8);
    let empty = captured.stack(bands.tile_pixels(1)).unwrap();
    assert_eq!((empty.pixels, empty.values.len(), empty.valid.len()), (0, 0, 0));
    let last = captured.stack(bands.band_pixels(1)).unwrap();
    assert_eq!(last.pixels, 8);
    for s in 0..samples {
        assert_eq!(last.values[s * 24..(s + 1) * 24], whole.values[(s * 16 + 8) * 3..(s * 16 + 16) * 3], "sample {s}");
    }
    // A budget of everything: one band.
    assert_eq!(Bands::new(&object, 24, 8, 0..3, samples, usize::MAX).bands, vec![0..3]);
    assert_eq!(Bands::new(&object, 24, 8, 1..3, samples, usize::MAX).in_band(0, 2), 0..8);
}

#[test]
fn a_ptm_export_reads_back_as_its_fit_with_rows_bottom_to_top() {
    use reflectrig::export::ptm;
    let dir = tempfile::tempdir().unwrap();
    let dataset = imported(dir.path());
    let file = dir.path().join("object.ptm");
    let o = reflectrig(&["export", dataset.to_str().unwrap(), "--exposure", "0.8", "--out", file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("6 × 4 pixels"));

    let bytes = std::fs::read(&file).unwrap();
    assert!(bytes.starts_with(b"PTM_1.2\nPTM_FORMAT_RGB\n6 4\n"));
    let read = ptm::decode(&bytes).unwrap();
    let captured = reflectrig::dataset::read::Captured::open(&dataset).unwrap();
    let fitted = ptm::fit(&captured, 0.8).unwrap();
    // Dequantised coefficients are the fit's to within half a step of each coefficient's scale.
    let header_lines: Vec<&[u8]> = bytes.splitn(6, |&b| b == b'\n').collect();
    let scales: Vec<f32> = String::from_utf8_lossy(header_lines[3]).split_whitespace().map(|s| s.parse().unwrap()).collect();
    for (i, (a, b)) in read.coefficients.iter().zip(&fitted.coefficients).enumerate() {
        assert!((a - b).abs() <= 0.5001 * scales[i % 6], "coefficient {i}: {a} vs {b}");
    }
    // The file's first pixel is the bottom-left one (x 0, y 3): its constant term, the
    // value lit from straight above, is that pixel's.
    let bottom_left = 3 * 6;
    let up = [0.0, 0.0, 1.0];
    let biases: Vec<f32> = String::from_utf8_lossy(header_lines[4]).split_whitespace().map(|s| s.parse().unwrap()).collect();
    let raw = &bytes[bytes.len() - 3 * 24 * 6..][..6];
    let constant = f64::from(scales[5] * (f32::from(raw[5]) - biases[5]));
    assert!((constant - fitted.evaluate(bottom_left, 0, up)).abs() <= f64::from(scales[5]), "{constant}");
    // That Lambertian pixel (normal (-0.375, 0.225, nz), albedo 0.8, white at 0.8) lit from
    // above, in display units: the biquadratic, fitted over the whole hemisphere to a
    // clipped cosine, comes within its known limits (the paper's E_avg for PTM is 30 %).
    let nz = (1.0f32 - 0.375 * 0.375 - 0.225 * 0.225).sqrt();
    let expected = 255.0 * f64::from(reflectrig_core::image_io::srgb_encode(nz));
    let got = fitted.evaluate(bottom_left, 0, up);
    assert!((got - expected).abs() < 0.15 * 255.0, "{got} vs {expected}");
}

#[test]
fn an_export_to_a_bare_file_name_lands_in_the_working_folder() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = imported(dir.path());
    let o = Command::new(common::reflectrig_bin()).args(["export", dataset.to_str().unwrap(), "--out", "bare.ptm"]).current_dir(dir.path()).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(dir.path().join("bare.ptm").is_file());
}
