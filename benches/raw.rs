//! RAW frames: what the demosaic costs in accuracy, and whether decoding and merging keep
//! up with a real camera.
//!
//! 1. Accuracy, against the simulator's ground truth: `sim.toml`'s scene (256 × 192)
//!    under 40 of the rig's directions, noise-free, mosaicked through the simulated
//!    camera's filters, demosaiced by each method and brought back with the inverse
//!    filters; the relative L2 error over the object's pixels, mean and worst.
//! 2. Speed: a 24-megapixel 5-exposure bracket of DNG files (6000 × 4000, uncompressed,
//!    made here) decoded, merged on the mosaic, demosaiced and colour-converted, then
//!    encoded as the sample EXR, on every core; beside the rig's own readout time for
//!    that bracket (`readout_s` × exposures of `rig-configs/lightstage.toml`, in the same
//!    run), which it must stay under so that the camera never waits for it.
//!
//! `cargo bench --bench raw` (about a minute on 2 cores).

use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;
use reflectrig::capture::demosaic::Demosaic;
use reflectrig::capture::develop::Develop;
use reflectrig::capture::hdr::{self, Sensor};
use reflectrig::devices::raw;
use reflectrig::rig::RigConfig;
use reflectrig_core::colour;
use reflectrig_sim::config::SimConfig;
use reflectrig_sim::scene::PixelClass;
use reflectrig_sim::sensor::{filtered, Frame, CAMERA_FROM_RGB, CFA};

fn configs() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("rig-configs")
}

/// The scene of `sim.toml` under 40 of the rig's lightings, at its own size: point-sampled
/// (`supersample` 1) or averaged over `supersample`² rays per pixel, as a lens's blur
/// spreads an edge.
fn scene(supersample: u32) -> (usize, usize, Vec<PixelClass>, Vec<Vec<[f32; 3]>>) {
    let text = std::fs::read_to_string(configs().join("sim.toml")).expect("sim.toml");
    let mut sim = SimConfig::parse(&text).expect("sim.toml parses").expect("sim.toml has a [simulator]");
    let (w, h) = (sim.width as usize, sim.height as usize);
    let classes = reflectrig_sim::optics::Optics::new(&sim).classes().to_vec();
    sim.width *= supersample;
    sim.height *= supersample;
    let optics = reflectrig_sim::optics::Optics::new(&sim);
    let s = supersample as usize;
    let truths = (0..40u32)
        .map(|k| {
            let mut levels = vec![0u8; sim.lights as usize];
            levels[((k * 7) % sim.lights) as usize] = 255;
            let fine = optics.radiance(f64::from(k % 8) * sim.sweep_deg / 8.0, &levels);
            (0..w * h)
                .map(|p| {
                    let (x, y) = (p % w, p / w);
                    let mut sum = [0f32; 3];
                    for dy in 0..s {
                        for dx in 0..s {
                            let f = fine[(y * s + dy) * w * s + x * s + dx];
                            (0..3).for_each(|c| sum[c] += f[c] / (s * s) as f32);
                        }
                    }
                    sum
                })
                .collect()
        })
        .collect();
    (w, h, classes, truths)
}

fn accuracy(supersample: u32) {
    let (w, h, view_classes, truths) = scene(supersample);
    let object: Vec<usize> = (0..w * h).filter(|&p| view_classes[p] != PixelClass::Background).collect();
    let m = CAMERA_FROM_RGB;
    let inverse = colour::inverse(&colour::from_rows(&m)).expect("the simulated camera's filters invert");
    let how = if supersample == 1 {
        "point-sampled, as the simulator renders".to_string()
    } else {
        format!("{supersample} × {supersample} rays per pixel, as a lens blurs an edge")
    };
    println!("demosaic error on the noise-free scene of sim.toml ({w} × {h}, {} object pixels, 40 directions, {how}):", object.len());
    let classes = [("all", None), ("diffuse", Some(PixelClass::Diffuse)), ("shadowed", Some(PixelClass::Shadowed)), ("specular", Some(PixelClass::Specular))];
    for d in Demosaic::ALL {
        let t = Instant::now();
        let developed: Vec<Vec<[f64; 3]>> = truths
            .iter()
            .map(|truth| {
                let mosaic: Vec<f32> = (0..w * h).map(|p| filtered(truth[p].map(f64::from), p / w, p % w) as f32).collect();
                let camera = d.run(&mosaic, w, h, CFA);
                (0..w * h).map(|p| [0, 1, 2].map(|c| (0..3).map(|k| inverse[(c, k)] * f64::from(camera[3 * p + k])).sum::<f64>())).collect()
            })
            .collect();
        let seconds = t.elapsed().as_secs_f64();
        let mut line = format!("  {:<15}", d.name());
        for (name, class) in classes {
            let pixels: Vec<usize> = object.iter().copied().filter(|&p| class.is_none_or(|c| view_classes[p] == c)).collect();
            let errors: Vec<f64> = truths
                .iter()
                .zip(&developed)
                .map(|(truth, got)| {
                    let (mut diff, mut norm) = (0.0, 0.0);
                    for &p in &pixels {
                        for c in 0..3 {
                            diff += (got[p][c] - f64::from(truth[p][c])).powi(2);
                            norm += f64::from(truth[p][c]).powi(2);
                        }
                    }
                    (diff / norm.max(f64::MIN_POSITIVE)).sqrt()
                })
                .collect();
            let mean = errors.iter().sum::<f64>() / errors.len() as f64;
            line += &format!("  {name} {:6.2} %", 100.0 * mean);
        }
        println!("{line}   (mean relative L2 over the 40 directions; {seconds:.2} s)");
    }
}

