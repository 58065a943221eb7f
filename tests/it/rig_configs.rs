//! Rig configs: every shipped file validates, and each way a config can be wrong is caught
//! with an error that names the line and the key, through the library and the CLI alike.

use crate::common;

use std::path::Path;

use reflectrig::rig::{ConfigError, DirectionSet, RigConfig};

use common::{configs_dir, lightstage, reflectrig, sim_small};

/// `text` with the first line starting with `from` replaced by `to`.
fn edit(text: &str, from: &str, to: &str) -> String {
    let mut done = false;
    let out: Vec<String> = text
        .lines()
        .map(|l| {
            if !done && l.starts_with(from) {
                done = true;
                to.to_string()
            } else {
                l.to_string()
            }
        })
        .collect();
    assert!(done, "no line starts with {from:?}");
    out.join("\n") + "\n"
}

fn error_of(text: &str) -> ConfigError {
    match RigConfig::parse(Path::new("test.toml"), text) {
        Ok(_) => panic!("config was accepted:\n{text}"),
        Err(e) => e,
    }
}

#[test]
fn every_shipped_rig_config_validates() {
    let mut n = 0;
    for entry in std::fs::read_dir(configs_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let config = RigConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(DirectionSet::from_config(&config).len(), 1280, "{}", path.display());
            n += 1;
        }
    }
    assert!(n >= 3, "expected lightstage, sim and sim-small; found {n} configs");
}

#[test]
fn shipped_configs_describe_what_their_names_promise() {
    let small = RigConfig::load(&configs_dir().join("sim-small.toml")).unwrap();
    let sim = small.simulator.as_ref().unwrap();
    assert_eq!((sim.width, sim.height, sim.time_scale), (48, 36, 0.0));
    let full = RigConfig::load(&configs_dir().join("sim.toml")).unwrap();
    let sim = full.simulator.as_ref().unwrap();
    assert_eq!((sim.width, sim.height, sim.time_scale), (256, 192, 1.0));
    // Its 50 ms readouts overlap its 50 ms settling: all but the last sample's.
    let time = reflectrig::rig::timing::hardware_time(&full);
    assert!((time.overlapped.as_secs_f64() - 0.05 * 1279.0).abs() < 1e-9, "{:?}", time.overlapped);
    assert_eq!(time.pipelined(), time.total() - time.overlapped);
    let mut one_exposure = full.clone();
    one_exposure.camera.exposures.truncate(1);
    assert_eq!(reflectrig::rig::timing::hardware_time(&one_exposure).overlapped, std::time::Duration::ZERO);
    let stage = RigConfig::load(&configs_dir().join("lightstage.toml")).unwrap();
    assert!(!stage.is_simulated());
    assert!(stage.simulator.is_none());
    assert_eq!(stage.camera.exposures.len(), 5);
}

