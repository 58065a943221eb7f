//! `study tradeoff`: the chain measured end to end, every choice side by side. For each
//! capture subset (fewer directions: less capture time), each method, basis and rule, it
//! reconstructs, compresses and relights the object, and measures processing speed, bytes,
//! relighting time, E_avg over the captured directions and, for a simulated capture, the
//! relit rotating sliver against the ground truth per pixel class. It writes
//! `tradeoff.csv`/`.json` and three Pareto plots (error against processing time, bytes
//! and capture time) with the front marked; for a simulated capture, also full against
//! adaptive bracketing (`bracketing.csv`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use reflectrig_core::sphere::LatLong;

use super::compression::truth;
use crate::dataset::read::Captured;
use crate::eval::compression::{errors, l2_by_class, video_of, Input};
use crate::eval::e_avg;
use crate::eval::tradeoff::{mark_fronts, Row};
use crate::field::file::Precision;
use crate::field::{Compressor, Field, Rule, Sparse};
use crate::jobs::{JobError, ProgressSink};
use crate::recon::lobe;
use crate::recon::tile::{for_each_tile, pixel_channels};
use crate::recon::{Method, ReconError, Target};
use crate::relight::{project, relight, LightSpec};
use crate::rig::timing::hardware_time;
use crate::wavelet::Kernel;

/// Which of the captured samples a capture would have taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Capture {
    /// Every sample.
    All,
    /// Every light at every K-th turntable step (`steps:2`: 640 of 1280).
    Steps(u32),
    /// The rig's regular subset: every other step and light (320 of 1280).
    Regular,
    /// Every K-th sample in plan order.
    Every(usize),
}

impl std::str::FromStr for Capture {
    type Err = String;

    fn from_str(s: &str) -> Result<Capture, String> {
        let whole = |k: &str| k.parse::<usize>().ok().filter(|&k| k >= 1).ok_or_else(|| format!("`{s}`: K is a whole number ≥ 1"));
        match s {
            "all" => Ok(Capture::All),
            "regular" => Ok(Capture::Regular),
            _ => match s.split_once(':') {
                Some(("steps", k)) => Ok(Capture::Steps(u32::try_from(whole(k)?).map_err(|e| e.to_string())?)),
                Some(("every", k)) => Ok(Capture::Every(whole(k)?)),
                _ => Err(format!("`{s}`: the captures are all, steps:K, regular and every:K")),
            },
        }
    }
}

impl std::fmt::Display for Capture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Capture::All => f.write_str("all"),
            Capture::Steps(k) => write!(f, "steps:{k}"),
            Capture::Regular => f.write_str("regular"),
            Capture::Every(k) => write!(f, "every:{k}"),
        }
    }
}

impl Capture {
    /// The sample indices of this capture of `captured`.
    fn indices(self, captured: &Captured) -> Result<Vec<usize>, JobError> {
        let samples = &captured.manifest.sample;
        use crate::jobs::eval::Subset;
        match self {
            Capture::All => Subset::All.indices(captured),
            Capture::Steps(k) => Ok((0..samples.len()).filter(|&i| samples[i].step.is_multiple_of(k)).collect()),
            Capture::Regular => Subset::Regular(samples.len() / 4).indices(captured).map_err(|_| {
                JobError::Invalid(
                    "--captures regular needs the rig's plan of turntable steps × lights, which this dataset does not have; use every:K or all".into(),
                )
            }),
            Capture::Every(k) => Subset::Every(k).indices(captured),
        }
    }
}

/// A selection rule as the study's `--rules` names it: `threshold:T` or `coeffs:K`.
pub fn parse_rule(s: &str, cells: usize) -> Result<Rule, String> {
    let bad = || format!("`{s}`: a rule is threshold:T (a fraction, 0.002 is 0.2 %) or coeffs:K");
    match s.split_once(':') {
        Some(("threshold", t)) => Rule::from_options(None, Some(t.parse().map_err(|_| bad())?), cells).map_err(|e| e.to_string()),
        Some(("coeffs", k)) => Rule::from_options(Some(k.parse().map_err(|_| bad())?), None, cells).map_err(|e| e.to_string()),
        _ => Err(bad()),
    }
}