fn speed() {
    let config = RigConfig::load(&configs().join("lightstage.toml")).expect("lightstage.toml");
    let exposures: Vec<f64> = config.camera.exposures.iter().map(|t| t.as_secs_f64()).collect();
    let readout = config.camera.readout.as_secs_f64() * exposures.len() as f64;
    let (w, h) = (6000usize, 4000usize);
    let (black, white) = (512u16, 16383u16);
    // A scene of smooth shading with sharp shadow edges, its brightest part clipping in
    // the longest exposures.
    let scene = |x: usize, y: usize| -> f64 {
        let (u, v) = (x as f64 / w as f64, y as f64 / h as f64);
        let shade = 0.5 + 0.5 * (6.0 * u).sin() * (4.0 * v).cos();
        if (x / 500 + y / 500).is_multiple_of(3) {
            0.02 * shade
        } else {
            shade
        }
    };
    let t = Instant::now();
    let files: Vec<Vec<u8>> = exposures
        .iter()
        .map(|&t| {
            let data: Vec<u16> = (0..w * h).into_par_iter().map(|p| (f64::from(black) + 4e4 * t * scene(p % w, p / w)).min(f64::from(white)) as u16).collect();
            let frame = Frame { width: w, height: h, exposure_s: t, data };
            let meta = reflectrig_sim::dng::RawMeta { black_level: black, white_level: white, exposure_s: t, iso: 100, f_number: 8.0 };
            reflectrig_sim::dng::encode(&frame, &meta).expect("the bracket encodes")
        })
        .collect();
    println!("\n24 MP bracket: {} DNG files of {:.0} MB made in {:.1} s", files.len(), files[0].len() as f64 / 1e6, t.elapsed().as_secs_f64());

    let t = Instant::now();
    let frames: Vec<_> = files.into_iter().map(|bytes| raw::decode(Arc::new(bytes), std::path::Path::new("bench.dng")).expect("the bracket decodes")).collect();
    let decode = t.elapsed().as_secs_f64();
    let planned = reflectrig::dataset::PlannedSample {
        index: 0,
        step: 0,
        light: 0,
        table_deg: 0.0,
        direction: [0.0, 0.0, 1.0],
        irradiance: 1.0,
        colour: None,
        file: "samples/0000.exr".into(),
    };
    for d in Demosaic::ALL {
        let sensor = Sensor { black_level: 0.0, saturation_level: 0.0, noise_floor_dn: 6.0, gain: 4e4, develop: Develop { demosaic: d, ..Develop::default() } };
        let t = Instant::now();
        let merged = hdr::merge(&frames, &sensor, [1.0; 3]).expect("the bracket merges");
        let merge = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let used: Vec<f64> = frames.iter().map(|f| f.exposure_s).collect();
        let bytes = reflectrig::dataset::encode_sample(&merged, &planned, &used).expect("the sample encodes");
        let encode = t.elapsed().as_secs_f64();
        let total = decode + merge + encode;
        println!(
            "  {:<15} decode {decode:5.2} s + merge, demosaic, colour {merge:5.2} s + sample EXR {encode:5.2} s ({:.0} MB) = {total:5.2} s  vs  readout {readout:.1} s ({} × {} s): {:.2} × the readout",
            d.name(),
            bytes.len() as f64 / 1e6,
            exposures.len(),
            config.camera.readout.as_secs_f64(),
            total / readout
        );
    }
}

fn main() {
    accuracy(1);
    accuracy(2);
    speed();
}
