//! Fuzzing of every parser and protocol, structured with proptest (stable Rust has no
//! cargo-fuzz here): rig configs, `.lp` files, manifests, journals, sample EXRs whole and
//! read row by row from their blocks, field files, light specs, environment maps, the
//! daemon's requests, GRBL and brace replies, gphoto2's shutter text, RAW (DNG) camera
//! files. Each harness mutates valid input (values swapped for extremes, bytes flipped,
//! files cut short, and, for field files, checksums made to match) and asserts: no panic,
//! no allocation beyond a stated bound on its own thread, and either a typed error or a
//! valid result.
//!
//! Every harness runs 256 cases in the ordinary test run; `cargo test --release --features
//! reflectrig/fault-injection --test fuzz -- --ignored` runs each 10,000 times.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;

use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};

/// Counts the bytes this thread holds, and the most it held.
struct Counting;

thread_local! {
    static LIVE: Cell<usize> = const { Cell::new(0) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
}

fn note(grow: usize, shrink: usize) {
    let _ = LIVE.try_with(|live| {
        let now = live.get().saturating_add(grow).saturating_sub(shrink);
        live.set(now);
        let _ = PEAK.try_with(|peak| peak.set(peak.get().max(now)));
    });
}

// SAFETY: every call goes to the system allocator unchanged; only counters are kept.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size(), 0);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(0, layout.size());
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size(), 0);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size, layout.size());
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The most a harness may allocate on its thread for one input: 64 MiB beyond 64 times
/// the input's size.
fn bound(input: usize) -> usize {
    (64 << 20) + 64 * input
}

/// Runs `f` on `cases` inputs of `strategy`; each must end without a panic and within
/// the allocation bound for its size.
fn fuzz<S: Strategy>(cases: u32, strategy: S, size: impl Fn(&S::Value) -> usize, f: impl Fn(&S::Value)) {
    let mut runner = TestRunner::new(Config { cases, failure_persistence: None, ..Config::default() });
    runner
        .run(&strategy, |input| {
            let start = LIVE.with(Cell::get);
            PEAK.with(|p| p.set(start));
            f(&input);
            let used = PEAK.with(Cell::get).saturating_sub(start);
            prop_assert!(used <= bound(size(&input)), "allocated {used} bytes for an input of {}", size(&input));
            Ok(())
        })
        .unwrap();
}

/// Values a hostile user tries.
fn extreme() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("1e308".to_string()),
        Just("-1e308".to_string()),
        Just("1e-300".to_string()),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("0".to_string()),
        Just("-1".to_string()),
        Just("18446744073709551615".to_string()),
        Just("4294967296".to_string()),
        Just("\"\"".to_string()),
        Just("\"../../etc/passwd\"".to_string()),
        Just("[]".to_string()),
        Just("[1e308, nan]".to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        any::<i64>().prop_map(|v| v.to_string()),
        "[ -~]{0,12}".prop_map(|s| format!("{s:?}")),
    ]
}

/// `text` with the value of its `at`-th `key = value` line (counted modulo their number)
/// replaced by `value`.
fn with_value(text: &str, at: usize, value: &str) -> String {
    let lines: Vec<&str> = text.lines().collect();
    let assignments: Vec<usize> = (0..lines.len()).filter(|&i| lines[i].contains(" = ") && !lines[i].trim_start().starts_with('#')).collect();
    let target = assignments[at % assignments.len()];
    lines
        .iter()
        .enumerate()
        .map(|(i, l)| if i == target { format!("{} = {value}", l.split(" = ").next().unwrap_or("")) } else { l.to_string() })
        .collect::<Vec<_>>()
        .join("\n")
}

/// `bytes` with some bytes flipped and maybe cut short.
fn mutated_bytes(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let len = valid.len();
    (proptest::collection::vec((0..len, any::<u8>()), 0..8), proptest::option::of(0..len)).prop_map(move |(flips, cut)| {
        let mut b = valid.clone();
        for (at, v) in flips {
            b[at] = v;
        }
        if let Some(n) = cut {
            b.truncate(n);
        }
        b
    })
}

