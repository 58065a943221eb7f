//! Light calibration on the simulator: a capture of its calibration scene (a chrome sphere
//! and a grey card) under lights moved by up to 2° and spread by 2 %, calibrated and
//! checked against the world's true lights; a capture that names the calibration relights
//! closer to the ground truth than one with the nominal geometry.

use crate::common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{reflectrig, said};
use reflectrig_sim::config::SimConfig;
use reflectrig_sim::optics::{Lights, Optics};
use reflectrig_sim::scene::Scene;

/// The lights' true places move by up to this much.
const JITTER: &str = "light_jitter_deg = 2.0";

fn with_jitter(text: &str) -> String {
    assert!(text.contains("light_jitter_deg = 0.0"));
    text.replace("light_jitter_deg = 0.0", JITTER)
}

fn calibration_config() -> String {
    with_jitter(&std::fs::read_to_string(common::configs_dir().join("sim-calibration.toml")).unwrap())
}

/// The grey card's pixels in the calibration scene's image, two pixels in from its edges,
/// as X,Y,W,H: from the simulator's own view, as a person would mark it.
fn grey_target(config: &SimConfig) -> String {
    let optics = Optics::new(config);
    let view = &optics.view;
    let (min, max, _) = Scene::GREY_CARD;
    let on_card = |p: usize| {
        view.surfaces[p].is_some_and(|s| (s.point[2] - max[2]).abs() < 1e-3 && (min[0]..max[0]).contains(&s.point[0]) && (min[1]..max[1]).contains(&s.point[1]))
    };
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for p in (0..view.width * view.height).filter(|&p| on_card(p)) {
        let (x, y) = (p % view.width, p / view.width);
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
    }
    format!("{},{},{},{}", x0 + 2, y0 + 2, x1 - x0 - 3, y1 - y0 - 3)
}

/// The calibration scene captured, and calibrated: (dataset, calibration file, stdout).
fn calibrated() -> &'static (PathBuf, PathBuf, String) {
    static CALIBRATED: OnceLock<(PathBuf, PathBuf, String)> = OnceLock::new();
    CALIBRATED.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("calibrate-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let config = dir.join("calibration-rig.toml");
        std::fs::write(&config, calibration_config()).unwrap();
        let data = dir.join("sphere");
        let o = reflectrig(&["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()]);
        assert!(o.status.success(), "{}", said(&o));
        let world = SimConfig::parse(&calibration_config()).unwrap().unwrap();
        let file = dir.join("calibration.toml");
        let o = reflectrig(&["calibrate", data.to_str().unwrap(), "--grey-target", &grey_target(&world), "--out", file.to_str().unwrap()]);
        assert!(o.status.success(), "{}", said(&o));
        (data, file, String::from_utf8_lossy(&o.stdout).to_string())
    })
}

#[test]
fn a_mirror_sphere_capture_calibrates_the_lights_within_0_2_degrees_and_half_a_percent() {
    let (_, file, stdout) = calibrated();
    println!("{stdout}");
    let calibration = reflectrig::rig::calibration::Calibration::load(file, 40).unwrap();
    let truth = Lights::new(&SimConfig::parse(&calibration_config()).unwrap().unwrap());
    let nominal: Vec<[f64; 3]> = (0..40).map(|i| reflectrig::rig::config::nominal_light_direction(i, 40)).collect();
    let (mut worst, mut worst_nominal) = (0f64, 0f64);
    for l in &calibration.light {
        let az = (l.azimuth_deg + calibration.turntable_offset_deg).to_radians();
        let d = reflectrig_core::sphere::direction_from_az_el(az, l.elevation_deg.to_radians());
        let t = truth.world_direction[l.index as usize];
        worst = worst.max(reflectrig_core::sphere::angle_between(d, t).to_degrees());
        worst_nominal = worst_nominal.max(reflectrig_core::sphere::angle_between(nominal[l.index as usize], t).to_degrees());
    }
    println!("directions: calibrated within {worst:.3}° of the truth, nominal within {worst_nominal:.3}°");
    assert!(worst_nominal > 1.0, "the world's lights should be off nominal: {worst_nominal}°");
    assert!(worst < 0.2, "a calibrated light is {worst:.3}° from its true direction");
    // Irradiance per channel, relative to the mean over the lights measured.
    let measured: Vec<_> = calibration.light.iter().filter(|l| l.irradiance.is_some()).collect();
    assert!(measured.len() >= 32, "{} lights measured", measured.len());
    let mean_truth: f64 = measured.iter().map(|l| truth.irradiance[l.index as usize].iter().sum::<f64>() / 3.0).sum::<f64>() / measured.len() as f64;
    let mut worst_e = 0f64;
    let mut spread = 0f64;
    for l in &measured {
        let t = truth.irradiance[l.index as usize];
        for (c, t) in t.iter().enumerate() {
            let want = t / mean_truth;
            let got = l.irradiance.unwrap() * l.colour.unwrap()[c];
            worst_e = worst_e.max((got / want - 1.0).abs());
            spread = spread.max((want - 1.0).abs());
        }
    }
    println!("irradiance: calibrated within {:.3} % of the truth per channel, the truth spread {:.3} % from the mean", 100.0 * worst_e, 100.0 * spread);
    assert!(worst_e < 0.005, "a light's channel irradiance is {:.3} % off", 100.0 * worst_e);
}