/// Each broken config: (line to replace, its replacement, key path named, words the message has).
const BROKEN: &[(&str, &str, &str, &str)] = &[
    ("exposures_s", "exposures_s = [0.0005, -1, 0.008]", "camera.exposures_s[1]", "found -1"),
    ("exposures_s", "exposures_s = [0.0, 0.002]", "camera.exposures_s[0]", "from 1e-6"),
    ("exposures_s", "exposures_s = [0.008, 0.002]", "camera.exposures_s[1]", "short to long"),
    ("exposures_s", "exposures_s = [0.002, 0.002]", "camera.exposures_s[1]", "longer than the one before"),
    ("exposures_s", "exposures_s = []", "camera.exposures_s", "at least one exposure"),
    ("exposures_s", "exposures_s = [nan]", "camera.exposures_s[0]", "found nan"),
    ("saturation_level", "saturation_level = 1000", "camera.saturation_level", "above camera.black_level"),
    ("saturation_level", "saturation_level = 70000", "camera.saturation_level", "65535"),
    ("lights", "lights = 39", "rig.lights", "even number"),
    ("lights", "lights = 0", "rig.lights", "even number"),
    ("sweep_deg", "sweep_deg = 360.0", "rig.sweep_deg", "two-sided brace"),
    ("turntable_steps", "turntable_steps = 0", "rig.turntable_steps", "from 1"),
    ("elevation_deg", "elevation_deg = -5.0", "camera.elevation_deg", "above the horizon"),
    ("blocked_radius_deg", "blocked_radius_deg = 50.0", "camera.blocked_radius_deg", "[0, 45)"),
    ("gain", "gain = 0.0", "camera.gain", "> 0"),
    ("gain", "gain = 1e-35", "camera.gain", "samples outside 1e-30 to 1e30"),
    ("gain", "gain = 1e40", "camera.gain", "samples outside 1e-30 to 1e30"),
    ("reply_timeout_s", "reply_timeout_s = -2.0", "turntable.reply_timeout_s", "timeout"),
    ("baud", "baud = 7", "turntable.baud", "baud rate"),
    ("port", "port = \"\"", "turntable.port", "serial port path"),
    ("settle_s", "settle_s = -0.1", "brace.settle_s", "from 0 to 86400"),
    ("protocol = \"line\"", "protocol = \"dmx\"", "brace.protocol", "enttec-dmx"),
    ("backend", "backend = \"webcam\"", "camera.backend", "gphoto2"),
    ("method", "method = \"spline\"", "processing.method", "mba"),
    ("basis", "basis = \"db4\"", "processing.basis", "cdf97"),
    ("threshold", "threshold = 1.5", "processing.threshold", "(0, 1)"),
    ("threshold", "threshold = 0.002\ncoeffs = 256", "processing.threshold", "one of coeffs or threshold"),
    ("basis", "runner = \"pbs\"\nbasis = \"cdf97\"", "processing.runner", "\"local\" or \"slurm\""),
    ("basis", "shards = 3\nbasis = \"cdf97\"", "processing.shards", "only with runner = \"slurm\""),
    ("basis", "shards = 0\nrunner = \"slurm\"\nbasis = \"cdf97\"", "processing.shards", "from 1 to 1000"),
    ("basis", "partition = \"a b\"\nrunner = \"slurm\"\nbasis = \"cdf97\"", "processing.partition", "a Slurm name"),
    ("time_scale", "time_scale = -1.0", "simulator.time_scale", "≥ 0"),
    ("width", "width = 0", "simulator.width", "image width"),
    ("width", "table_start_deg = 1e9\nwidth = 48", "simulator.table_start_deg", "from -360 to 360"),
    ("electrons_per_dn", "electrons_per_dn = 1e-300", "simulator.electrons_per_dn", "at least 1e-6"),
    ("width", "gain = 1e300\nwidth = 48", "simulator.gain", "at most 1e30"),
    ("scene", "scene = \"teapot\"", "simulator.scene", "spheres"),
    ("black_level", "blak_level = 1024", "camera.blak_level", "did you mean `black_level`"),
    ("read_noise_dn", "read_nose_dn = 3.0", "simulator.read_nose_dn", "did you mean `read_noise_dn`"),
    ("[capture]", "[captur]", "captur", "did you mean `capture`"),
    ("baud", "baud = \"fast\"", "turntable.baud", "invalid type"),
];

/// Broken RAW settings, edited into the gphoto2 template (`lightstage.toml`), and those
/// that a simulated camera refuses.
const BROKEN_RAW: &[(&str, &str, &str, &str)] = &[
    ("demosaic", "demosaic = \"ahd\"", "camera.demosaic", "\"hamilton-adams\""),
    ("format", "format = \"jpeg\"", "camera.format", "\"raw\", \"tiff\" or \"png\""),
    ("# color_matrix", "color_matrix = [1.0, 2.0]", "camera.color_matrix", "9 finite numbers"),
    ("# color_matrix", "color_matrix = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0]", "camera.color_matrix", "singular"),
    ("# color_matrix", "color_matrix = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]", "camera.color_matrix", "no response to white"),
    ("# white_balance", "white_balance = [2.0, 0.0, 1.5]", "camera.white_balance", "(0, 100]"),
    ("format", "format = \"png\"\nkeep_raw_here", "capture.keep_raw", "only a gphoto2 camera with format = \"raw\""),
];