fn rig_config(cases: u32) {
    let text = common::sim_small();
    let strategy = prop_oneof![(any::<usize>(), extreme()).prop_map(move |(at, v)| with_value(&text, at, &v)), "[ -~\n]{0,400}",];
    fuzz(cases, strategy, String::len, |text| {
        if let Ok(config) = reflectrig::rig::RigConfig::parse(Path::new("fuzz.toml"), text) {
            let _ = reflectrig::rig::timing::hardware_time(&config).total();
            let _ = reflectrig::dataset::Manifest::plan(&config, text, 4, 3);
        }
    });
}

#[test]
fn fuzz_rig_config() {
    rig_config(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_rig_config_long() {
    rig_config(10_000);
}

fn lp(cases: u32) {
    let line = (prop_oneof![Just("a.png".to_string()), "[ -~]{0,8}"], extreme(), extreme(), extreme()).prop_map(|(f, x, y, z)| format!("{f} {x} {y} {z}"));
    let strategy = (extreme(), proptest::collection::vec(line, 0..6)).prop_map(|(count, lines)| format!("{count}\n{}\n", lines.join("\n")));
    fuzz(cases, strategy, String::len, |text| {
        if let Ok(lights) = reflectrig::dataset::import::parse_lp(Path::new("/fuzz/l.lp"), text) {
            for l in lights {
                let d = l.direction;
                assert!(((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() - 1.0).abs() < 1e-9, "{text}: {d:?}");
            }
        }
    });
}

#[test]
fn fuzz_lp_file() {
    lp(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_lp_file_long() {
    lp(10_000);
}

fn calibration(cases: u32) {
    let light = (extreme(), extreme(), extreme(), extreme(), extreme()).prop_map(|(i, az, el, e, c)| {
        format!("[[light]]\nindex = {i}\nazimuth_deg = {az}\nelevation_deg = {el}\nirradiance = {e}\ncolour = [{c}, 1.0, {c}]\n")
    });
    let strategy =
        (extreme(), proptest::collection::vec(light, 0..4)).prop_map(|(offset, lights)| format!("turntable_offset_deg = {offset}\n{}", lights.join("\n")));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("calibration.toml");
    fuzz(cases, strategy, String::len, |text| {
        std::fs::write(&path, text).unwrap();
        if let Ok(c) = reflectrig::rig::calibration::Calibration::load(&path, 40) {
            for l in &c.light {
                assert!(l.index < 40 && l.elevation_deg > 0.0 && l.elevation_deg <= 90.0 && l.azimuth_deg.is_finite(), "{text}");
                assert!(l.irradiance.is_none_or(|e| e.is_finite() && e > 0.0), "{text}");
            }
        }
    });
}

#[test]
fn fuzz_calibration_file() {
    calibration(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_calibration_file_long() {
    calibration(10_000);
}

/// A valid manifest of a 2 × 4 simulated rig, and its journal of two samples.
fn small_manifest() -> (String, String) {
    let text = common::sim_small_reduced(2, 4);
    let config = reflectrig::rig::RigConfig::parse(Path::new("fuzz.toml"), &text).unwrap();
    let manifest = reflectrig::dataset::Manifest::plan(&config, &text, 4, 3);
    let dir = tempfile::tempdir().unwrap();
    manifest.write(dir.path()).unwrap();
    let entry = |i: usize| {
        format!("{{\"index\":{i},\"file\":\"samples/{i:04}.exr\",\"size\":10,\"sha256\":\"ab\",\"exposures_s\":[0.1],\"clipped_pixels\":0,\"started\":1.0,\"finished\":2.0,\"retries\":0,\"warnings\":[]}}\n")
    };
    (std::fs::read_to_string(dir.path().join("manifest.toml")).unwrap(), entry(0) + &entry(5))
}

fn manifest_and_journal(cases: u32) {
    let (manifest, journal) = small_manifest();
    let m = manifest.clone();
    let strategy = (
        prop_oneof![(any::<usize>(), extreme()).prop_map(move |(at, v)| with_value(&m, at, &v)), Just(manifest.clone())],
        prop_oneof![Just(journal.clone()), "[ -~\n]{0,200}", (any::<usize>(), extreme()).prop_map(move |(at, v)| journal.replacen("10", &v, 1 + at % 2))],
    );
    fuzz(
        cases,
        strategy,
        |(m, j)| m.len() + j.len(),
        |(m, j)| {
            let dir = tempfile::tempdir().unwrap();
            std::fs::write(dir.path().join("manifest.toml"), m).unwrap();
            std::fs::write(dir.path().join("journal.jsonl"), j).unwrap();
            if let Ok(manifest) = reflectrig::dataset::Manifest::read(dir.path()) {
                let _ = reflectrig::dataset::journal::Journal::entries(dir.path(), &manifest);
                let _ = reflectrig::dataset::read::Captured::open(dir.path());
            }
        },
    );
}

#[test]
fn fuzz_manifest_and_journal() {
    manifest_and_journal(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_manifest_and_journal_long() {
    manifest_and_journal(10_000);
}

/// A valid sample EXR of 5 × 3 pixels.
fn sample_exr() -> Vec<u8> {
    let merged = reflectrig::dataset::Merged { width: 5, height: 3, rgb: (0..45).map(|i| i as f32 * 0.1).collect(), clipped: vec![0; 15] };
    let planned = reflectrig::dataset::PlannedSample {
        index: 0,
        step: 0,
        light: 0,
        table_deg: 0.0,
        direction: [0.0, 0.0, 1.0],
        irradiance: 1.0,
        colour: None,
        file: reflectrig::dataset::sample_file(0),
    };
    reflectrig::dataset::encode_sample(&merged, &planned, &[0.01]).unwrap()
}

/// An EXR's bound also grows with the pixels its header declares (decoding holds them,
/// compressed data can be small): 32 bytes each, the readers' caps bounding the count.
fn exr_input_size(bytes: &[u8]) -> usize {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.exr");
    std::fs::write(&path, bytes).unwrap();
    let declared = reflectrig_core::image_io::exr_size(&path).map_or(0, |(w, h)| w.saturating_mul(h));
    bytes.len() + declared.min(reflectrig_core::lighting::EnvMap::MAX_PIXELS) / 2
}

/// A DNG of the simulated camera: 16 × 12 photosites.
fn dng() -> Vec<u8> {
    let frame = reflectrig_sim::sensor::Frame { width: 16, height: 12, exposure_s: 0.01, data: (0..192).map(|p| 1000 + 7 * p).collect() };
    let meta = reflectrig_sim::dng::RawMeta { black_level: 1024, white_level: 65000, exposure_s: 0.01, iso: 100, f_number: 8.0 };
    reflectrig_sim::dng::encode(&frame, &meta).unwrap()
}

fn raw_file(cases: u32) {
    // rawler's camera table is read once per process, on first use: not per input.
    rawler::force_initialization();
    fuzz(cases, mutated_bytes(dng()), Vec::len, |bytes| {
        if let Ok(frame) = reflectrig::devices::raw::decode(std::sync::Arc::new(bytes.clone()), Path::new("fuzz.dng")) {
            assert_eq!(frame.data.len(), frame.width * frame.height);
            let m = frame.mosaic().unwrap();
            assert!(m.black.iter().all(|b| *b < m.white) && frame.exposure_s > 0.0);
        }
    });
}

#[test]
fn fuzz_raw_file() {
    raw_file(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_raw_file_long() {
    raw_file(10_000);
}

fn sample_file(cases: u32) {
    fuzz(
        cases,
        mutated_bytes(sample_exr()),
        |b| exr_input_size(b),
        |bytes| {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("0000.exr");
            std::fs::write(&path, bytes).unwrap();
            if let Ok(s) = reflectrig::dataset::read::read_sample(&path) {
                assert_eq!(s.rgb.len(), 3 * s.width * s.height);
            }
            let _ = reflectrig::dataset::sample_header_ok(&path, 5, 3);
            let _ = reflectrig_core::lighting::EnvMap::read(&path).map(|m| {
                reflectrig_core::lighting::Lighting::Env { map: std::sync::Arc::new(m), rotation_deg: 0.0 }
                    .on_grid(&reflectrig_core::sphere::LatLong { cols: 8, rows: 2 })
            });
        },
    );
}

#[test]
fn fuzz_sample_exr_and_environment_map() {
    sample_file(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_sample_exr_and_environment_map_long() {
    sample_file(10_000);
}

/// A dataset of a 2 × 4 simulated rig whose samples are 24 × 40 pixels: three ZIP line
/// blocks each, of smooth rows (which deflate) and noisy ones (which may be stored).
fn small_dataset(dir: &Path) -> reflectrig::dataset::Manifest {
    let text = common::sim_small_reduced(2, 4);
    let config = reflectrig::rig::RigConfig::parse(Path::new("fuzz.toml"), &text).unwrap();
    let (width, height) = (24, 40);
    let manifest = reflectrig::dataset::Manifest::plan(&config, &text, width, height);
    manifest.write(dir).unwrap();
    std::fs::create_dir_all(dir.join("samples")).unwrap();
    for planned in &manifest.sample {
        let rgb = (0..3 * width * height)
            .map(|i| {
                let row = i / (3 * width);
                if row % 3 == 2 {
                    ((i * 7919 + planned.index * 104_729) % 1000) as f32 * 1e-3
                } else {
                    (row + planned.index) as f32 * 0.01
                }
            })
            .collect();
        let clipped = (0..width * height).map(|p| u8::from(p % 97 == 0)).collect();
        let merged = reflectrig::dataset::Merged { width, height, rgb, clipped };
        std::fs::write(dir.join(&planned.file), reflectrig::dataset::encode_sample(&merged, planned, &[0.01]).unwrap()).unwrap();
    }
    manifest
}

/// The streaming reader (`Captured::stack`: each sample's line blocks, inflated by
/// `dataset::inflate`) on a dataset one of whose samples is damaged: its header and
/// offset table, or anywhere. Rows 10 to 33 are asked for, which span all three blocks.
fn sample_rows(cases: u32) {
    let dir = tempfile::tempdir().unwrap();
    let manifest = small_dataset(dir.path());
    let victim = dir.path().join(&manifest.sample[3].file);
    let valid = std::fs::read(&victim).unwrap();
    // The header and the offset table end where the first block starts: at the table's
    // first offset, which is the table's own place plus 8 bytes per block.
    let u64_at = |at: usize| u64::from_le_bytes(valid[at..at + 8].try_into().unwrap()) as usize;
    let head = (0..valid.len() - 8).find(|&at| [3, 40].iter().any(|blocks| u64_at(at) == at + 8 * blocks)).map(u64_at).expect("an offset table");
    let (tables, rest) = (valid[..head].to_vec(), valid[head..].to_vec());
    let strategy = prop_oneof![
        mutated_bytes(valid.clone()),
        mutated_bytes(tables).prop_map(move |mut b| {
            b.extend(&rest);
            b
        }),
    ];
    let pixels: Vec<usize> = (10 * 24..34 * 24).step_by(5).collect();
    let whole = reflectrig::dataset::read::Captured::open(dir.path()).and_then(|c| c.stack(&pixels)).expect("the undamaged dataset");
    assert!(whole.valid.iter().any(|&ok| ok) && whole.valid.iter().any(|&ok| !ok));
    fuzz(
        cases,
        strategy,
        |b| exr_input_size(b),
        |bytes| {
            std::fs::write(&victim, bytes).unwrap();
            let Ok(captured) = reflectrig::dataset::read::Captured::open(dir.path()) else { return };
            if let Ok(stack) = captured.stack(&pixels) {
                assert_eq!((stack.values.len(), stack.valid.len()), (3 * stack.valid.len(), manifest.sample.len() * pixels.len()));
                for (rgb, &ok) in stack.values.chunks_exact(3).zip(&stack.valid) {
                    assert!(!ok || rgb.iter().all(|v| v.is_finite()), "a valid sample of {rgb:?}");
                }
            }
        },
    );
}

#[test]
fn fuzz_sample_rows_read_by_blocks() {
    sample_rows(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_sample_rows_read_by_blocks_long() {
    sample_rows(10_000);
}

/// A valid field file of 5 × 3 pixels in 2 tiles of 8.
fn field_file() -> Vec<u8> {
    use reflectrig::field::file::{Header, Precision, Writer};
    use reflectrig::field::Sparse;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.field");
    let header = Header {
        width: 5,
        height: 3,
        grid_cols: 256,
        grid_rows: 64,
        basis: "cdf97".into(),
        method: "mba".into(),
        rule: "coeffs".into(),
        value: 2.0,
        precision: Precision::F16,
        directions: "x".into(),
        source: "fuzz".into(),
        tile_pixels: 8,
        part: None,
        lattice: None,
        denoise: None,
        lobes: None,
    };
    let mut w = Writer::create(&path, header).unwrap();
    let pixel = Sparse { indices: vec![0, 7], values: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0] };
    w.tile(&vec![pixel.clone(); 8]).unwrap();
    w.tile(&vec![pixel; 7]).unwrap();
    w.finish().unwrap();
    std::fs::read(&path).unwrap()
}

/// `bytes` of a field file with the header's and table's checksum made to match again, as
/// a hostile writer would: what is checked past the checksum is then reached.
fn rehashed(mut bytes: Vec<u8>) -> Vec<u8> {
    use sha2::{Digest, Sha256};
    let u32_at = |b: &[u8], at: usize| b.get(at..at + 4).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize);
    let Some(n) = u32_at(&bytes, 12) else { return bytes };
    let Some(tiles) = u32_at(&bytes, 16 + n) else { return bytes };
    let Some(end) = (20 + n).checked_add(tiles.saturating_mul(24)) else { return bytes };
    if end + 32 > bytes.len() {
        return bytes;
    }
    let h = Sha256::digest(&bytes[..end]);
    bytes[end..end + 32].copy_from_slice(&h);
    bytes
}

fn field(cases: u32) {
    let valid = field_file();
    let text = String::from_utf8_lossy(&valid).to_string();
    let json_at = text.find('{').unwrap_or(0);
    let json_end = json_at + text[json_at..].find('}').map_or(0, |e| e + 1);
    let header = text[json_at..json_end].to_string();
    let numbers = extreme();
    let edit_header = (any::<usize>(), numbers).prop_map(move |(at, v)| {
        // A header field's value swapped, the length and checksum kept right.
        let fields: Vec<&str> = header.trim_matches(['{', '}']).split(',').collect();
        let k = at % fields.len();
        let edited: Vec<String> =
            fields.iter().enumerate().map(|(i, f)| if i == k { format!("{}:{v}", f.split(':').next().unwrap_or("")) } else { f.to_string() }).collect();
        let json = format!("{{{}}}", edited.join(","));
        let mut b = valid[..12].to_vec();
        b.extend((json.len() as u32).to_le_bytes());
        b.extend(json.as_bytes());
        b.extend(&valid[json_end..]);
        rehashed(b)
    });
    let valid = field_file();
    let table_edit = (0..valid.len(), any::<u64>()).prop_map({
        let valid = valid.clone();
        move |(at, v)| {
            let mut b = valid.clone();
            let at = at.min(b.len().saturating_sub(8));
            b[at..at + 8].copy_from_slice(&v.to_le_bytes());
            rehashed(b)
        }
    });
    let strategy = prop_oneof![edit_header, table_edit, mutated_bytes(valid.clone()), mutated_bytes(valid).prop_map(rehashed)];
    fuzz(cases, strategy, Vec::len, |bytes| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.field");
        std::fs::write(&path, bytes).unwrap();
        if let Ok(mut reader) = reflectrig::field::file::Reader::open(&path) {
            let _ = reader.read_all();
        }
    });
}

#[test]
fn fuzz_field_file() {
    field(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_field_file_long() {
    field(10_000);
}

fn light_specs(cases: u32) {
    let kind = prop_oneof![Just("dir"), Just("sliver"), Just("sliver-anim"), Just("env"), Just("point")];
    let strategy = prop_oneof![(kind, extreme(), extreme()).prop_map(|(k, a, b)| format!("{k}:{a}:{b}")), "[ -~]{0,20}"];
    fuzz(cases, strategy, String::len, |spec| {
        if let Ok(light) = spec.parse::<reflectrig::relight::LightSpec>() {
            if !matches!(light, reflectrig::relight::LightSpec::Env { .. }) {
                let lightings = light.lightings().unwrap();
                let grid = reflectrig_core::sphere::LatLong { cols: 16, rows: 4 };
                for l in lightings.iter().take(3) {
                    assert!(l.on_grid(&grid).iter().flatten().all(|v| v.is_finite()), "{spec}");
                }
            }
        }
    });
}

#[test]
fn fuzz_light_spec() {
    light_specs(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_light_spec_long() {
    light_specs(10_000);
}

fn daemon_requests(cases: u32) {
    let path = prop_oneof![Just(serde_json::json!("/abs/x")), Just(serde_json::json!("rel")), Just(serde_json::json!(null)), Just(serde_json::json!(7))];
    let structured = (path.clone(), path.clone(), path, any::<bool>())
        .prop_map(|(c, o, r, d)| serde_json::json!({"config": c, "out": o, "resume": r, "dry_run": d}).to_string());
    let strategy = prop_oneof![structured, "[ -~]{0,60}"];
    fuzz(cases, strategy, String::len, |body| {
        if let Ok(r) = serde_json::from_str::<reflectrig::daemon::StartRequest>(body) {
            let _ = reflectrig::jobs::capture::CaptureSpec::from_options(r.config, r.out, r.resume, r.dry_run, r.verify);
        }
    });
}

#[test]
fn fuzz_daemon_request() {
    daemon_requests(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_daemon_request_long() {
    daemon_requests(10_000);
}

/// Replies a device might send: protocol lines, pushes, garbage, long lines.
fn replies() -> impl Strategy<Value = Vec<u8>> {
    let line = prop_oneof![
        Just(b"ok\r\n".to_vec()),
        Just(b"error:9\r\n".to_vec()),
        Just(b"ALARM:1\r\n".to_vec()),
        Just(b"Grbl 1.1h ['$' for help]\r\n".to_vec()),
        Just(b"<Idle|MPos:90.000,0.000,0.000|FS:0,0>\r\n".to_vec()),
        Just(b"<Alarm|MPos:nan,0,0>\r\n".to_vec()),
        Just(b"<Run|MPos:1e400,0,0>\r\n".to_vec()),
        Just(b"BRACE 40 1.0\n".to_vec()),
        Just(b"BRACE 18446744073709551616 x\n".to_vec()),
        Just(b"OK OFF\n".to_vec()),
        Just(b"ERR 3 broken\n".to_vec()),
        proptest::collection::vec(any::<u8>(), 0..40),
        Just(vec![b'x'; 5000]),
    ];
    proptest::collection::vec(line, 0..12).prop_map(|v| v.concat())
}

fn device_replies(cases: u32) {
    use reflectrig::devices::brace::LineBrace;
    use reflectrig::devices::grbl::{parse_status, Grbl};
    use std::time::Duration;
    use tokio::io::AsyncWriteExt;
    fuzz(cases, replies(), Vec::len, |bytes| {
        for line in String::from_utf8_lossy(bytes).lines() {
            let _ = parse_status(line);
            let _ = reflectrig::devices::gphoto2::parse_shutter(line);
        }
        // The drivers on a wire that answers with these bytes, on a paused clock: each
        // call ends (with a reply or an error) without a panic.
        let runtime = tokio::runtime::Builder::new_current_thread().enable_time().start_paused(true).build().unwrap();
        runtime.block_on(async {
            let (ours, mut theirs) = tokio::io::duplex(1 << 16);
            let _ = theirs.write_all(bytes).await;
            let config = reflectrig::rig::RigConfig::parse(Path::new("fuzz.toml"), &common::sim_small()).unwrap();
            let mut grbl = Grbl::new(ours, Duration::from_millis(50), Duration::from_millis(200), config.turntable.startup);
            let _ = grbl.move_to(90.0).await;
            let _ = grbl.start().await;
            let (ours, mut theirs) = tokio::io::duplex(1 << 16);
            let _ = theirs.write_all(bytes).await;
            let mut brace = LineBrace::new(ours, Duration::from_millis(50), 40);
            let _ = brace.start().await;
            let _ = brace.set(3, 255).await;
            let _ = brace.off().await;
            drop(theirs);
        });
    });
}

#[test]
fn fuzz_grbl_brace_and_gphoto2_replies() {
    device_replies(256);
}

#[test]
#[ignore = "10,000 cases: run with --ignored"]
fn fuzz_grbl_brace_and_gphoto2_replies_long() {
    device_replies(10_000);
}
