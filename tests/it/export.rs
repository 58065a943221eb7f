//! The RTI exports read back by decoders written here from `../shared/rti-formats.md`
//! (not from the writers): `.rti` (HSH), the web folder, `.lp`; the camera frame they
//! share, checked against the simulator's own image geometry; bad requests refused.

use crate::common;

use std::path::Path;

use common::{reflectrig, said, sim_small_dataset as dataset};
use reflectrig::dataset::read::Captured;
use reflectrig::export::fit::{fit_each, Basis, Lights};

/// The hemispherical harmonics as the page gives them, with RTIViewer's horizon clamp.
fn hsh(l: [f64; 3]) -> [f64; 9] {
    use std::f64::consts::PI;
    let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
    let l = l.map(|v| v / n);
    let mut phi = l[1].atan2(l[0]);
    if phi < 0.0 {
        phi += 2.0 * PI;
    }
    let theta = l[2].acos().min(PI / 2.0 - 0.04);
    let c = theta.cos();
    let s = (c - c * c).sqrt();
    [
        1.0 / (2.0 * PI).sqrt(),
        (6.0 / PI).sqrt() * phi.cos() * s,
        (3.0 / (2.0 * PI)).sqrt() * (2.0 * c - 1.0),
        (6.0 / PI).sqrt() * phi.sin() * s,
        (30.0 / PI).sqrt() * (2.0 * phi).cos() * (c * c - c),
        (30.0 / PI).sqrt() * phi.cos() * (2.0 * c - 1.0) * s,
        (5.0 / (2.0 * PI)).sqrt() * (6.0 * c * c - 6.0 * c + 1.0),
        (30.0 / PI).sqrt() * phi.sin() * (2.0 * c - 1.0) * s,
        (30.0 / PI).sqrt() * (2.0 * phi).sin() * (c * c - c),
    ]
}

/// A decoded `.rti`: `coefficients[((y · width + x) · 3 + channel) · terms + k]`, and each
/// term's quantisation step.
struct Rti {
    width: usize,
    height: usize,
    terms: usize,
    coefficients: Vec<f64>,
    step: Vec<f64>,
}

impl Rti {
    fn decode(bytes: &[u8]) -> Rti {
        let mut at = 0;
        let mut lines = Vec::new();
        while lines.len() < 3 {
            let end = at + bytes[at..].iter().position(|&b| b == b'\n').unwrap();
            let line = std::str::from_utf8(&bytes[at..end]).unwrap().to_string();
            at = end + 1;
            if !line.starts_with('#') {
                lines.push(line);
            }
        }
        assert_eq!(lines[0], "3", "RTI type");
        let size: Vec<usize> = lines[1].split_whitespace().map(|v| v.parse().unwrap()).collect();
        let basis: Vec<usize> = lines[2].split_whitespace().map(|v| v.parse().unwrap()).collect();
        assert_eq!((size[2], basis[1], basis[2]), (3, 2, 1));
        let (width, height, terms) = (size[0], size[1], basis[0]);
        let float = |i: usize| f64::from(f32::from_le_bytes(bytes[at + 4 * i..at + 4 * i + 4].try_into().unwrap()));
        let scale: Vec<f64> = (0..terms).map(float).collect();
        let bias: Vec<f64> = (terms..2 * terms).map(float).collect();
        let body = &bytes[at + 8 * terms..];
        assert_eq!(body.len(), width * height * 3 * terms, "one byte per coefficient");
        let coefficients = body.iter().enumerate().map(|(i, &b)| f64::from(b) / 255.0 * scale[i % terms] + bias[i % terms]).collect();
        Rti { width, height, terms, coefficients, step: scale.iter().map(|s| s / 255.0).collect() }
    }

    /// Pixel (x, y from the top), channel c, lit from `l` (camera frame), in 0..1.
    fn relight(&self, x: usize, y: usize, c: usize, l: [f64; 3]) -> f64 {
        let h = hsh(l);
        let at = ((y * self.width + x) * 3 + c) * self.terms;
        (0..self.terms).map(|k| self.coefficients[at + k] * h[k]).sum()
    }
}

