//! `study tradeoff` on a dry-run capture of the small simulated rig: every setting
//! measured, the fronts marked correctly, the files written, bad options refused.

use crate::common;

use common::{csv_rows, reflectrig, said, sim_small_dataset};

#[test]
fn the_tradeoff_study_measures_every_setting_and_marks_exactly_the_undominated_ones() {
    let dir = tempfile::tempdir().unwrap();
    let data = sim_small_dataset();
    let out = dir.path().join("tradeoff");
    let run = reflectrig(&[
        "study",
        "tradeoff",
        data.to_str().unwrap(),
        "--captures",
        "all,regular,every:4",
        "--methods",
        "mba,wavelet97",
        "--bases",
        "haar,cdf97",
        "--rules",
        "threshold:0.01,coeffs:64",
        "--frames",
        "8",
        "--lobes",
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = said(&run);
    assert!(run.status.success(), "{text}");
    // wavelet97 cannot take every 4th sample (not a lattice): skipped, and said why.
    assert!(text.contains("skipped every:4 wavelet97") && text.contains("regular lattice"), "{text}");
    for file in ["tradeoff.csv", "tradeoff.json", "pareto_time.png", "pareto_bytes.png", "pareto_capture.png", "bracketing.csv"] {
        assert!(out.join(file).is_file(), "{file} missing: {text}");
    }
    let rows = csv_rows(&std::fs::read_to_string(out.join("tradeoff.csv")).unwrap());
    // 3 captures × 2 methods, each without and with lobes, less the skipped two, × 2
    // bases × 2 rules.
    assert!(text.contains("skipped every:4 wavelet97+lobes"), "{text}");
    assert_eq!(rows.len(), 10 * 2 * 2, "{text}");
    let num = |r: &std::collections::HashMap<String, String>, k: &str| r[k].parse::<f64>().unwrap_or(f64::NAN);
    for r in &rows {
        for k in ["capture_seconds", "pixels_per_second", "bytes_per_pixel", "relight_seconds", "e_avg", "l2_truth", "h1_truth", "l2_diffuse", "l2_specular"] {
            assert!(num(r, k).is_finite() && num(r, k) >= 0.0, "{k} of {r:?}");
        }
        if r["rule"] == "coeffs" {
            // At most 64 kept: the scale, then per kept coefficient its holder, f16 values
            // and at most one directory entry (22 bytes), and the tile's own 8 bytes.
            assert!(num(r, "bytes_per_pixel") <= (4 + 64 * (2 + 6 + 22) + 8) as f64, "{r:?}");
            assert!(num(r, "bytes_per_pixel") >= (64 * 6 / 2) as f64, "most pixels keep 64: {r:?}");
        }
    }
    // Lobes: the specular pixels closer to the truth for every setting (20.4 % to 1.7 % for
    // MBA from every sample, cdf97 at 1 %), the diffuse pixels as they were.
    for r in rows.iter().filter(|r| r["method"].ends_with("+lobes")) {
        let plain = rows
            .iter()
            .find(|o| o["capture"] == r["capture"] && r["method"] == format!("{}+lobes", o["method"]) && o["basis"] == r["basis"] && o["rule"] == r["rule"])
            .unwrap_or_else(|| panic!("no row without lobes for {r:?}"));
        assert!(num(r, "l2_specular") < num(plain, "l2_specular"), "{r:?} against {plain:?}");
        assert!((num(r, "l2_diffuse") / num(plain, "l2_diffuse") - 1.0).abs() < 0.01, "{r:?} against {plain:?}");
    }
    // Fewer directions: less capture time, and for MBA a larger error against the truth.
    let pick =
        |capture: &str| rows.iter().find(|r| r["capture"] == capture && r["method"] == "mba" && r["basis"] == "cdf97" && r["rule"] == "threshold").unwrap();
    let (all, regular) = (pick("all"), pick("regular"));
    assert!(num(regular, "capture_seconds") < 0.5 * num(all, "capture_seconds"), "{all:?} {regular:?}");
    assert!(num(regular, "h1_truth") > num(all, "h1_truth"), "{all:?} {regular:?}");
    // Each front is exactly the rows no other row beats on both its axes.
    for (front, cost) in [("front_time", "pixels_per_second"), ("front_bytes", "bytes_per_pixel"), ("front_capture", "capture_seconds")] {
        let c = |r: &std::collections::HashMap<String, String>| if cost == "pixels_per_second" { 1.0 / num(r, cost) } else { num(r, cost) };
        for r in &rows {
            let beaten =
                rows.iter().any(|o| c(o) <= c(r) && num(o, "h1_truth") <= num(r, "h1_truth") && (c(o) < c(r) || num(o, "h1_truth") < num(r, "h1_truth")));
            assert_eq!(r[front] == "true", !beaten, "{front} of {r:?}");
        }
    }
    assert!(text.contains("on a front"), "{text}");
    // The table's columns line up, `wavelet97+lobes` wider than the other methods.
    let table: Vec<&str> = text.lines().skip_while(|l| !l.starts_with("capture ")).take_while(|l| !l.starts_with("bracketing")).collect();
    assert!(table.len() > 1 && table.iter().any(|l| l.contains("+lobes")), "{text}");
    assert!(table.iter().all(|l| l.chars().count() == table[0].chars().count()), "{text}");
    // The simulated rig's bracketing, full against adaptive: less time, the same error to 1 %.
    let bracketing = csv_rows(&std::fs::read_to_string(out.join("bracketing.csv")).unwrap());
    let (full, adaptive) = (&bracketing[0], &bracketing[1]);
    assert!(num(adaptive, "hardware_seconds") < num(full, "hardware_seconds"), "{bracketing:?}");
    assert!((num(adaptive, "hdr_l2_truth") / num(full, "hdr_l2_truth") - 1.0).abs() < 0.01, "{bracketing:?}");
    assert!(!out.join(".tradeoff-rig.toml").exists(), "the study's scratch config is removed");
}

/// The study holds R on the grid for one chunk of pixels at a time. Chunks that end in
/// the middle of a 16-pixel tile and of an image row must find what one chunk of every
/// pixel finds: the same E_avg, errors against the truth and field bytes, to the bit.
#[test]
fn the_tradeoff_study_fed_in_chunks_finds_what_it_finds_in_one() {
    use reflectrig::jobs::study::tradeoff::{tradeoff, Capture, Captures, TradeoffSpec};
    let dir = tempfile::tempdir().unwrap();
    let run = |chunk_pixels: usize| {
        let spec = TradeoffSpec {
            dataset: sim_small_dataset().to_path_buf(),
            captures: Captures::List(vec![Capture::All, Capture::Regular]),
            methods: vec!["mba".parse().unwrap()],
            bases: vec![reflectrig::wavelet::Kernel::Cdf97],
            rules: vec![reflectrig::field::Rule::Threshold(0.01)],
            frames: 4,
            width_deg: 11.25,
            lobes: true,
            chunk_pixels,
            out: dir.path().join(format!("chunks-of-{chunk_pixels}")),
        };
        tradeoff(&spec, &reflectrig::jobs::Silent).unwrap()
    };
    let (whole, chunked) = (run(1 << 20), run(101));
    assert!(whole.pixels > 4 * 101, "sim-small has {} object pixels: too few for chunks", whole.pixels);
    assert_eq!(whole.rows.len(), 4);
    assert_eq!(whole.rows.len(), chunked.rows.len());
    for (a, b) in whole.rows.iter().zip(&chunked.rows) {
        assert_eq!((&a.capture, &a.method), (&b.capture, &b.method));
        for (what, x, y) in [
            ("e_avg", a.e_avg, b.e_avg),
            ("l2_truth", a.l2_truth, b.l2_truth),
            ("h1_truth", a.h1_truth, b.h1_truth),
            ("l2_diffuse", a.l2_diffuse, b.l2_diffuse),
            ("l2_specular", a.l2_specular, b.l2_specular),
            ("bytes_per_pixel", a.bytes_per_pixel, b.bytes_per_pixel),
        ] {
            assert!(x.is_finite() && x > 0.0, "{what} of {a:?}");
            assert_eq!(x.to_bits(), y.to_bits(), "{what}: {x} in one chunk, {y} in chunks of 101");
        }
    }
}

#[test]
fn bad_tradeoff_options_are_refused_before_anything_is_read() {
    for (flag, value, says) in
        [("--captures", "half", "the captures are"), ("--rules", "threshold:2", "--threshold 2"), ("--methods", "nope", "unknown method")]
    {
        let out = reflectrig(&["study", "tradeoff", "/no/such/dataset", flag, value, "--out", "/tmp/unused-tradeoff"]);
        assert_eq!(out.status.code(), Some(2), "{flag} {value}: {}", said(&out));
        assert!(said(&out).contains(says), "{flag} {value}: {}", said(&out));
    }
}
