//! RAW frames end to end: captures of the served simulated world through
//! `reflectrig-sim gphoto2` downloading DNG files (Bayer mosaics with their levels,
//! colour matrix and EXIF), against dry runs of the same world; the EXIF and ISO checks;
//! and `remerge` of the kept RAW files.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use reflectrig::capture::demosaic::Demosaic;
use reflectrig::dataset::read::{read_sample, Captured};
use reflectrig_sim::config::SimConfig;

/// A capture of `world` (a rig config's text, `[simulator]` and all) through the gphoto2
/// backend downloading RAW files, with `camera` and `capture` added to those sections.
fn raw_capture(dir: &Path, world: &str, camera: &str, capture: &str) -> (PathBuf, Output) {
    let served = common::ServedWorld::start(dir, world);
    let rig = served.rig_config(world, camera).replace("bracketing = \"full\"", &format!("bracketing = \"full\"\n{capture}"));
    // The brace's settle time is real time for a real rig: none here.
    let rig = rig.replace("settle_s = 0.05", "settle_s = 0.0");
    let config = dir.join("rig.toml");
    std::fs::write(&config, rig).unwrap();
    let out_dir = dir.join("real");
    let out = Command::new(common::reflectrig_bin())
        .args(["capture", "--config", config.to_str().unwrap(), "--out", out_dir.to_str().unwrap()])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    (out_dir, out)
}