/// sim-small in the same world, with or without the calibration; and its capture.
fn object_capture(dir: &Path, calibration: Option<&Path>) -> PathBuf {
    let mut text = with_jitter(&common::sim_small());
    if let Some(file) = calibration {
        std::fs::copy(file, dir.join("calibration.toml")).unwrap();
        text = text.replacen("lights = 40\n", "lights = 40\ncalibration = \"calibration.toml\"\n", 1);
    }
    let config = dir.join("rig.toml");
    std::fs::write(&config, text).unwrap();
    let data = dir.join("dataset");
    let o = reflectrig(&["capture", "--config", config.to_str().unwrap(), "--dry-run", "--out", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    data
}

/// The relit sliver's L2 against the ground truth, per class, from `study tradeoff` of the
/// capture's own setting (MBA, 9/7, the 0.2 % rule).
fn truth_l2(data: &Path, out: &Path) -> std::collections::BTreeMap<String, f64> {
    let o = reflectrig(&[
        "study",
        "tradeoff",
        data.to_str().unwrap(),
        "--captures",
        "all",
        "--methods",
        "mba",
        "--bases",
        "cdf97",
        "--rules",
        "threshold:0.002",
        "--frames",
        "8",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", said(&o));
    let rows = common::csv_rows(&std::fs::read_to_string(out.join("tradeoff.csv")).unwrap());
    let row = rows.first().expect("a row of tradeoff.csv");
    ["diffuse", "shadowed", "specular"]
        .into_iter()
        .map(|class| {
            let value = row.get(&format!("l2_{class}")).unwrap_or_else(|| panic!("no l2_{class} in {row:?}"));
            (class.to_string(), value.parse().unwrap())
        })
        .collect()
}

#[test]
fn a_capture_that_names_the_calibration_uses_it_and_relights_closer_to_the_truth() {
    let (_, file, _) = calibrated();
    let (nominal_dir, calibrated_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let nominal = object_capture(nominal_dir.path(), None);
    let with = object_capture(calibrated_dir.path(), Some(file));
    // check-config says how far the calibration moves the lights.
    let o = reflectrig(&["check-config", calibrated_dir.path().join("rig.toml").to_str().unwrap()]);
    assert!(o.status.success() && said(&o).contains("calibration:") && said(&o).contains("off nominal by"), "{}", said(&o));
    // The manifest holds the calibrated directions, turned by each step.
    let manifest = reflectrig::dataset::Manifest::read(&with).unwrap();
    let calibration = reflectrig::rig::calibration::Calibration::load(file, 40).unwrap();
    for s in manifest.sample.iter().step_by(37) {
        let l = &calibration.light[s.light as usize];
        let world =
            reflectrig_core::sphere::direction_from_az_el((l.azimuth_deg + calibration.turntable_offset_deg).to_radians(), l.elevation_deg.to_radians());
        let want = reflectrig_core::sphere::rotate_z(world, -s.table_deg.to_radians());
        assert!(reflectrig_core::sphere::angle_between(want, s.direction) < 1e-9, "sample {}", s.index);
        assert!(s.colour.is_some() || l.colour.is_none());
    }
    let a = truth_l2(&nominal, &nominal_dir.path().join("study"));
    let b = truth_l2(&with, &calibrated_dir.path().join("study"));
    println!("relit L2 against the truth, nominal geometry: {a:?}");
    println!("relit L2 against the truth, calibrated:       {b:?}");
    for class in ["diffuse", "shadowed"] {
        assert!(b[class] < a[class], "{class}: calibrated {} is not below nominal {}", b[class], a[class]);
    }
    // The bracketing study's HDR error against the world's exact reflectance drops too.
    let hdr_error = |dir: &Path| {
        let o = reflectrig(&["study", "bracketing", "--config", dir.join("rig.toml").to_str().unwrap()]);
        assert!(o.status.success(), "{}", said(&o));
        let text = String::from_utf8_lossy(&o.stdout).to_string();
        let line = text.lines().find(|l| l.trim_start().starts_with("full bracket")).unwrap_or_else(|| panic!("{text}")).to_string();
        line.split_whitespace().nth(2).unwrap().parse::<f64>().unwrap()
    };
    let (nominal_hdr, calibrated_hdr) = (hdr_error(nominal_dir.path()), hdr_error(calibrated_dir.path()));
    println!("bracketing study, HDR error against the exact reflectance: nominal {nominal_hdr} %, calibrated {calibrated_hdr} %");
    assert!(calibrated_hdr < nominal_hdr, "calibrated {calibrated_hdr} % is not below nominal {nominal_hdr} %");
}

#[test]
fn a_sphere_that_is_not_there_fails_with_the_count_and_writes_nothing() {
    let (data, _, _) = calibrated();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("calibration.toml");
    // On the dark floor, where no highlight is.
    let o = reflectrig(&["calibrate", data.to_str().unwrap(), "--mirror-sphere", "20,120,8", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    let text = said(&o);
    assert!(text.contains("highlight is in only") && text.contains("of 1280 samples") && text.contains("none in samples 0, 1"), "{text}");
    assert!(!out.exists());
    // A config that names a calibration and calibrates lights itself as well is refused,
    // and so is one whose calibration is missing.
    let config = dir.path().join("rig.toml");
    let text = common::sim_small().replacen("lights = 40\n", "lights = 40\ncalibration = \"missing.toml\"\n", 1);
    std::fs::write(&config, &text).unwrap();
    let o = reflectrig(&["check-config", config.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(said(&o).contains("rig.calibration") && said(&o).contains("missing.toml"), "{}", said(&o));
    std::fs::write(&config, format!("{text}\n[[brace.light]]\nindex = 3\nirradiance = 1.1\n")).unwrap();
    let o = reflectrig(&["check-config", config.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(said(&o).contains("not both"), "{}", said(&o));
}
