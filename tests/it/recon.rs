//! Reconstruction against the simulator's ground truth: the paper's ordering of the
//! methods on the `spheres` scene, from exact reflectance samples; and `eval` of sim-small's
//! capture as JSON, with and without lobes.

use crate::common;
use common::reflectrig;

use reflectrig::eval::e_avg;
use reflectrig::recon::tile::SampleStack;
use reflectrig::rig::DirectionSet;
use reflectrig_sim::config::SimConfig;
use reflectrig_sim::optics::Optics;

/// Every object pixel of the small simulated rig, sampled exactly at the 1280 directions,
/// with its class grey level.
fn spheres() -> (SampleStack, Vec<u8>) {
    let config = SimConfig::parse(&common::sim_small()).unwrap().unwrap();
    let optics = Optics::new(&config);
    let pixels: Vec<usize> = (0..optics.pixels()).filter(|&p| optics.view.classes[p].grey() != 0).collect();
    let directions = DirectionSet::nominal(32, 40).directions().to_vec();
    let mut values = Vec::with_capacity(directions.len() * pixels.len() * 3);
    for &d in &directions {
        for &p in &pixels {
            values.extend(optics.reflectance(p, d).map(|v| v as f32));
        }
    }
    let classes = pixels.iter().map(|&p| optics.view.classes[p].grey()).collect();
    let n = directions.len() * pixels.len();
    (SampleStack { directions, pixels: pixels.len(), values, valid: vec![true; n] }, classes)
}

#[test]
fn the_papers_ordering_holds_for_the_whole_object_of_the_spheres_scene() {
    let (stack, classes) = spheres();
    let subset = DirectionSet::nominal(32, 40).regular_subset();
    let mut e = std::collections::BTreeMap::new();
    for method in reflectrig::recon::parse_list("all").unwrap() {
        let (errors, _, seconds) = e_avg::pixel_errors(method.as_ref(), &stack, &subset).unwrap();
        let rows = e_avg::rows(&method.name(), &errors, Some(&classes), seconds);
        assert_eq!(rows.iter().map(|r| r.class.as_str()).collect::<Vec<_>>(), ["all", "diffuse", "shadowed", "specular"]);
        e.insert(method.name(), rows[0].e_avg);
    }
    let table: Vec<String> = e.iter().map(|(m, v)| format!("{m} {:.2}%", v * 100.0)).collect();
    let table = table.join(", ");
    let good = ["linear", "idw", "wavelet53", "wavelet97", "mba"];
    for worst in ["ptm", "sh5"] {
        for other in good.iter().chain(&["zoh"]) {
            assert!(e[worst] > e[*other], "{worst} should be worse than {other}: {table}");
        }
    }
    for m in good {
        assert!(e[m] < e["zoh"], "{m} should beat zero-order hold: {table}");
    }
    let best = e.values().copied().fold(f64::INFINITY, f64::min);
    assert!(e["mba"] <= 1.1 * best, "mba should be best or within 10 % of it: {table}");
}

#[test]
fn eval_as_json_has_a_row_per_method_and_class_and_lobes_lower_the_specular_error() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = common::sim_small_dataset();
    let chart = dir.path().join("chart.png");
    let out = reflectrig(&["eval", dataset.to_str().unwrap(), "--methods", "zoh,mba", "--format", "json", "--chart", chart.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 8, "{rows:?}");
    for r in rows {
        for key in ["method", "class", "e_avg", "seconds"] {
            assert!(r.get(key).is_some(), "{r}");
        }
        let e = r["e_avg"].as_f64().unwrap();
        assert!(e.is_finite() && e > 0.0 && e < 1.0, "{r}");
    }
    let e = |m: &str| rows.iter().find(|r| r["method"] == m && r["class"] == "all").unwrap()["e_avg"].as_f64().unwrap();
    assert!(e("mba") < e("zoh"), "{rows:?}");
    assert!(chart.is_file());
    // With --lobes, each method again with lobes fitted to the subset: the held-out error of
    // the specular pixels falls (31.7 % to 26.1 % here), the diffuse pixels' stays.
    let out = reflectrig(&["eval", dataset.to_str().unwrap(), "--methods", "mba", "--lobes", "--format", "json", "--chart", chart.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    let e = |m: &str, class: &str| rows.iter().find(|r| r["method"] == m && r["class"] == class).unwrap()["e_avg"].as_f64().unwrap();
    assert_eq!(rows.len(), 8, "{rows:?}");
    assert!(e("mba+lobes", "specular") < 0.9 * e("mba", "specular"), "{rows:?}");
    assert_eq!(e("mba+lobes", "diffuse"), e("mba", "diffuse"), "{rows:?}");
}