/// A dry run of `world`.
fn dry_run(dir: &Path, world: &str) -> PathBuf {
    let config = dir.join("dry.toml");
    std::fs::write(&config, world).unwrap();
    let out_dir = dir.join("dry");
    let out = common::reflectrig(&["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", out_dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", common::said(&out));
    out_dir
}

/// A world without its `[processing]` hand-off (the tests run what they need).
fn world(steps: u32, lights: u32) -> String {
    let text = common::sim_small_reduced(steps, lights);
    let (start, end) = (text.find("[processing]").unwrap(), text.find("[simulator]").unwrap());
    format!("{}{}", &text[..start], &text[end..])
}

/// Relative L2 difference of `a` from `b` over `pixels` (RGB).
fn relative_l2(a: &[f32], b: &[f32], pixels: &[usize]) -> f64 {
    let (mut diff, mut norm) = (0.0, 0.0);
    for &p in pixels {
        for c in 0..3 {
            let (x, y) = (f64::from(a[3 * p + c]), f64::from(b[3 * p + c]));
            diff += (x - y).powi(2);
            norm += y.powi(2);
        }
    }
    (diff / norm).sqrt()
}

/// The demosaic's own error on the noise-free scene of each sample of `dataset`: the
/// simulator's exact radiance, mosaicked through its camera's filters, demosaiced and
/// brought back with the inverse filters, against that radiance, over `pixels`.
fn demosaic_error(dataset: &Captured, world: &str, demosaic: Demosaic, pixels: &[usize]) -> Vec<f64> {
    let sim = SimConfig::parse(world).unwrap().unwrap();
    let optics = reflectrig_sim::optics::Optics::new(&sim);
    let (w, h) = (dataset.width, dataset.height);
    let m = reflectrig_sim::sensor::CAMERA_FROM_RGB;
    let inverse = reflectrig_core::colour::inverse(&reflectrig_core::colour::from_rows(&m)).unwrap();
    let cfa = reflectrig_sim::sensor::CFA;
    dataset
        .manifest
        .sample
        .iter()
        .map(|s| {
            let mut levels = vec![0u8; sim.lights as usize];
            levels[s.light as usize] = 255;
            let truth = optics.radiance(s.table_deg, &levels);
            let mosaic: Vec<f32> = (0..w * h).map(|p| reflectrig_sim::sensor::filtered(truth[p].map(f64::from), p / w, p % w) as f32).collect();
            let camera = demosaic.run(&mosaic, w, h, cfa);
            let mut rgb = vec![0f32; w * h * 3];
            for p in 0..w * h {
                for c in 0..3 {
                    rgb[3 * p + c] = (0..3).map(|k| inverse[(c, k)] * f64::from(camera[3 * p + k])).sum::<f64>() as f32;
                }
            }
            let flat: Vec<f32> = truth.iter().flatten().copied().collect();
            relative_l2(&rgb, &flat, pixels)
        })
        .collect()
}

/// `world` with its sensor's noise off: read noise 0, shot noise negligible.
fn noise_free(world: &str) -> String {
    world.replace("read_noise_dn = 3.0", "read_noise_dn = 0.0").replace("electrons_per_dn = 0.5", "electrons_per_dn = 1e9")
}

#[test]
fn without_noise_a_capture_of_dng_files_differs_from_a_dry_run_only_by_the_demosaics_own_error() {
    // Levels, pattern, merge and colour matrix are exact: what is left is the demosaic's.
    let dir = tempfile::tempdir().unwrap();
    let world = noise_free(&world(2, 4));
    let (real, out) = raw_capture(dir.path(), &world, "", "");
    assert!(out.status.success(), "{}", common::said(&out));
    let dry = dry_run(dir.path(), &world);
    let captured = Captured::open(&dry).unwrap();
    let pixels = captured.object_pixels();
    let own = demosaic_error(&captured, &world, Demosaic::Malvar, &pixels);
    for (s, own) in captured.manifest.sample.iter().zip(&own) {
        let a = read_sample(&real.join(&s.file)).unwrap();
        let b = read_sample(&dry.join(&s.file)).unwrap();
        let d = relative_l2(&a.rgb, &b.rgb, &pixels);
        eprintln!("sample {}: {:.3} % from the dry run; the demosaic's own error {:.3} %", s.index, 100.0 * d, 100.0 * own);
        assert!(d < 1.01 * own + 0.002, "sample {}: {:.3} % from the dry run, over the demosaic's own {:.3} %", s.index, 100.0 * d, 100.0 * own);
    }
}

#[test]
fn a_capture_of_dng_files_orders_the_methods_as_a_dry_run_does() {
    let dir = tempfile::tempdir().unwrap();
    let world = world(32, 40);
    let (real, out) = raw_capture(dir.path(), &world, "", "");
    assert!(out.status.success(), "{}", common::said(&out));
    let dry = dry_run(dir.path(), &world);
    // The world is the same: its class mask tells the object's pixels for both.
    std::fs::copy(dry.join("classes.png"), real.join("classes.png")).unwrap();

    // eval on both: every pair of methods more than 2 % (relative) apart keeps its order.
    let methods = "zoh,linear,idw,ptm,sh5,wavelet53,wavelet97,mba";
    let e_avg = |dataset: &Path| -> Vec<(String, f64)> {
        let out = common::reflectrig(&[
            "eval",
            dataset.to_str().unwrap(),
            "--methods",
            methods,
            "--format",
            "csv",
            "--chart",
            dir.path().join("chart.png").to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", common::said(&out));
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        // method,class,e_avg,pixels,seconds
        text.lines().skip(1).map(|l| l.split(',').collect::<Vec<_>>()).filter(|f| f[1] == "all").map(|f| (f[0].to_string(), f[2].parse().unwrap())).collect()
    };
    let (raw_e, dry_e) = (e_avg(&real), e_avg(&dry));
    for (i, (m, a)) in dry_e.iter().enumerate() {
        for (n, b) in &dry_e[i + 1..] {
            if (a - b).abs() > 0.02 * a.max(*b) {
                let (ra, rb) = (raw_e.iter().find(|(x, _)| x == m).unwrap().1, raw_e.iter().find(|(x, _)| x == n).unwrap().1);
                assert_eq!(a < b, ra < rb, "{m} {a} vs {n} {b} on the dry run, {ra} vs {rb} on RAW");
            }
        }
    }
}

#[test]
fn a_frame_whose_exif_exposure_is_not_the_requested_one_is_retaken() {
    let dir = tempfile::tempdir().unwrap();
    let world = world(2, 4) + "\n[simulator.faults]\nexif_exposure_wrong_at_capture = [10]\n";
    let (real, out) = raw_capture(dir.path(), &world, "", "");
    let log = common::said(&out);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("camera took 0.016 s when 0.008 s was asked for"), "{log}");
    // The retake is the same frame: the samples are a clean capture's.
    let clean = tempfile::tempdir().unwrap();
    let (clean_real, out) = raw_capture(clean.path(), &self::world(2, 4), "", "");
    assert!(out.status.success());
    for n in 0..8 {
        let name = format!("samples/{n:04}.exr");
        assert_eq!(std::fs::read(real.join(&name)).unwrap(), std::fs::read(clean_real.join(&name)).unwrap(), "{name}");
    }
}

#[test]
fn a_bracket_with_a_changed_iso_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let world = world(2, 4) + "\n[simulator.faults]\niso_changed_at_capture = [12]\n";
    let (_, out) = raw_capture(dir.path(), &world, "", "");
    let log = common::said(&out);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("the camera's ISO changed from 100 to 200"), "{log}");
}

#[test]
fn remerge_rebuilds_the_samples_from_the_kept_raw_files_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let world = world(2, 4);
    let (real, out) = raw_capture(dir.path(), &world, "demosaic = \"bilinear\"", "keep_raw = true");
    assert!(out.status.success(), "{}", common::said(&out));
    // Four exposures of eight samples, each named by sample and exposure.
    let kept: Vec<String> = std::fs::read_dir(real.join("raw")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
    assert_eq!(kept.len(), 32, "{kept:?}");
    assert!(kept.contains(&"0007-3.dng".to_string()), "{kept:?}");
    let before = std::fs::read(real.join("samples/0005.exr")).unwrap();
    std::fs::remove_file(real.join("samples/0005.exr")).unwrap();
    let out = common::reflectrig(&["remerge", real.to_str().unwrap()]);
    assert!(out.status.success(), "{}", common::said(&out));
    assert!(common::said(&out).contains("8 samples rebuilt from their RAW files byte for byte"), "{}", common::said(&out));
    assert_eq!(std::fs::read(real.join("samples/0005.exr")).unwrap(), before);

    // A RAW file that changed cannot rebuild its sample: said, and the sample is kept.
    let raw = real.join("raw/0002-1.dng");
    let mut bytes = std::fs::read(&raw).unwrap();
    // A bit of a photosite's value (the mosaic follows the 8-byte TIFF header).
    bytes[1000] ^= 0x40;
    std::fs::write(&raw, bytes).unwrap();
    let sample = std::fs::read(real.join("samples/0002.exr")).unwrap();
    let out = common::reflectrig(&["remerge", real.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(common::said(&out).contains("sample 2: the rebuilt sample's bytes differ from the journal's"), "{}", common::said(&out));
    assert_eq!(std::fs::read(real.join("samples/0002.exr")).unwrap(), sample);
}

#[test]
fn remerge_of_a_capture_without_kept_raw_files_says_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    let dry = dry_run(dir.path(), &world(2, 4));
    let out = common::reflectrig(&["remerge", dry.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(common::said(&out).contains("keep_raw = true"), "{}", common::said(&out));
}
