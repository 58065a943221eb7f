//! Reconstruction against the simulator's ground truth: the paper's ordering of the
//! methods on the `spheres` scene, from exact reflectance samples; and `eval` of sim-small's
//! capture as JSON, with and without lobes.

use crate::common;
use common::{reflectrig, said};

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
    let pixels: Vec<usize> = (0..optics.pixels()).filter(|&p| optics.view.surfaces[p].is_some()).collect();
    let directions = DirectionSet::nominal(32, 40).directions().to_vec();
    let mut values = Vec::with_capacity(directions.len() * pixels.len() * 3);
    for &d in &directions {
        for &p in &pixels {
            values.extend(optics.reflectance(p, d).map(|v| v as f32));
        }
    }
    let classes = pixels.iter().map(|&p| optics.classes()[p].grey()).collect();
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

/// `eval` of `dataset` with `args`, as JSON rows.
fn eval_rows(dataset: &std::path::Path, args: &[&str]) -> Vec<serde_json::Value> {
    let out = reflectrig(&[&["eval", dataset.to_str().unwrap(), "--format", "json"], args].concat());
    assert!(out.status.success(), "{}", said(&out));
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    rows.as_array().unwrap().clone()
}

/// The E_avg of `method` over the pixels of `class` in `eval`'s rows.
fn e_avg_of(rows: &[serde_json::Value], method: &str, class: &str) -> f64 {
    rows.iter().find(|r| r["method"] == method && r["class"] == class).unwrap_or_else(|| panic!("no {method}, {class} in {rows:?}"))["e_avg"].as_f64().unwrap()
}

#[test]
fn eval_has_a_row_per_method_and_class_lobes_lower_the_specular_error_and_its_table_lines_up() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = common::sim_small_dataset();
    let chart = dir.path().join("chart.png");
    let rows = eval_rows(dataset, &["--methods", "zoh,mba", "--chart", chart.to_str().unwrap()]);
    assert_eq!(rows.len(), 8, "{rows:?}");
    for r in &rows {
        for key in ["method", "class", "e_avg", "seconds"] {
            assert!(r.get(key).is_some(), "{r}");
        }
        let e = r["e_avg"].as_f64().unwrap();
        assert!(e.is_finite() && e > 0.0 && e < 1.0, "{r}");
    }
    assert!(e_avg_of(&rows, "mba", "all") < e_avg_of(&rows, "zoh", "all"), "{rows:?}");
    assert!(chart.is_file());
    // With --lobes, each method again with lobes fitted to the subset: the held-out error of
    // the specular pixels falls (31.7 % to 26.1 % here), the diffuse pixels' stays.
    let rows = eval_rows(dataset, &["--methods", "mba", "--lobes", "--chart", chart.to_str().unwrap()]);
    assert_eq!(rows.len(), 8, "{rows:?}");
    assert!(e_avg_of(&rows, "mba+lobes", "specular") < 0.9 * e_avg_of(&rows, "mba", "specular"), "{rows:?}");
    assert_eq!(e_avg_of(&rows, "mba+lobes", "diffuse"), e_avg_of(&rows, "mba", "diffuse"), "{rows:?}");
    // The table's columns line up, the longest method's name (`wavelet97+lobes`) included.
    let out = reflectrig(&["eval", dataset.to_str().unwrap(), "--methods", "mba,wavelet97", "--lobes", "--chart", chart.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    let table: Vec<&str> = text.lines().take_while(|l| !l.starts_with("E_avg per pixel set")).collect();
    assert!(table.len() == 5 && table[4].starts_with("wavelet97+lobes "), "{}", said(&out));
    assert!(table.iter().all(|l| l.chars().count() == table[0].chars().count()), "{}", said(&out));
}