#[test]
fn each_broken_raw_setting_is_refused_naming_its_line_and_key() {
    for &(from, to, key, words) in BROKEN_RAW {
        let mut text = edit(&lightstage(), from, to);
        if to.contains("keep_raw_here") {
            text = edit(&text.replace("keep_raw_here\n", ""), "keep_raw", "keep_raw = true");
        }
        let message = error_of(&text).to_string();
        assert!(message.contains(&format!(": {key}: ")), "{to:?}: {message}");
        assert!(message.contains(words), "{to:?}: {message}");
    }
    // The simulated camera's frames come in-process: no format, no RAW files to keep.
    let message = error_of(&edit(&sim_small(), "backend", "backend = \"simulated\"\nformat = \"raw\"")).to_string();
    assert!(message.contains("camera.format") && message.contains("no format with the simulated camera"), "{message}");
    let message = error_of(&edit(&sim_small(), "bracketing", "bracketing = \"full\"\nkeep_raw = true")).to_string();
    assert!(message.contains("capture.keep_raw") && message.contains("only a gphoto2 camera"), "{message}");
}

#[test]
fn each_broken_config_is_refused_naming_its_line_and_key() {
    for &(from, to, key, words) in BROKEN {
        let text = edit(&sim_small(), from, to);
        let err = error_of(&text);
        let message = err.to_string();
        assert!(message.contains(&format!(": {key}: ")), "{to:?}: {message}");
        assert!(message.contains(words), "{to:?}: {message}");
        let at = err.location().unwrap_or_else(|| panic!("{to:?}: no location in {message}"));
        let first_line = to.lines().next().unwrap();
        let line = text.lines().position(|l| l == first_line).unwrap() + 1;
        // Unknown and invalid values point at their own line; a missing key at its table.
        assert_eq!(at.line, line, "{to:?}: {message}");
    }
}

#[test]
fn a_simulated_camera_needs_a_simulator_section() {
    let text = sim_small();
    let cut = text.find("[simulator]").unwrap();
    let message = error_of(&text[..cut]).to_string();
    assert!(message.contains("camera.backend") && message.contains("[simulator]"), "{message}");
}

#[test]
fn a_missing_key_names_its_table() {
    let text: String = sim_small().lines().filter(|l| !l.starts_with("gain")).collect::<Vec<_>>().join("\n");
    let err = error_of(&text);
    let message = err.to_string();
    assert!(message.contains("camera.gain: missing"), "{message}");
    let line = text.lines().position(|l| l == "[camera]").unwrap() + 1;
    assert_eq!(err.location().unwrap().line, line);
}

