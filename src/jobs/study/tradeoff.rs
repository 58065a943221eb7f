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
use reflectrig_core::lighting::Lighting;
use reflectrig_core::sphere::LatLong;

use super::compression::truth;
use crate::dataset::read::{Captured, TILE_PIXELS};
use crate::eval::compression::{PerFrame, Scored, Video};
use crate::eval::e_avg;
use crate::eval::tradeoff::{mark_fronts, Row};
use crate::field::file::Precision;
use crate::field::{tile_size, Compressor, Field, Rule, Sparse};
use crate::jobs::eval::whole_k;
use crate::jobs::{JobError, ProgressSink};
use crate::recon::lobe;
use crate::recon::tile::{apply_tiles, pixel_channels, SampleStack};
use crate::recon::{Method, Operator, ReconError, Reconstruction, Target};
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
        match s {
            "all" => Ok(Capture::All),
            "regular" => Ok(Capture::Regular),
            _ => match s.split_once(':') {
                // A step is a u32, as the manifest counts them.
                Some(("steps", k)) => Ok(Capture::Steps(whole_k(s, k, u32::MAX as usize)? as u32)),
                Some(("every", k)) => Ok(Capture::Every(whole_k(s, k, usize::MAX)?)),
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
    /// Whether this capture is a part of the rig's plan (turntable steps × lights), which
    /// a dataset without one (an import) cannot give.
    fn needs_plan(self) -> bool {
        matches!(self, Capture::Steps(_) | Capture::Regular)
    }

    /// The sample indices of this capture of `captured`.
    fn indices(self, captured: &Captured) -> Result<Vec<usize>, JobError> {
        let samples = &captured.manifest.sample;
        use crate::jobs::eval::Subset;
        if self.needs_plan() && crate::jobs::eval::rig_plan(captured).is_none() {
            return Err(JobError::Invalid(format!("--captures {self}: {}; use every:K or all", no_plan(captured))));
        }
        match self {
            Capture::All => Subset::All.indices(captured),
            Capture::Steps(k) => Ok((0..samples.len()).filter(|&i| samples[i].step.is_multiple_of(k)).collect()),
            Capture::Regular => Subset::Regular(samples.len() / 4).indices(captured),
            Capture::Every(k) => Subset::Every(k).indices(captured),
        }
    }
}

/// Why the steps and the regular subset are not there to compare.
fn no_plan(captured: &Captured) -> String {
    let import = if captured.manifest.imported_from().is_some() { " (an import from another rig)" } else { "" };
    format!("needs the rig's plan of turntable steps × lights, which this dataset{import} does not have")
}

/// The captures the study compares unless told: the whole capture, half of its turntable
/// steps, the rig's regular subset (a quarter) and every 4th sample.
pub const DEFAULT_CAPTURES: [Capture; 4] = [Capture::All, Capture::Steps(2), Capture::Regular, Capture::Every(4)];

/// Which captures the study compares.
#[derive(Debug, Clone, PartialEq)]
pub enum Captures {
    /// [`DEFAULT_CAPTURES`], but for those a dataset without the rig's plan (an import)
    /// cannot give, which are skipped and said so.
    Default,
    /// As named: one the dataset cannot give is refused.
    List(Vec<Capture>),
}

impl std::str::FromStr for Captures {
    type Err = String;

    /// A comma-separated list of captures.
    fn from_str(list: &str) -> Result<Captures, String> {
        list.split(',').map(|c| c.trim().parse()).collect::<Result<_, _>>().map(Captures::List)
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
    pub captures: Captures,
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
    /// Object pixels reconstructed, compressed and relit at a time ([`super::CHUNK_PIXELS`]
    /// by default): R on the grid is held for one chunk only, whatever the image size. The
    /// size changes nothing but the timings.
    pub chunk_pixels: usize,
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

/// Pixels per batch of the transform and selection within a chunk: bounds the
/// coefficients held at once.
const TRANSFORM_BATCH: usize = 256;

pub fn tradeoff(spec: &TradeoffSpec, progress: &dyn ProgressSink) -> Result<TradeoffReport, JobError> {
    if spec.captures == Captures::List(Vec::new()) || spec.methods.is_empty() || spec.bases.is_empty() || spec.rules.is_empty() {
        return Err(JobError::Invalid("give at least one capture, method, basis and rule".into()));
    }
    if spec.chunk_pixels == 0 {
        return Err(JobError::Invalid("a chunk of the study holds at least one pixel".into()));
    }
    super::compression::check_sliver(spec.frames, spec.width_deg)?;
    super::super::refuse_output_inside("--out", &spec.dataset, &spec.out)?;
    crate::jobs::check_output_folder(&spec.out)?;
    let captured = Captured::open(&spec.dataset)?;
    let camera = captured.camera_frame()?;
    let mut skipped = Vec::new();
    let captures = match &spec.captures {
        Captures::List(list) => list.clone(),
        Captures::Default => {
            let planned = crate::jobs::eval::rig_plan(&captured).is_some();
            let (kept, left): (Vec<Capture>, Vec<Capture>) = DEFAULT_CAPTURES.into_iter().partition(|c| planned || !c.needs_plan());
            skipped.extend(left.iter().map(|c| format!("{c}: {}", no_plan(&captured))));
            kept
        }
    };
    let subsets: Vec<(Capture, Vec<usize>)> = captures.iter().map(|&c| Ok((c, c.indices(&captured)?))).collect::<Result<_, JobError>>()?;
    let grid = LatLong::RIG;
    let pixels = captured.object_pixels();
    let directions = captured.directions();
    let lightings = LightSpec::SliverAnimation { frames: spec.frames, width_deg: spec.width_deg }.lightings()?;
    let frames: Vec<[Vec<f64>; 3]> = lightings.iter().map(|l| l.on_grid(&grid)).collect();
    let truth = truth(&captured, &lightings);
    if truth.is_none() {
        tracing::warn!("{}: not a simulated capture, so no ground truth; the fronts use E_avg", spec.dataset.display());
    }
    // An import has no rig config: its capture times are not known, which is no fault.
    let config = if captured.manifest.imported_from().is_some() {
        tracing::warn!("no capture times: an import records no rig to time its captures with");
        None
    } else {
        crate::rig::RigConfig::parse(&spec.dataset.join("manifest.toml"), &captured.manifest.config_toml)
            .map_err(|e| tracing::warn!("no capture times: the manifest's config does not load ({e})"))
            .ok()
    };
    let shared = Shared {
        grid,
        bases: spec
            .bases
            .iter()
            .map(|&k| Basis {
                compressors: spec.rules.iter().map(|&r| Compressor::new(k, grid, r)).collect(),
                lights: frames.iter().map(|l| project(k, &grid, l)).collect(),
            })
            .collect(),
        lightings: &lightings,
        lobe_cells: lobe::grid_cells(&grid, camera.camera),
        truth: truth.as_ref().map(|t| &t.video),
        classes: captured.classes.as_deref(),
        width: captured.width,
    };
    let mut rows = Vec::new();
    tracing::info!(
        "{} object pixels, {} at a time, through {} captures × {} methods{} × {} bases × {} rules",
        pixels.len(),
        spec.chunk_pixels,
        subsets.len(),
        spec.methods.len(),
        if spec.lobes { " (each also with lobes)" } else { "" },
        spec.bases.len(),
        spec.rules.len()
    );
    progress.start((subsets.len() * pixels.len()) as u64, "pixels");
    for (capture, subset) in &subsets {
        progress.message(&format!("capture {capture}"));
        let capture_seconds = config.as_ref().map_or(f64::NAN, |c| capture_time(c, &captured, subset));
        // Each method's operators, built once for the capture (with lobes or without), and
        // its runs; a method that cannot run on this subset is skipped, and said why.
        let mut methods = Vec::new();
        let mut runs = Vec::new();
        for method in &spec.methods {
            let reconstruction = method.reconstruction(&camera);
            let from: Vec<[f64; 3]> = subset.iter().map(|&s| directions[s]).collect();
            // Timed: the operator to the grid, which processing builds; not E_avg's.
            let t = Instant::now();
            let on_grid = reconstruction.operator(&from, &Target::Grid(grid));
            let build_seconds = t.elapsed().as_secs_f64();
            let built = on_grid.and_then(|on_grid| Ok((on_grid, e_avg::operator(reconstruction.as_ref(), &directions, subset)?)));
            let names = std::iter::once((reconstruction.name(), false)).chain(spec.lobes.then(|| (format!("{}+lobes", reconstruction.name()), true)));
            match built {
                Ok((on_grid, at_directions)) => {
                    runs.extend(names.map(|(name, lobes)| Run::new(&shared, name, methods.len(), lobes, build_seconds)));
                    methods.push(Operators { reconstruction, on_grid, at_directions });
                }
                Err(e) if e.cannot_take_directions() => skipped.extend(names.map(|(name, _)| format!("{capture} {name}: {e}"))),
                Err(e) => return Err(e.into()),
            }
        }
        for chunk in pixels.chunks(spec.chunk_pixels) {
            let stack = captured.stack(chunk)?;
            let sub = stack.select(subset);
            // The subset's lobes, fitted once for every method with lobes, and the seconds
            // that took, which each of them is charged.
            let lobed = spec.lobes.then(|| {
                let t = Instant::now();
                (e_avg::lobes_off(&stack, subset, camera.camera), t.elapsed().as_secs_f64())
            });
            for run in runs.iter_mut().filter(|r| r.skipped.is_none()) {
                let lobed = lobed.as_ref().filter(|_| run.lobes).map(|(l, s)| (l, *s));
                match run.add(&shared, &methods[run.method], chunk, &stack, &sub, subset, lobed) {
                    Ok(()) => {}
                    Err(e) if e.cannot_take_directions() => run.skipped = Some(format!("{capture} {}: {e}", run.name)),
                    Err(e) => return Err(e.into()),
                }
            }
            progress.advance(chunk.len() as u64);
        }
        for mut run in runs {
            match run.skipped.take() {
                Some(why) => skipped.push(why),
                None => rows.extend(run.rows(&shared, capture, subset.len(), directions.len(), capture_seconds, pixels.len())),
            }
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

/// What every run of the study shares: the bases, the sliver, the lobes' view of the grid
/// and the truth to score against.
struct Shared<'a> {
    grid: LatLong,
    bases: Vec<Basis>,
    lightings: &'a [Lighting],
    /// Each grid cell's direction and weight as the lobes' energy sums them.
    lobe_cells: Vec<(Option<[f64; 3]>, f64)>,
    truth: Option<&'a Video>,
    classes: Option<&'a [u8]>,
    width: usize,
}

/// A method's operators for one capture's subset: to the grid, and to every captured
/// direction (for E_avg).
struct Operators {
    reconstruction: Box<dyn Reconstruction>,
    on_grid: Box<dyn Operator>,
    at_directions: Box<dyn Operator>,
}

/// One method of one capture, with its lobes or without, summed chunk by chunk.
struct Run<'a> {
    name: String,
    /// Which of the capture's [`Operators`].
    method: usize,
    lobes: bool,
    /// Building the operator, reconstructing every chunk and, with lobes, fitting them.
    reconstruct_seconds: f64,
    e_avg: e_avg::Sums,
    /// Per basis: the transform's seconds, and each rule's setting.
    bases: Vec<(f64, Vec<Setting<'a>>)>,
    /// Why a chunk could not be reconstructed, if one could not.
    skipped: Option<String>,
}

/// One row of the study as it sums up.
struct Setting<'a> {
    select_seconds: f64,
    /// Relighting every frame of every chunk, lobes added.
    relight_seconds: f64,
    /// Of the field tiles filled so far.
    bytes: usize,
    /// The pixels of the field tile being filled: its bytes are counted once it is whole
    /// (or at the end), so that they are one field's whatever the chunks.
    tile: Vec<Sparse>,
    /// The relit sliver against the ground truth, if there is one.
    scored: Option<Scored<'a>>,
}

impl<'a> Run<'a> {
    fn new(shared: &Shared<'a>, name: String, method: usize, lobes: bool, build_seconds: f64) -> Run<'a> {
        let setting = || Setting {
            select_seconds: 0.0,
            relight_seconds: 0.0,
            bytes: 0,
            tile: Vec::new(),
            scored: shared.truth.map(|t| Scored::new(shared.width, t, shared.classes)),
        };
        let bases = shared.bases.iter().map(|b| (0.0, b.compressors.iter().map(|_| setting()).collect())).collect();
        Run { name, method, lobes, reconstruct_seconds: build_seconds, e_avg: e_avg::Sums::default(), bases, skipped: None }
    }

    /// The chunk of object pixels `chunk` (image indices), whose samples are `stack` (all
    /// of them) and `sub` (the capture's `subset`), with its lobes and the seconds they
    /// took if this run has lobes.
    #[allow(clippy::too_many_arguments)]
    fn add(
        &mut self,
        shared: &Shared<'a>,
        operators: &Operators,
        chunk: &[usize],
        stack: &SampleStack,
        sub: &SampleStack,
        subset: &[usize],
        lobed: Option<(&(Vec<lobe::Fit>, SampleStack), f64)>,
    ) -> Result<(), ReconError> {
        let grid = shared.grid;
        let t = Instant::now();
        let from = lobed.map_or(sub, |((_, rest), _)| rest);
        let (tiles, _) = apply_tiles(operators.reconstruction.as_ref(), operators.on_grid.as_ref(), from, &Target::Grid(grid), |range, out| {
            pixel_channels(out, range.len(), grid.len())
        })?;
        let grids: Vec<[Vec<f32>; 3]> = tiles.into_iter().flatten().collect();
        self.reconstruct_seconds += t.elapsed().as_secs_f64() + lobed.map_or(0.0, |(_, seconds)| seconds);
        let (errors, _, _) =
            e_avg::pixel_errors_with(operators.reconstruction.as_ref(), operators.at_directions.as_ref(), stack, subset, lobed.map(|(l, _)| l))?;
        self.e_avg.add(&errors, None);
        // With lobes: them by the chunk's pixels, and what they add to each pixel's energy
        // on the grid, which a threshold's allowance counts (as process counts it).
        let (lobes, beyond) = match lobed {
            Some(((fits, _), _)) => {
                let beyond: Vec<f64> =
                    fits.par_iter().zip(&grids).map(|(f, rest)| lobe::energy_added(&f.lobes, |i, c| rest[c][i], &shared.lobe_cells)).collect();
                let within: Vec<usize> = (0..chunk.len()).collect();
                (Some(super::lobes::by_image_pixel(fits, &within)), beyond)
            }
            None => (None, Vec::new()),
        };
        for (basis, (transform_seconds, settings)) in shared.bases.iter().zip(&mut self.bases) {
            let (kept, seconds) = compress(&grids, &basis.compressors, &beyond);
            *transform_seconds += seconds;
            for (setting, (kept, select_seconds)) in settings.iter_mut().zip(kept) {
                setting.select_seconds += select_seconds;
                let mut field = Field::new(kept.len(), 1, Precision::F16);
                kept.iter().for_each(|p| field.push(p));
                setting.tile.extend(kept);
                while setting.tile.len() >= TILE_PIXELS {
                    let rest = setting.tile.split_off(TILE_PIXELS);
                    setting.bytes += tile_size(&setting.tile, Precision::F16);
                    setting.tile = rest;
                }
                let t = Instant::now();
                let mut relit: PerFrame = basis.lights.iter().map(|l| relight(&field, l)).collect();
                if let Some(lobes) = &lobes {
                    relit = super::lobes::add_lobes(relit, lobes, shared.lightings, &grid);
                }
                setting.relight_seconds += t.elapsed().as_secs_f64();
                if let Some(scored) = &mut setting.scored {
                    scored.put(chunk, &relit);
                }
            }
        }
        Ok(())
    }

    /// The run's rows, a basis's rules after another's.
    fn rows(self, shared: &Shared, capture: &Capture, samples: usize, directions: usize, capture_seconds: f64, pixels: usize) -> Vec<Row> {
        let e_avg = self.e_avg.rows("", false, 0.0)[0].e_avg;
        let mut rows = Vec::new();
        for (basis, (transform_seconds, settings)) in shared.bases.iter().zip(self.bases) {
            for (compressor, setting) in basis.compressors.iter().zip(settings) {
                let bytes = setting.bytes + if setting.tile.is_empty() { 0 } else { tile_size(&setting.tile, Precision::F16) };
                let (l2_truth, h1_truth, by_class) = match setting.scored.map(Scored::finish) {
                    Some((all, by_class)) => (all.l2, all.h1, by_class),
                    None => (f64::NAN, f64::NAN, Vec::new()),
                };
                let class = |name: &str| by_class.iter().find(|c| c.class == name && c.pixels > 0).map_or(f64::NAN, |c| c.errors.l2);
                let (rule_name, value) = compressor.rule.describe();
                rows.push(Row {
                    capture: capture.to_string(),
                    samples,
                    held_out: directions.saturating_sub(samples),
                    capture_seconds,
                    method: self.name.clone(),
                    basis: compressor.kernel.name().into(),
                    rule: rule_name.into(),
                    value,
                    pixels_per_second: pixels as f64 / (self.reconstruct_seconds + transform_seconds + setting.select_seconds).max(1e-9),
                    bytes_per_pixel: bytes as f64 / pixels.max(1) as f64,
                    relight_seconds: setting.relight_seconds / basis.lights.len().max(1) as f64,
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
        rows
    }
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
    for (k, chunk) in grids.chunks(TRANSFORM_BATCH).enumerate() {
        let t = Instant::now();
        let coeffs: Vec<[Vec<f32>; 3]> = chunk.par_iter().map(|g| compressors[0].transform(g.clone())).collect();
        transform_seconds += t.elapsed().as_secs_f64();
        let apart = |i: usize| beyond.get(k * TRANSFORM_BATCH + i).copied().unwrap_or(0.0);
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
    crate::jobs::output_folder(out)?;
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
        // Beyond a step's u32 or a count's usize: the range, not a conversion's words.
        assert_eq!("steps:5000000000".parse::<Capture>(), Err("`steps:5000000000`: K is a whole number from 1 to 4294967295".into()));
        assert!("every:99999999999999999999999".parse::<Capture>().is_err_and(|e| e.contains("K is a whole number from 1 to")));
        assert_eq!(parse_rule("threshold:0.002", 16384), Ok(Rule::Threshold(0.002)));
        assert_eq!(parse_rule("coeffs:256", 16384), Ok(Rule::Coeffs(256)));
        for bad in ["threshold:2", "coeffs:0", "k:3", "coeffs"] {
            assert!(parse_rule(bad, 16384).is_err(), "{bad}");
        }
    }
}