/// The fit the exports make, in memory: `[pixel] → [channel][term]` in 0..1.
fn fitted(captured: &Captured, basis: Basis, exposure: f64) -> (std::collections::HashMap<usize, [[f64; 9]; 3]>, Lights) {
    let all: Vec<usize> = (0..captured.manifest.sample.len()).collect();
    let lights = Lights::in_front(captured, &captured.camera_frame().unwrap(), &all);
    let mut fits = std::collections::HashMap::new();
    fit_each(captured, &lights, basis, exposure, &reflectrig::jobs::Silent, |p, f| {
        fits.insert(p, *f);
        Ok(())
    })
    .unwrap();
    (fits, lights)
}

/// The value a line of the export's report gives after `key`.
fn reported(stdout: &str, key: &str) -> f64 {
    let at = stdout.find(key).unwrap_or_else(|| panic!("no `{key}` in {stdout}")) + key.len();
    stdout[at..].split_whitespace().next().unwrap().trim_end_matches(|c: char| !c.is_ascii_digit()).parse().unwrap()
}

const DIRECTIONS: [[f64; 3]; 4] = [[0.0, 0.0, 1.0], [0.6, 0.2, 0.77], [-0.5, 0.5, 0.707], [0.1, -0.9, 0.42]];

#[test]
fn an_rti_file_decodes_to_its_fit_within_a_quantisation_step_at_any_light() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset();
    let out = dir.path().join("object.rti");
    let o = reflectrig(&["export", data.to_str().unwrap(), "--format", "rti", "--exposure", "0.25", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let bytes = std::fs::read(&out).unwrap();
    assert!(bytes.starts_with(b"#HSH1.2\n3\n48 36 3\n9 2 1\n"), "{:?}", String::from_utf8_lossy(&bytes[..30]));
    let rti = Rti::decode(&bytes);
    assert_eq!((rti.width, rti.height, rti.terms), (48, 36, 9));
    let captured = Captured::open(data).unwrap();
    let (fits, _) = fitted(&captured, Basis::Hsh { terms: 9 }, 0.25);
    let mut worst = 0f64;
    for (&p, fit) in &fits {
        let (x, y) = (p % rti.width, p / rti.width);
        for l in DIRECTIONS {
            let h = hsh(l);
            for (c, channel) in fit.iter().enumerate() {
                let want: f64 = (0..9).map(|k| channel[k] * h[k]).sum();
                let bound: f64 = (0..9).map(|k| 0.5 * rti.step[k] * h[k].abs()).sum::<f64>() + 1e-6;
                let got = rti.relight(x, y, c, l);
                assert!((got - want).abs() <= bound, "pixel ({x}, {y}) channel {c} at {l:?}: {got} vs the fit's {want} (bound {bound})");
                worst = worst.max((got - want).abs() / bound);
            }
        }
    }
    // Every object pixel compared (so rows in the wrong order would have failed above),
    // and the bound is not slack: some value sits near half a step from its fit.
    assert!(worst > 0.5 && fits.len() == 872, "{worst} {}", fits.len());
}

#[test]
fn an_rti_file_relights_as_reflectrig_relight_does_within_the_fits_own_error() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset();
    let rti = dir.path().join("object.rti");
    let o = reflectrig(&["export", data.to_str().unwrap(), "--format", "rti", "--exposure", "0.25", "--out", rti.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let fit_rms = reported(&String::from_utf8_lossy(&o.stdout), "RMS ");
    let field = dir.path().join("d.field");
    let o = reflectrig(&["process", data.to_str().unwrap(), "--coeffs", "512", "--precision", "f32", "--out", field.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let rti = Rti::decode(&std::fs::read(&rti).unwrap());
    let captured = Captured::open(data).unwrap();
    let camera = captured.camera_frame().unwrap();
    let object = captured.object_pixels();
    // Lights in front of the camera, given to relight in the object frame.
    for l in [[0.3, 0.2, 0.933], [-0.4, 0.1, 0.911]] {
        let d = camera.object_from_camera(l);
        assert!(d[2] > 0.0, "{d:?} is below the horizon");
        let theta = d[2].acos().to_degrees();
        let phi = d[1].atan2(d[0]).to_degrees().rem_euclid(360.0);
        let relit = dir.path().join(format!("relit-{theta:.0}"));
        let o = reflectrig(&["relight", field.to_str().unwrap(), "--light", &format!("dir:{theta}:{phi}"), "--out", relit.to_str().unwrap()]);
        assert!(o.status.success(), "{}", said(&o));
        let (w, _, frame) = reflectrig_core::image_io::read_exr_rgb(&relit.join("frame_0000.exr"), 1 << 20).unwrap();
        let mut squares = 0f64;
        for &p in &object {
            for (c, &v) in frame[p].iter().enumerate() {
                let shown = f64::from(reflectrig_core::image_io::srgb_encode((f64::from(v) / 0.25) as f32));
                squares += (rti.relight(p % w, p / w, c, l) - shown).powi(2);
            }
        }
        let rms = (squares / (3 * object.len()) as f64).sqrt();
        println!("light {l:?}: .rti against relight, RMS {rms:.4} of white; the fit's own RMS error {fit_rms:.4}");
        assert!(rms <= fit_rms, "light {l:?}: the .rti is {rms:.4} of white from relight, more than its fit's own error {fit_rms:.4}");
    }
}

/// A decoded web folder: `value(plane, x, y, channel)` in 0..1 display units.
struct Web {
    info: serde_json::Value,
    planes: Vec<image::RgbImage>,
}

impl Web {
    fn open(dir: &Path) -> Web {
        let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("info.json")).unwrap()).unwrap();
        let n = info["nplanes"].as_u64().unwrap() as usize;
        let planes = (0..n / 3).map(|j| image::open(dir.join(format!("plane_{j}.jpg"))).unwrap().to_rgb8()).collect();
        Web { info, planes }
    }

    fn coefficient(&self, j: usize, x: usize, y: usize, c: usize) -> f64 {
        let material = &self.info["materials"][0];
        let (scale, bias) = (material["scale"][3 * j + c].as_f64().unwrap(), material["bias"][3 * j + c].as_f64().unwrap());
        let t = f64::from(self.planes[j].get_pixel(x as u32, y as u32)[c]) / 255.0;
        (t - bias) * scale
    }

    fn relight(&self, x: usize, y: usize, c: usize, l: [f64; 3]) -> f64 {
        let basis: Vec<f64> = match self.info["type"].as_str().unwrap() {
            "hsh" => hsh(l).to_vec(),
            "ptm" => vec![1.0, l[0], l[1], l[0] * l[0], l[0] * l[1], l[1] * l[1]],
            other => panic!("type {other}"),
        };
        (0..self.planes.len()).map(|j| self.coefficient(j, x, y, c) * basis[j]).sum()
    }
}

#[test]
fn web_folders_decode_to_their_fit_through_the_jpeg_planes_for_both_bases() {
    let data = dataset();
    let captured = Captured::open(data).unwrap();
    for (basis, fit_basis, planes) in [("hsh", Basis::Hsh { terms: 9 }, 9), ("ptm", Basis::Ptm, 6)] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("web");
        let o = reflectrig(&["export", data.to_str().unwrap(), "--format", "web", "--basis", basis, "--exposure", "0.25", "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{}", said(&o));
        let web = Web::open(&out);
        assert_eq!((web.info["width"].as_u64(), web.info["height"].as_u64()), (Some(48), Some(36)));
        assert_eq!((web.info["format"].as_str(), web.info["colorspace"].as_str(), web.info["type"].as_str()), (Some("jpg"), Some("rgb"), Some(basis)));
        assert_eq!(web.info["nplanes"].as_u64(), Some(3 * planes as u64));
        assert_eq!(web.planes.len(), planes);
        let (fits, lights) = fitted(&captured, fit_basis, 0.25);
        assert_eq!(web.info["lights"].as_array().unwrap().len(), 3 * lights.samples.len());
        // Relit through the JPEG planes, the fit comes back to within a few 8-bit steps.
        let (mut sum, mut count, mut worst) = (0f64, 0usize, 0f64);
        for (&p, fit) in &fits {
            for l in DIRECTIONS {
                for (c, channel) in fit.iter().enumerate() {
                    let want: f64 = match fit_basis {
                        Basis::Hsh { .. } => (0..9).map(|k| channel[k] * hsh(l)[k]).sum(),
                        // The fit's own order: a², b², ab, a, b, 1.
                        Basis::Ptm => {
                            let (a, b) = (l[0], l[1]);
                            [a * a, b * b, a * b, a, b, 1.0].iter().zip(channel).map(|(h, v)| h * v).sum()
                        }
                    };
                    let e = (web.relight(p % 48, p / 48, c, l) - want).abs();
                    sum += e;
                    count += 1;
                    worst = worst.max(e);
                }
            }
        }
        let mean = sum / count as f64;
        println!("{basis} web folder against its fit: mean {mean:.4}, worst {worst:.4} of white");
        // JPEG's chroma subsampling costs a few steps at this size; a wrong plane order,
        // scale or bias costs far more.
        assert!(mean < 8.0 / 255.0, "{basis}: mean error {mean} of white through the planes");
    }
}

#[test]
fn a_tiled_web_folder_has_a_deep_zoom_pyramid_per_plane_down_to_one_pixel() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("web");
    let o = reflectrig(&["export", dataset().to_str().unwrap(), "--format", "web", "--tiles", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    for j in 0..9 {
        let dzi = std::fs::read_to_string(out.join(format!("plane_{j}.dzi"))).unwrap();
        assert!(dzi.contains("TileSize=\"254\"") && dzi.contains("Overlap=\"1\"") && dzi.contains("Width=\"48\" Height=\"36\""), "{dzi}");
        // 48 → 24 → 12 → 6 → 3 → 2 → 1: levels 0..=6, one tile each at this size.
        let top = image::open(out.join(format!("plane_{j}_files/6/0_0.jpg"))).unwrap();
        assert_eq!((top.width(), top.height()), (48, 36));
        let one = image::open(out.join(format!("plane_{j}_files/0/0_0.jpg"))).unwrap();
        assert_eq!((one.width(), one.height()), (1, 1));
        assert!(!out.join(format!("plane_{j}.jpg")).exists());
    }
}

/// The number of the manifest's samples whose light is behind the image plane, from the
/// config's camera direction (computed here, not by the exporter).
fn behind(captured: &Captured, samples: &[usize]) -> usize {
    let (az, el) = (0f64, 35f64.to_radians());
    let camera = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
    samples.iter().filter(|&&s| captured.manifest.sample[s].direction.iter().zip(camera).map(|(a, b)| a * b).sum::<f64>() <= 0.0).count()
}

#[test]
fn an_lp_export_of_the_regular_subset_lists_its_lights_in_front_and_counts_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset();
    let out = dir.path().join("lp");
    let o = reflectrig(&["export", data.to_str().unwrap(), "--format", "lp", "--subset", "320", "--images", "png16", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let captured = Captured::open(data).unwrap();
    let subset = reflectrig::jobs::eval::Subset::Regular(320).indices(&captured).unwrap();
    let left_out = behind(&captured, &subset);
    assert!(left_out > 0 && left_out < 320);
    let text = std::fs::read_to_string(out.join("lights.lp")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0].parse::<usize>().unwrap(), 320 - left_out);
    assert_eq!(lines.len(), 1 + 320 - left_out);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains(&format!("{left_out} behind the image plane left out")), "{stdout}");
    for line in &lines[1..] {
        let words: Vec<&str> = line.split_whitespace().collect();
        let l: Vec<f64> = words[1..].iter().map(|v| v.parse().unwrap()).collect();
        assert!(l[2] > 0.0 && (l.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-9, "{line}");
        let img = image::open(out.join(words[0])).unwrap();
        assert_eq!((img.width(), img.height(), img.color()), (48, 36, image::ColorType::Rgb16));
    }
}

#[test]
fn an_lp_export_imports_back_to_the_same_samples_in_the_camera_frame() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset();
    let out = dir.path().join("lp");
    let o = reflectrig(&["export", data.to_str().unwrap(), "--format", "lp", "--subset", "every:16", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let back = dir.path().join("back");
    let o = reflectrig(&["import", "--lp", out.join("lights.lp").to_str().unwrap(), "--out", back.to_str().unwrap()]);
    assert!(o.status.success(), "{}", said(&o));
    let original = Captured::open(data).unwrap();
    let imported = Captured::open(&back).unwrap();
    let camera = original.camera_frame().unwrap();
    let front: Vec<usize> =
        (0..original.manifest.sample.len()).step_by(16).filter(|&s| camera.camera_from_object(original.manifest.sample[s].direction)[2] > 0.0).collect();
    assert_eq!(imported.manifest.sample.len(), front.len());
    let pixels = original.object_pixels();
    let a = original.stack(&pixels).unwrap().select(&front);
    let b = imported.stack(&pixels).unwrap();
    for (i, &s) in front.iter().enumerate() {
        let l = camera.camera_from_object(original.manifest.sample[s].direction);
        let d = imported.manifest.sample[i].direction;
        assert!((0..3).all(|k| (l[k] - d[k]).abs() < 1e-12), "sample {s}: {l:?} vs {d:?}");
    }
    assert_eq!(a.values, b.values, "EXR images carry the samples unchanged");
}

#[test]
fn image_right_and_up_of_the_exports_are_where_the_simulator_draws_them() {
    use reflectrig_sim::optics::Optics;
    let config = reflectrig_sim::config::SimConfig::parse(&common::sim_small()).unwrap().unwrap();
    let optics = Optics::new(&config);
    let view = &optics.view;
    let captured = Captured::open(dataset()).unwrap();
    let camera = captured.camera_frame().unwrap();
    // Where the view's surface points move from one column, and one row, to the next,
    // with the part along the view ray taken out: the image's right and down.
    let (mut right, mut down) = ([0f64; 3], [0f64; 3]);
    for y in 0..view.height - 1 {
        for x in 0..view.width - 1 {
            let at = |x: usize, y: usize| view.surfaces[y * view.width + x].map(|s| s.point);
            if let (Some(p), Some(r), Some(d)) = (at(x, y), at(x + 1, y), at(x, y + 1)) {
                for k in 0..3 {
                    right[k] += r[k] - p[k];
                    down[k] += d[k] - p[k];
                }
            }
        }
    }
    let c = view.camera;
    let flat = |v: [f64; 3]| {
        let along: f64 = (0..3).map(|k| v[k] * c[k]).sum();
        let w: [f64; 3] = std::array::from_fn(|k| v[k] - along * c[k]);
        let n = w.iter().map(|x| x * x).sum::<f64>().sqrt();
        w.map(|x| x / n)
    };
    let right = camera.camera_from_object(flat(right));
    let up = camera.camera_from_object(flat(down).map(|v| -v));
    assert!(right[0] > 0.999, "image right is {right:?} in the export's frame");
    assert!(up[1] > 0.999, "image up is {up:?} in the export's frame");
    let toward = camera.camera_from_object(c);
    assert!(toward[2] > 0.999999, "{toward:?}");
}

#[test]
fn bad_export_requests_are_refused_with_the_reason_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset().to_str().unwrap();
    let at = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    for (args, reason) in [
        (vec!["--format", "rti", "--terms", "16"], "no common viewer"),
        (vec!["--format", "web", "--terms", "4"], "evaluate 9 HSH terms"),
        (vec!["--format", "ptm", "--terms", "9"], "six fixed terms"),
        (vec!["--format", "rti", "--tiles"], "--tiles is for --format web"),
        (vec!["--format", "lp", "--basis", "hsh"], "--basis is for --format web"),
        (vec!["--format", "web", "--subset", "999"], "--subset 320"),
    ] {
        let out = at("out");
        let mut all = vec!["export", data];
        all.extend(&args);
        all.extend(["--out", &out]);
        let o = reflectrig(&all);
        assert!(!o.status.success(), "{args:?} was accepted");
        assert!(said(&o).contains(reason), "{args:?}: {}", said(&o));
        assert!(!Path::new(&out).exists(), "{args:?} wrote {out}");
    }
    // A non-empty folder is kept unless --force; with it, replaced whole.
    let out = at("kept");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(Path::new(&out).join("mine.txt"), "a user's file").unwrap();
    let o = reflectrig(&["export", data, "--format", "lp", "--subset", "every:64", "--out", &out]);
    assert!(!o.status.success() && said(&o).contains("--force"), "{}", said(&o));
    assert!(Path::new(&out).join("mine.txt").is_file());
    let o = reflectrig(&["export", data, "--format", "lp", "--subset", "every:64", "--images", "jpg", "--force", "--out", &out]);
    assert!(o.status.success(), "{}", said(&o));
    assert!(!Path::new(&out).join("mine.txt").exists() && Path::new(&out).join("lights.lp").is_file());
    let first = std::fs::read_to_string(Path::new(&out).join("lights.lp")).unwrap().lines().nth(1).unwrap().split_whitespace().next().unwrap().to_string();
    let jpg = image::open(Path::new(&out).join(&first)).unwrap();
    assert_eq!((first.ends_with(".jpg"), jpg.width(), jpg.height()), (true, 48, 36));
    // Nothing staged is left beside the outputs.
    let left: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| n.starts_with('.')).collect();
    assert!(left.is_empty(), "{left:?}");
}