#[test]
fn calibrated_lights_move_their_samples_and_bad_calibrations_are_refused() {
    let base = lightstage();
    let ok = format!("{base}\n[[brace.light]]\nindex = 3\nazimuth_deg = 0.5\nelevation_deg = 16.0\nirradiance = 0.9\n");
    let config = RigConfig::parse(Path::new("t.toml"), &ok).unwrap();
    let light = config.brace.lights[3];
    assert_eq!(light.calibration_entry, Some(0));
    assert_eq!(light.irradiance, 0.9);
    let set = DirectionSet::from_config(&config);
    assert!(!set.is_regular());
    assert_ne!(set.hash(), DirectionSet::nominal(32, 40).hash());
    let el = set.directions()[3][2].asin().to_degrees();
    assert!((el - 16.0).abs() < 1e-9);

    let cases = [
        ("index = 40\nazimuth_deg = 0.0\nelevation_deg = 10.0", "brace.light[0].index", "below 40"),
        ("index = 2\nazimuth_deg = 0.0\nelevation_deg = 0.0", "brace.light[0].elevation_deg", "above the horizon"),
        ("index = 2\nazimuth_deg = 0.0", "brace.light[0].elevation_deg", "both azimuth_deg and elevation_deg"),
        ("index = 2\nirradiance = -1.0", "brace.light[0].irradiance", "> 0"),
        ("index = 5\nazimuth_deg = 0.0\nelevation_deg = 2.25", "brace.light[0]", "same direction"),
        ("index = 2\nbrightness = 3", "brace.light[0].brightness", "expected one of index, azimuth_deg"),
        ("index = 2\nirradiance = 0.9\nelevaton_deg = 3", "brace.light[0].elevaton_deg", "did you mean `elevation_deg`"),
    ];
    for (entry, key, words) in cases {
        let message = error_of(&format!("{base}\n[[brace.light]]\n{entry}\n")).to_string();
        assert!(message.contains(&format!(": {key}: ")) && message.contains(words), "{entry:?}: {message}");
    }
    let twice = format!("{base}\n[[brace.light]]\nindex = 2\nirradiance = 0.9\n[[brace.light]]\nindex = 2\nirradiance = 0.8\n");
    let message = error_of(&twice).to_string();
    assert!(message.contains("brace.light[1].index") && message.contains("at most once"), "{message}");
}

#[test]
fn a_syntax_error_names_its_line() {
    let text = edit(&sim_small(), "[rig]", "[rig");
    let err = error_of(&text);
    assert!(matches!(err, ConfigError::Syntax { .. }), "{err}");
    assert_eq!(err.location().unwrap().line, text.lines().position(|l| l == "[rig").unwrap() + 1);
}