#[derive(Debug, Clone)]
pub struct TradeoffSpec {
    pub dataset: PathBuf,
    pub captures: Vec<Capture>,
    pub methods: Vec<Method>,
    pub bases: Vec<Kernel>,
    pub rules: Vec<Rule>,
    /// Frames of the rotating sliver.
    pub frames: usize,
    /// The sliver's width in degrees.
    pub width_deg: f64,
    /// Also each method with specular lobes (`METHOD+lobes`), as `process --lobes` models
    /// the pixels: the lobes fitted to the capture's samples and taken off, the rest
    /// reconstructed and compressed, the lobes relit analytically.
    pub lobes: bool,
    pub out: PathBuf,
}

/// Full against adaptive bracketing on the dataset's simulated rig (`study bracketing`
/// over every 10th direction): the capture's hardware time and the merged samples' error.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Bracketing {
    pub directions_studied: usize,
    pub full_seconds: f64,
    pub adaptive_seconds: f64,
    /// Relative L2 of the merged samples against the world's exact reflectance.
    pub hdr_full: f64,
    pub hdr_adaptive: f64,
}

/// What the study measured and wrote.
#[derive(Debug, Clone)]
pub struct TradeoffReport {
    pub pixels: usize,
    pub rows: Vec<Row>,
    /// For a simulated capture.
    pub bracketing: Option<Bracketing>,
    /// Settings that could not run, and why (a lattice method on an irregular subset).
    pub skipped: Vec<String>,
    /// Whether the errors are against the simulator's ground truth.
    pub truth: bool,
    pub files: Vec<String>,
}

/// What one basis needs, whatever the capture and the method: each rule's compressor (its
/// synthesis norms) and the sliver's frames projected.
struct Basis {
    compressors: Vec<Compressor>,
    lights: Vec<[Vec<f32>; 3]>,
}

/// Pixels per chunk of the transform and selection: bounds the coefficients held at once.
const CHUNK: usize = 256;

