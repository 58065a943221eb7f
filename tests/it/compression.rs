//! The compression study on the simulator's `spheres` scene, from exact reflectance
//! samples reconstructed by MBA: the errors fall as K grows, and at 256 coefficients
//! Haar's H1 error exceeds both 5/3's and 9/7's (paper §5.2); q9 stores each setting in
//! fewer bytes than f16 at a little more error. And `study compression` of sim-small's
//! capture: its table, JSON rows, plots and the error against the truth by class.

use crate::common;
use common::{reflectrig, said};

use reflectrig::eval::compression::{study, Input, COEFFS};
use reflectrig::field::Rule;
use reflectrig::recon::tile::{for_each_tile, pixel_channels, SampleStack};
use reflectrig::recon::Target;
use reflectrig::relight::LightSpec;
use reflectrig::rig::DirectionSet;
use reflectrig_core::sphere::LatLong;
use reflectrig_sim::config::SimConfig;
use reflectrig_sim::optics::Optics;

#[test]
fn errors_fall_with_k_and_haar_flickers_most_at_256_coefficients() {
    let config = SimConfig::parse(&common::sim_small()).unwrap().unwrap();
    let optics = Optics::new(&config);
    let pixels: Vec<usize> = (0..optics.pixels()).filter(|&p| optics.view.surfaces[p].is_some()).collect();
    let directions = DirectionSet::nominal(32, 40).directions().to_vec();
    let mut values = Vec::new();
    for &d in &directions {
        for &p in &pixels {
            values.extend(optics.reflectance(p, d).map(|v| v as f32));
        }
    }
    let n = directions.len() * pixels.len();
    let stack = SampleStack { directions, pixels: pixels.len(), values, valid: vec![true; n] };
    let grid = LatLong::RIG;
    let mba = reflectrig::recon::parse("mba").unwrap();
    let (tiles, _) = for_each_tile(mba.as_ref(), &stack, &Target::Grid(grid), |range, out| pixel_channels(out, range.len(), grid.len())).unwrap();
    let grids: Vec<[Vec<f32>; 3]> = tiles.into_iter().flatten().collect();
    let frames = LightSpec::SliverAnimation { frames: 32, width_deg: 11.25 }.frames(&grid).unwrap();
    let input = Input {
        width: config.width as usize,
        height: config.height as usize,
        pixels: &pixels,
        grids: &grids,
        grid,
        frames: &frames,
        truth: None,
        operator: None,
    };
    let (rows, shown, _) = study(&input, Rule::Coeffs(256));
    assert_eq!(rows.len(), 60);
    assert_eq!(shown.len(), 3);
    let table: Vec<String> = rows
        .iter()
        .map(|r| format!("{} {} {} {}: l2 {:.3}% h1 {:.3}% {:.0} B/px", r.basis, r.rule, r.value, r.precision, r.l2 * 100.0, r.h1 * 100.0, r.bytes_per_pixel))
        .collect();
    let table = table.join("\n");
    for basis in ["haar", "legall53", "cdf97"] {
        let l2: Vec<f64> = COEFFS
            .iter()
            .map(|&k| rows.iter().find(|r| r.basis == basis && r.rule == "coeffs" && r.value == k as f64 && r.precision == "f16").unwrap().l2)
            .collect();
        for w in l2.windows(2) {
            assert!(w[1] < w[0], "{basis}: L2 by K {l2:?}\n{table}");
        }
    }
    let h1 = |basis: &str| rows.iter().find(|r| r.basis == basis && r.rule == "coeffs" && r.value == 256.0 && r.precision == "f16").unwrap().h1;
    assert!(h1("haar") > h1("legall53") && h1("haar") > h1("cdf97"), "at 256 coefficients:\n{table}");
    for r in &rows {
        assert!(r.l2.is_finite() && r.h1.is_finite() && r.l2_truth.is_nan(), "{r:?}");
        assert!(r.ratio > 1.0 && r.bytes_per_pixel > 0.0, "{r:?}");
    }
    // q9 beside f16, setting by setting: the same coefficients in fewer bytes, at an error
    // within a few tenths of a percent of H1 (more, or by chance less).
    for q9 in rows.iter().filter(|r| r.precision == "q9") {
        let f16 = rows.iter().find(|r| r.precision == "f16" && r.basis == q9.basis && r.rule == q9.rule && r.value == q9.value).unwrap();
        assert!(q9.avg_coeffs == f16.avg_coeffs && q9.bytes_per_pixel < 0.8 * f16.bytes_per_pixel, "{q9:?} against {f16:?}\n{table}");
        assert!((q9.h1 - f16.h1).abs() < 0.004, "{q9:?} against {f16:?}\n{table}");
    }
}

#[test]
fn the_compression_study_writes_its_table_json_rows_plots_and_the_truth_error_by_class() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::sim_small_dataset();
    let study = dir.path().join("study");
    let out = reflectrig(&["study", "compression", data.to_str().unwrap(), "--frames", "8", "--width", "45", "--out", study.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    let rows: serde_json::Value = serde_json::from_slice(&std::fs::read(study.join("compression.json")).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 84);
    for r in rows {
        for key in ["basis", "rule", "value", "precision", "l2", "h1", "avg_coeffs", "bytes_per_pixel", "ratio", "relight_seconds"] {
            assert!(r.get(key).is_some(), "{key} missing in {r}");
        }
        // A simulated capture has ground truth.
        assert!(r["h1_truth"].as_f64().is_some_and(|e| e.is_finite() && e > 0.0), "{r}");
    }
    for file in ["compression.csv", "h1_vs_coeffs.png", "l2_vs_coeffs.png", "h1_by_threshold.png", "spacetime.png", "truth_by_class.csv"] {
        assert!(study.join(file).is_file(), "{file}");
    }
    // The truth error by class: the reconstruction's, beside the grid's own (exact R), which
    // is smaller; with lobes, the specular class's error falls to less than half (5.9 % to
    // 2.2 % here) and the others' stays.
    let by_class = std::fs::read_to_string(study.join("truth_by_class.csv")).unwrap();
    assert!(by_class.starts_with("class,l2_uncompressed,l2_exact_on_grid,h1_uncompressed,jitter_uncompressed,l2_with_lobes,"), "{by_class}");
    for (line, class) in by_class.lines().skip(1).zip(["diffuse", "shadowed", "specular"]) {
        let f: Vec<f64> = line.split(',').skip(1).map(|v| v.parse().unwrap()).collect();
        let (recon, exact, lobes) = (f[0], f[1], f[4]);
        assert!(line.starts_with(class) && exact.is_finite() && exact < recon, "{line}");
        assert!(f.iter().all(|e| e.is_finite() && *e >= 0.0), "{line}");
        if class == "specular" {
            assert!(lobes < 0.5 * recon, "with lobes {lobes} against {recon}: {line}");
        } else {
            assert!(lobes <= 1.01 * recon, "with lobes {lobes} against {recon}: {line}");
        }
    }
}