#[test]
fn check_config_summarises_the_small_simulated_rig() {
    let out = reflectrig(&["check-config", configs_dir().join("sim-small.toml").to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    for words in ["1280 (32 turntable steps × 40 lights)", "4 per direction", "48 × 36 pixels", "estimated time", "simulated rig (small)"] {
        assert!(stdout.contains(words), "missing {words:?} in\n{stdout}");
    }
}

#[test]
fn check_config_exits_2_with_line_and_key_for_a_misspelt_key_and_a_negative_exposure() {
    let dir = tempfile::tempdir().unwrap();
    for (name, from, to, expect) in [
        ("typo.toml", "black_level", "blak_level = 1024", "camera.blak_level: unknown key; did you mean `black_level`?"),
        ("negative.toml", "exposures_s", "exposures_s = [-1, 0.002]", "camera.exposures_s[0]: found -1"),
    ] {
        let text = edit(&sim_small(), from, to);
        let path = dir.path().join(name);
        std::fs::write(&path, &text).unwrap();
        let out = reflectrig(&["check-config", path.to_str().unwrap()]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{stderr}");
        let line = text.lines().position(|l| l == to).unwrap() + 1;
        assert!(stderr.contains(&format!("{name}:{line}:")), "{stderr}");
        assert!(stderr.contains(expect), "{stderr}");
        assert!(out.stdout.is_empty());
    }
}

#[test]
fn export_options_that_do_not_fit_the_format_are_bad_input_refused_before_reading() {
    let dir = tempfile::tempdir().unwrap();
    let out_file = dir.path().join("x.rti");
    // The dataset does not exist: the options are refused before it is looked for.
    let out = reflectrig(&["export", "no-such-dataset", "--format", "rti", "--terms", "16", "--out", out_file.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("--terms 16") && stderr.contains("4 or 9"), "{stderr}");
    assert!(!out_file.exists());
    // An unknown format is bad input, refused before anything is read.
    let out = reflectrig(&["export", "no-such-dataset", "--format", "jpeg", "--out", out_file.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("the formats are ptm"));
}

#[test]
fn demo_captures_the_small_simulated_rig_and_says_where_the_dataset_is() {
    let dir = tempfile::tempdir().unwrap();
    let out = reflectrig(&["demo", "--out", dir.path().to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("capture complete") && stdout.contains(&dir.path().join("dataset").display().to_string()), "{stdout}");
    assert_eq!(std::fs::read_dir(dir.path().join("dataset/samples")).unwrap().count(), 1280);
    // The demo goes on to eval and inspect, and says where their pictures are.
    for line in ["method", "mba", "specular", "the chart:", "the contact sheet:"] {
        assert!(stdout.contains(line), "no `{line}` in:\n{stdout}");
    }
    assert!(dir.path().join("e_avg.png").is_file() && dir.path().join("inspect/contact-sheet.png").is_file());

    // The capture's [processing] wrote a field, and the demo relit it.
    for line in ["the field:", "the frames:", "32 frames"] {
        assert!(stdout.contains(line), "no `{line}` in:\n{stdout}");
    }
    let relit = dir.path().join("relit");
    assert!(relit.join("frame_0031.exr").is_file() && relit.join("frame_0031.png").is_file());
    // And exported the object for the RTI viewers: a PTM of 48 × 36 pixels, three blocks
    // of six bytes each; an .rti; a web folder.
    assert!(stdout.contains("object.ptm: PTM_FORMAT_RGB") && stdout.contains("object.rti: universal RTI") && stdout.contains("fit error"), "{stdout}");
    assert!(dir.path().join("object.rti").is_file() && dir.path().join("web/info.json").is_file() && dir.path().join("web/plane_8.jpg").is_file());
    let ptm = std::fs::read(dir.path().join("object.ptm")).unwrap();
    let read = reflectrig::export::ptm::decode(&ptm).unwrap();
    assert_eq!((read.width, read.height), (48, 36));
    let field = dir.path().join("dataset.field");
    let frames = dir.path().join("frames");
    let out = reflectrig(&["relight", field.to_str().unwrap(), "--light", "dir:30:45", "--out", frames.to_str().unwrap()]);
    assert!(out.status.success() && frames.join("frame_0000.exr").is_file(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = reflectrig(&["relight", field.to_str().unwrap(), "--light", "lamp:1", "--out", frames.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("sliver-anim:FRAMES:WIDTH"));
    // A damaged field is refused, never relit: a byte of the last tile's directory.
    let mut bytes = std::fs::read(&field).unwrap();
    let at = reflectrig::field::file::Reader::open(&field).unwrap().table().last().unwrap().0 as usize + 10;
    bytes[at] ^= 0xff;
    let damaged = dir.path().join("damaged.field");
    std::fs::write(&damaged, &bytes).unwrap();
    let out = reflectrig(&["relight", damaged.to_str().unwrap(), "--light", "dir:0:0", "--out", dir.path().join("no").to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let tiles = reflectrig::field::file::Reader::open(&field).unwrap().table().len();
    let said = format!("corrupted (tile {}: its directory: checksum mismatch); write it again", tiles - 1);
    assert!(!out.status.success() && stderr.contains(&said), "{stderr}");

    // Bad input says what is wrong and what to do.
    let dataset = dir.path().join("dataset");
    let out = reflectrig(&["eval", dataset.to_str().unwrap(), "--methods", "spline"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("unknown method `spline`") && stderr.contains("mba"), "{stderr}");
    let out = reflectrig(&["eval", dataset.to_str().unwrap(), "--subset", "100"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("--subset 320"), "{stderr}");
    let out = reflectrig(&["inspect", dataset.to_str().unwrap(), "--pixel", "48,0", "--out", dir.path().join("x").to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("outside the 48×36 image"), "{stderr}");
    std::fs::remove_file(dataset.join("samples/0007.exr")).unwrap();
    let out = reflectrig(&["eval", dataset.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("capture --resume"), "{stderr}");
}