pub fn tradeoff(spec: &TradeoffSpec, progress: &dyn ProgressSink) -> Result<TradeoffReport, JobError> {
    if spec.captures.is_empty() || spec.methods.is_empty() || spec.bases.is_empty() || spec.rules.is_empty() {
        return Err(JobError::Invalid("give at least one capture, method, basis and rule".into()));
    }
    super::compression::check_sliver(spec.frames, spec.width_deg)?;
    super::super::refuse_output_inside(&spec.dataset, &spec.out)?;
    let captured = Captured::open(&spec.dataset)?;
    let camera = captured.camera_frame()?;
    let subsets: Vec<(Capture, Vec<usize>)> = spec.captures.iter().map(|&c| Ok((c, c.indices(&captured)?))).collect::<Result<_, JobError>>()?;
    let grid = LatLong::RIG;
    let pixels = captured.object_pixels();
    let stack = captured.stack(&pixels)?;
    let lightings = LightSpec::SliverAnimation { frames: spec.frames, width_deg: spec.width_deg }.lightings()?;
    let frames: Vec<[Vec<f64>; 3]> = lightings.iter().map(|l| l.on_grid(&grid)).collect();
    let truth = truth(&captured, &lightings);
    if truth.is_none() {
        tracing::warn!("{}: not a simulated capture, so no ground truth; the fronts use E_avg", spec.dataset.display());
    }
    let config = crate::rig::RigConfig::parse(&spec.dataset.join("manifest.toml"), &captured.manifest.config_toml)
        .map_err(|e| tracing::warn!("no capture times: the manifest's config does not load ({e})"))
        .ok();
    let bases: Vec<Basis> = spec
        .bases
        .iter()
        .map(|&k| Basis {
            compressors: spec.rules.iter().map(|&r| Compressor::new(k, grid, r)).collect(),
            lights: frames.iter().map(|l| project(k, &grid, l)).collect(),
        })
        .collect();
    let mut rows = Vec::new();
    let mut skipped = Vec::new();
    progress.start((subsets.len() * spec.methods.len()) as u64, "capture × method");
    for (capture, subset) in &subsets {
        let capture_seconds = config.as_ref().map_or(f64::NAN, |c| capture_time(c, &captured, subset));
        let sub = stack.select(subset);
        // The subset's lobes, fitted once for every method with lobes, and the seconds that
        // took, which each of them is charged.
        let fitted = spec.lobes.then(|| {
            let t = Instant::now();
            (e_avg::lobes_off(&stack, subset, camera.camera), t.elapsed().as_secs_f64())
        });
        for (method, lobes) in spec.methods.iter().flat_map(|m| std::iter::once((m, false)).chain(spec.lobes.then_some((m, true)))) {
            let reconstruction = method.reconstruction(&camera);
            let name = if lobes { format!("{}+lobes", reconstruction.name()) } else { reconstruction.name() };
            progress.message(&format!("{capture} {name}"));
            let t = Instant::now();
            let (lobed, fitting) = match &fitted {
                Some((lobed, seconds)) if lobes => (Some(lobed), *seconds),
                _ => (None, 0.0),
            };
            let from = lobed.map_or(&sub, |(_, rest)| rest);
            let tiles = match for_each_tile(reconstruction.as_ref(), from, &Target::Grid(grid), |range, out| pixel_channels(out, range.len(), grid.len())) {
                Ok((tiles, _)) => tiles,
                Err(e @ (ReconError::Irregular { .. } | ReconError::Undetermined { .. } | ReconError::TooFewSamples { .. })) => {
                    skipped.push(format!("{capture} {name}: {e}"));
                    progress.step();
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            let reconstruct_seconds = t.elapsed().as_secs_f64() + fitting;
            let grids: Vec<[Vec<f32>; 3]> = tiles.into_iter().flatten().collect();
            let operator = e_avg::operator(reconstruction.as_ref(), &stack.directions, subset)?;
            let (pixel_errors, _, _) = e_avg::pixel_errors_with(reconstruction.as_ref(), operator.as_ref(), &stack, subset, lobed)?;
            let e_avg = e_avg::rows("", &pixel_errors, None, 0.0)[0].e_avg;
            let input =
                Input { width: captured.width, height: captured.height, pixels: &pixels, grids: &grids, grid, frames: &frames, truth: None, operator: None };
            // With lobes: them by image pixel, and what they add to each pixel's energy on
            // the grid, which a threshold's allowance counts (as process counts it).
            let (image_lobes, beyond) = match lobed {
                Some((fits, _)) => {
                    let cells = lobe::grid_cells(&grid, camera.camera);
                    let beyond: Vec<f64> = fits.par_iter().zip(&grids).map(|(f, rest)| lobe::energy_added(&f.lobes, |i, c| rest[c][i], &cells)).collect();
                    (Some(super::lobes::by_image_pixel(fits, &pixels)), beyond)
                }
                None => (None, Vec::new()),
            };
            for Basis { compressors, lights } in &bases {
                let (kept, compress_seconds) = compress(&grids, compressors, &beyond);
                for (compressor, (kept, select_seconds)) in compressors.iter().zip(kept) {
                    let mut field = Field::new(pixels.len(), 1, Precision::F16);
                    kept.iter().for_each(|p| field.push(p));
                    let t = Instant::now();
                    let relit: Vec<Vec<[f32; 3]>> = lights.iter().map(|l| relight(&field, l)).collect();
                    let mut relight_seconds = t.elapsed().as_secs_f64();
                    let mut video = (truth.is_some() || image_lobes.is_some()).then(|| video_of(&input, |f, k| relit[f][k]));
                    if let Some(lobes) = &image_lobes {
                        let t = Instant::now();
                        video = video.map(|plain| super::lobes::add_lobes(plain, lobes, &lightings, &grid));
                        relight_seconds += t.elapsed().as_secs_f64();
                    }
                    let relight_seconds = relight_seconds / lights.len() as f64;
                    let (l2_truth, h1_truth, by_class) = match (&truth, &video) {
                        (Some(t), Some(video)) => {
                            let (l2, h1) = errors(video, &t.video, captured.width, captured.height);
                            let by_class = captured.classes.as_ref().map(|c| l2_by_class(video, &t.video, c));
                            (l2, h1, by_class)
                        }
                        _ => (f64::NAN, f64::NAN, None),
                    };
                    let class = |name: &str| by_class.as_ref().and_then(|b| b.iter().find(|(n, _)| *n == name)).map_or(f64::NAN, |(_, e)| *e);
                    let (rule_name, value) = compressor.rule.describe();
                    rows.push(Row {
                        capture: capture.to_string(),
                        samples: subset.len(),
                        held_out: stack.samples() - subset.len(),
                        capture_seconds,
                        method: name.clone(),
                        basis: compressor.kernel.name().into(),
                        rule: rule_name.into(),
                        value,
                        pixels_per_second: pixels.len() as f64 / (reconstruct_seconds + compress_seconds + select_seconds).max(1e-9),
                        bytes_per_pixel: field.bytes_per_pixel(),
                        relight_seconds,
                        e_avg,
                        l2_truth,
                        h1_truth,
                        l2_diffuse: class("diffuse"),
                        l2_shadowed: class("shadowed"),
                        l2_specular: class("specular"),
                        front_time: false,
                        front_bytes: false,
                        front_capture: false,
                    });
                }
            }
            progress.step();
        }
    }
    progress.finish();
    if rows.is_empty() {
        return Err(JobError::Invalid(format!("no setting could run on this dataset: {}", skipped.join("; "))));
    }
    mark_fronts(&mut rows);
    let mut files = write(&spec.out, &rows)?;
    let bracketing = config.as_ref().filter(|c| c.is_simulated()).and_then(|_| bracketing(&captured, &spec.out));
    if let Some(b) = &bracketing {
        let csv =
            format!("bracket,hardware_seconds,hdr_l2_truth\nfull,{},{}\nadaptive,{},{}\n", b.full_seconds, b.hdr_full, b.adaptive_seconds, b.hdr_adaptive);
        std::fs::write(spec.out.join("bracketing.csv"), csv).map_err(JobError::write(&spec.out.join("bracketing.csv")))?;
        files.push("bracketing.csv".into());
    }
    Ok(TradeoffReport { pixels: pixels.len(), rows, bracketing, skipped, truth: truth.is_some(), files })
}

/// Full against adaptive bracketing of the dataset's simulated rig, from its config
/// snapshot (written beside the study's files while it runs); None, said in the log, when
/// the rig cannot be simulated here.
#[cfg(feature = "simulated-rig")]
fn bracketing(captured: &Captured, out: &Path) -> Option<Bracketing> {
    use super::bracketing::{bracketing, BracketingSpec};
    let config = out.join(".tradeoff-rig.toml");
    let run = || -> Result<Bracketing, JobError> {
        std::fs::write(&config, &captured.manifest.config_toml).map_err(JobError::write(&config))?;
        let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().map_err(JobError::write(&config))?;
        let r = runtime.block_on(bracketing(&BracketingSpec { config: config.clone(), every: 10 }))?;
        Ok(Bracketing {
            directions_studied: r.studied,
            full_seconds: r.hardware_full.as_secs_f64(),
            adaptive_seconds: r.hardware_adaptive.as_secs_f64(),
            hdr_full: r.hdr_full,
            hdr_adaptive: r.hdr_adaptive,
        })
    };
    let result = run();
    let _ = std::fs::remove_file(&config);
    result.map_err(|e| tracing::warn!("no bracketing comparison: {e}")).ok()
}

#[cfg(not(feature = "simulated-rig"))]
fn bracketing(_: &Captured, _: &Path) -> Option<Bracketing> {
    None
}

/// The hardware time of capturing only `subset`: the rig's timing model (every part one
/// after another, as `study bracketing` gives it) with as many turntable steps as the
/// subset visits and its samples spread evenly over them.
fn capture_time(config: &crate::rig::RigConfig, captured: &Captured, subset: &[usize]) -> f64 {
    let mut steps: Vec<u32> = subset.iter().map(|&i| captured.manifest.sample[i].step).collect();
    steps.sort_unstable();
    steps.dedup();
    let mut config = config.clone();
    config.rig.turntable_steps = steps.len().max(1) as u32;
    config.rig.lights = (subset.len() / steps.len().max(1)).max(1) as u32;
    hardware_time(&config).total().as_secs_f64()
}

/// Every pixel's kept coefficients under each compressor's rule (all of one basis), a chunk
/// of pixels at a time, with each rule's selection seconds and the transform's seconds.
/// `beyond` is each pixel's energy kept apart (its lobes'), or empty for none.
fn compress(grids: &[[Vec<f32>; 3]], compressors: &[Compressor], beyond: &[f64]) -> (Vec<(Vec<Sparse>, f64)>, f64) {
    let mut kept: Vec<(Vec<Sparse>, f64)> = compressors.iter().map(|_| (Vec::with_capacity(grids.len()), 0.0)).collect();
    let mut transform_seconds = 0.0;
    for (k, chunk) in grids.chunks(CHUNK).enumerate() {
        let t = Instant::now();
        let coeffs: Vec<[Vec<f32>; 3]> = chunk.par_iter().map(|g| compressors[0].transform(g.clone())).collect();
        transform_seconds += t.elapsed().as_secs_f64();
        let apart = |i: usize| beyond.get(k * CHUNK + i).copied().unwrap_or(0.0);
        for (compressor, (out, seconds)) in compressors.iter().zip(&mut kept) {
            let t = Instant::now();
            out.extend(coeffs.par_iter().enumerate().map(|(i, c)| compressor.select_beyond(c, apart(i))).collect::<Vec<_>>());
            *seconds += t.elapsed().as_secs_f64();
        }
    }
    (kept, transform_seconds)
}

/// The CSV, the JSON and the three Pareto plots; returns their names.
fn write(out: &Path, rows: &[Row]) -> Result<Vec<String>, JobError> {
    std::fs::create_dir_all(out).map_err(JobError::write(out))?;
    let put = |name: &str, text: String| std::fs::write(out.join(name), text).map_err(JobError::write(&out.join(name)));
    let mut csv = String::from(
        "capture,samples,held_out,capture_seconds,method,basis,rule,value,pixels_per_second,bytes_per_pixel,relight_seconds,e_avg,l2_truth,h1_truth,l2_diffuse,l2_shadowed,l2_specular,front_time,front_bytes,front_capture\n",
    );
    for r in rows {
        csv += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.capture,
            r.samples,
            r.held_out,
            r.capture_seconds,
            r.method,
            r.basis,
            r.rule,
            r.value,
            r.pixels_per_second,
            r.bytes_per_pixel,
            r.relight_seconds,
            r.e_avg,
            r.l2_truth,
            r.h1_truth,
            r.l2_diffuse,
            r.l2_shadowed,
            r.l2_specular,
            r.front_time,
            r.front_bytes,
            r.front_capture
        );
    }
    put("tradeoff.csv", csv)?;
    let json = serde_json::to_string_pretty(rows).map_err(|e| JobError::Draw(e.to_string()))?;
    put("tradeoff.json", json + "\n")?;
    let error = if rows.iter().any(|r| r.h1_truth.is_finite()) { "H1 error against the truth" } else { "E_avg" };
    let plot = |name: &str, title: String, x_label: &str, x: &dyn Fn(&Row) -> f64, front: &dyn Fn(&Row) -> bool| {
        let points: Vec<(f64, f64)> = rows.iter().map(|r| (x(r), r.error())).collect();
        let marked: Vec<bool> = rows.iter().map(front).collect();
        crate::eval::chart::scatter(&out.join(name), &title, x_label, &points, &marked).map_err(JobError::Draw)
    };
    plot("pareto_time.png", format!("{error} vs processing time"), "seconds per object pixel", &|r| 1.0 / r.pixels_per_second, &|r| r.front_time)?;
    plot("pareto_bytes.png", format!("{error} vs field size"), "bytes per object pixel", &|r| r.bytes_per_pixel, &|r| r.front_bytes)?;
    plot("pareto_capture.png", format!("{error} vs capture time"), "capture seconds", &|r| r.capture_seconds, &|r| r.front_capture)?;
    Ok(["tradeoff.csv", "tradeoff.json", "pareto_time.png", "pareto_bytes.png", "pareto_capture.png"].map(String::from).to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn captures_and_rules_parse_and_bad_ones_say_the_forms() {
        assert_eq!("steps:2".parse::<Capture>(), Ok(Capture::Steps(2)));
        assert_eq!("every:4".parse::<Capture>(), Ok(Capture::Every(4)));
        assert_eq!("regular".parse::<Capture>().map(|c| c.to_string()), Ok("regular".into()));
        for bad in ["steps:0", "every:x", "half", "320"] {
            assert!(bad.parse::<Capture>().is_err(), "{bad}");
        }
        assert_eq!(parse_rule("threshold:0.002", 16384), Ok(Rule::Threshold(0.002)));
        assert_eq!(parse_rule("coeffs:256", 16384), Ok(Rule::Coeffs(256)));
        for bad in ["threshold:2", "coeffs:0", "k:3", "coeffs"] {
            assert!(parse_rule(bad, 16384).is_err(), "{bad}");
        }
    }
}
