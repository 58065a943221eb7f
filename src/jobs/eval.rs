//! `eval`: E_avg of each reconstruction method per pixel class, with a bar chart; and
//! `inspect`: the reconstructed functions of chosen pixels, drawn on the paraboloid disk.

use std::path::{Path, PathBuf};

use super::{JobError, ProgressSink};
use crate::dataset::read::{Bands, Captured, BAND_BUDGET, TILE_PIXELS};
use crate::eval::e_avg::{self, Row};
use crate::eval::{chart, inspect};
use crate::recon::lobe::{self, Fit, Rule as LobeRule};
use crate::recon::{self, Method};
use crate::rig::DirectionSet;

/// The samples a reconstruction is built from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subset {
    /// The rig's regular subset of this many samples (every other azimuth and elevation:
    /// 320 of 1280).
    Regular(usize),
    /// Every sample.
    All,
    /// Every K-th sample, for irregular direction sets.
    Every(usize),
}

/// The K of a subset's name (`every:K`, `steps:K`): a whole number from 1 to `max`.
pub fn whole_k(spec: &str, k: &str, max: usize) -> Result<usize, String> {
    k.parse::<usize>().ok().filter(|k| (1..=max).contains(k)).ok_or_else(|| format!("`{spec}`: K is a whole number from 1 to {max}"))
}

impl std::str::FromStr for Subset {
    type Err = String;

    fn from_str(spec: &str) -> Result<Subset, String> {
        if spec == "all" {
            return Ok(Subset::All);
        }
        if let Some(k) = spec.strip_prefix("every:") {
            return Ok(Subset::Every(whole_k(spec, k, usize::MAX)?));
        }
        spec.parse().map(Subset::Regular).map_err(|_| format!("the subsets are `320`, `all` and `every:K`, got `{spec}`"))
    }
}

impl Subset {
    /// The sample indices of this subset of a dataset.
    pub fn indices(self, captured: &Captured) -> Result<Vec<usize>, JobError> {
        let n = captured.manifest.sample.len();
        let want = match self {
            Subset::All => return Ok((0..n).collect()),
            Subset::Every(k) => return Ok((0..n).step_by(k).collect()),
            Subset::Regular(want) => want,
        };
        let Some((steps, lights)) = rig_plan(captured) else {
            return Err(JobError::Invalid(format!(
                "--subset {want} needs the rig's plan of turntable steps × lights, which this dataset does not have; use --subset {}",
                match suggested_subset(n).as_str() {
                    "all" => "all".to_string(),
                    every => format!("{every} or --subset all"),
                }
            )));
        };
        let sub = DirectionSet::nominal(steps, lights).regular_subset();
        if sub.len() != want {
            return Err(JobError::Invalid(format!("this dataset's regular subset has {} samples, not {want}; use --subset {}", sub.len(), sub.len())));
        }
        Ok(sub)
    }
}

/// The rig's plan of the dataset's samples, (turntable steps, lights), if it has one: a
/// capture's samples are every light at every step, in that order, of a brace with a light
/// on each side; an import's directions come from another rig and have none.
pub fn rig_plan(captured: &Captured) -> Option<(u32, u32)> {
    let samples = &captured.manifest.sample;
    let steps = samples.iter().map(|s| s.step).max().unwrap_or(0) + 1;
    let lights = samples.iter().map(|s| s.light).max().unwrap_or(0) + 1;
    let planned = captured.manifest.imported_from().is_none()
        && steps as usize * lights as usize == samples.len()
        && samples.iter().enumerate().all(|(i, s)| (s.step * lights + s.light) as usize == i)
        && lights % 2 == 0;
    planned.then_some((steps, lights))
}

/// The `--subset` to suggest for a dataset of this many samples with no plan of the rig's
/// (an import): every 4th, or fewer left out where that would leave hsh9 (the most
/// demanding fit that `all` runs on any direction set) fewer than its 9 samples.
pub fn suggested_subset(samples: usize) -> String {
    const LEAST: usize = 9;
    match [4, 3, 2].into_iter().find(|&k| samples.div_ceil(k) >= LEAST) {
        Some(k) => format!("every:{k}"),
        None => "all".to_string(),
    }
}

/// Whether `e` says that a method cannot take these samples, which `--methods all` then
/// skips: a lattice method on irregular directions, a global fit they do not determine, a
/// fit with more terms than samples.
fn cannot_take(e: &recon::ReconError) -> bool {
    matches!(e, recon::ReconError::Irregular { .. } | recon::ReconError::Undetermined { .. } | recon::ReconError::TooFewSamples { .. })
}

/// Which methods `eval` runs: a list, or `all` (which skips, with a warning, the lattice
/// methods that an irregular direction set cannot take).
#[derive(Debug, Clone, PartialEq)]
pub enum Methods {
    All,
    List(Vec<Method>),
}

impl std::str::FromStr for Methods {
    type Err = recon::ReconError;

    fn from_str(list: &str) -> Result<Methods, recon::ReconError> {
        if list.trim() == "all" {
            Ok(Methods::All)
        } else {
            Method::parse_list(list).map(Methods::List)
        }
    }
}

impl Methods {
    pub fn methods(&self) -> Vec<Method> {
        match self {
            Methods::All => recon::ALL.iter().filter_map(|n| n.parse().ok()).collect(),
            Methods::List(list) => list.clone(),
        }
    }
}

#[derive(Debug, Clone)]
pub struct EvalSpec {
    /// The dataset (a capture's folder, or one made by `import`).
    pub dataset: PathBuf,
    pub methods: Methods,
    pub subset: Subset,
    /// Where to write the bar chart (default: `<DATASET>-e_avg.png` beside the dataset).
    pub chart: Option<PathBuf>,
    /// Also each method with specular lobes (`METHOD+lobes`): the lobes fitted to the
    /// subset as `process --lobes` fits them, the rest reconstructed by the method.
    pub lobes: bool,
}

/// What `eval` measured.
#[derive(Debug, Clone)]
pub struct EvalReport {
    /// A row per method and pixel class, methods in the order asked.
    pub rows: Vec<Row>,
    /// Samples reconstructed from, of how many.
    pub from: usize,
    pub of: usize,
    pub chart: PathBuf,
}

pub fn eval(spec: &EvalSpec, progress: &dyn ProgressSink) -> Result<EvalReport, JobError> {
    let methods = spec.methods.methods();
    if let Some(chart) = &spec.chart {
        super::output_file("--chart", chart)?;
        super::refuse_output_inside("--chart", &spec.dataset, chart)?;
    }
    let captured = Captured::open(&spec.dataset)?;
    let sub = spec.subset.indices(&captured)?;
    let pixels = captured.object_pixels();
    if pixels.is_empty() {
        return Err(JobError::Invalid(format!("{}: the class mask marks no pixel as object", spec.dataset.display())));
    }
    // Band by band of the samples, so that memory holds one band whatever the image size;
    // each method's errors are summed as they come.
    let image = captured.width * captured.height;
    let samples = captured.manifest.sample.len();
    let bands = Bands::new(&pixels, image, TILE_PIXELS, 0..image.div_ceil(TILE_PIXELS), samples, BAND_BUDGET);
    tracing::info!("reading {samples} samples of {} pixels in {} band(s)", pixels.len(), bands.bands.len());
    let camera = captured.camera_frame()?;
    let methods: Vec<_> = methods.iter().map(|m| m.reconstruction(&camera)).collect();
    // Each method, then (with `lobes`) the same with lobes seen from the camera.
    let variants: Vec<(usize, Option<[f64; 3]>)> =
        (0..methods.len()).flat_map(|m| std::iter::once((m, None)).chain(spec.lobes.then_some((m, Some(camera.camera))))).collect();
    let name = |&(m, lobes): &(usize, Option<[f64; 3]>)| if lobes.is_some() { format!("{}+lobes", methods[m].name()) } else { methods[m].name() };
    // Per method: its shared operator (the same for every band and for the method with
    // lobes, so built once) and the seconds that took; None if it cannot run here.
    let directions = captured.directions();
    let mut operators: Vec<Option<(Box<dyn recon::Operator>, f64)>> = Vec::with_capacity(methods.len());
    let mut skipped: Vec<String> = Vec::new();
    for method in &methods {
        let t = std::time::Instant::now();
        match e_avg::operator(method.as_ref(), &directions, &sub) {
            Ok(op) => operators.push(Some((op, t.elapsed().as_secs_f64()))),
            // `all` on a calibrated or imported direction set: the lattice methods cannot
            // run (nor global fits the directions do not determine, nor fits with more
            // terms than a small subset has samples), the others can; say so and go on.
            // Asked for by name, it is an error.
            Err(e) if spec.methods == Methods::All && cannot_take(&e) => {
                tracing::warn!("skipping {}: {e}", method.name());
                skipped.push(format!("{}: {e}", method.name()));
                operators.push(None);
            }
            Err(e @ recon::ReconError::TooFewSamples { .. }) => {
                return Err(JobError::Invalid(format!("{e}: --subset leaves {} of the {} samples; give a subset with more", sub.len(), directions.len())))
            }
            Err(e) => return Err(e.into()),
        }
    }
    if operators.iter().all(Option::is_none) {
        return Err(JobError::Invalid(format!(
            "no method can run on the {} of the {} samples --subset leaves ({}); give a subset with more",
            sub.len(),
            directions.len(),
            skipped.join("; ")
        )));
    }
    // Per variant: its error sums and its seconds, the operator's building counted in each.
    let mut runs: Vec<Option<(e_avg::Sums, f64)>> =
        variants.iter().map(|&(m, _)| operators[m].as_ref().map(|&(_, built)| (e_avg::Sums::default(), built))).collect();
    progress.start((bands.bands.len() * variants.len()) as u64, "method × band");
    for b in 0..bands.bands.len() {
        let band = bands.band_pixels(b);
        let stack = captured.stack(band)?;
        let classes: Option<Vec<u8>> = captured.classes.as_ref().map(|c| band.iter().map(|&p| c[p]).collect());
        // The band's lobes, fitted once for every method with lobes, and the seconds that
        // took, which each of them is charged.
        let lobed = spec.lobes.then(|| {
            let t = std::time::Instant::now();
            (e_avg::lobes_off(&stack, &sub, camera.camera), t.elapsed().as_secs_f64())
        });
        for (variant, run) in variants.iter().zip(&mut runs) {
            progress.message(&name(variant));
            let (method, lobes) = (&methods[variant.0], variant.1.and(lobed.as_ref()));
            if let (Some((op, _)), Some((sum, seconds))) = (&operators[variant.0], run) {
                let (errors, fallbacks, s) = e_avg::pixel_errors_with(method.as_ref(), op.as_ref(), &stack, &sub, lobes.map(|(l, _)| l))?;
                *seconds += lobes.map_or(0.0, |(_, fitting)| *fitting);
                if fallbacks > 0 {
                    tracing::debug!("{}: {fallbacks} pixels with invalid samples reconstructed on their own", method.name());
                }
                sum.add(&errors, classes.as_deref());
                *seconds += s;
            }
            progress.step();
        }
    }
    progress.finish();
    let with_classes = captured.classes.is_some();
    let rows: Vec<Row> =
        variants.iter().zip(&runs).filter_map(|(v, r)| r.as_ref().map(|(sum, seconds)| sum.rows(&name(v), with_classes, *seconds))).flatten().collect();
    let chart = spec.chart.clone().unwrap_or_else(|| super::beside(&spec.dataset, "-e_avg.png"));
    let report = EvalReport { rows, from: sub.len(), of: captured.manifest.sample.len(), chart };
    write_chart(&report)?;
    Ok(report)
}

/// The methods and the classes of a report, each in order of first appearance.
pub fn methods_and_classes(rows: &[Row]) -> (Vec<String>, Vec<String>) {
    let mut methods: Vec<String> = Vec::new();
    let mut classes: Vec<String> = Vec::new();
    for r in rows {
        if !methods.contains(&r.method) {
            methods.push(r.method.clone());
        }
        if !classes.contains(&r.class) {
            classes.push(r.class.clone());
        }
    }
    (methods, classes)
}

fn write_chart(report: &EvalReport) -> Result<(), JobError> {
    let (methods, classes) = methods_and_classes(&report.rows);
    let values: Vec<Vec<f64>> = methods
        .iter()
        .map(|m| classes.iter().map(|c| report.rows.iter().find(|r| &r.method == m && &r.class == c).map_or(f64::NAN, |r| r.e_avg)).collect())
        .collect();
    chart::grouped_bars(&report.chart, &format!("E_avg, {} of {} samples", report.from, report.of), &methods, &classes, &values).map_err(JobError::Draw)
}

#[derive(Debug, Clone)]
pub struct InspectSpec {
    pub dataset: PathBuf,
    /// The pixels to draw, as (x, y).
    pub pixels: Vec<(usize, usize)>,
    /// As for eval: `all` leaves out, with a warning, the methods the dataset cannot take.
    pub methods: Methods,
    pub subset: Subset,
    /// Luminance in false colour instead of the pixel's own colour.
    pub false_colour: bool,
    /// Fit each pixel's lobes by this rule (as `process --lobes`) and draw, beside each
    /// method, the method's reconstruction of the samples without them plus the lobes,
    /// each lobe outlined.
    pub lobes: Option<LobeRule>,
    pub out: PathBuf,
}

/// What `inspect` drew.
#[derive(Debug)]
pub struct Inspected {
    /// The contact sheet.
    pub sheet: PathBuf,
    /// With [`InspectSpec::lobes`]: each pixel's fit, in the order of
    /// [`InspectSpec::pixels`], also written to `lobes.csv`.
    pub fits: Vec<Fit>,
}

/// Runs `inspect`.
pub fn inspect(spec: &InspectSpec) -> Result<Inspected, JobError> {
    super::check_output_folder(&spec.out)?;
    super::refuse_output_inside("--out", &spec.dataset, &spec.out)?;
    let captured = Captured::open(&spec.dataset)?;
    let camera = captured.camera_frame()?;
    let wanted: Vec<_> = spec.methods.methods().iter().map(|m| m.reconstruction(&camera)).collect();
    for &(x, y) in &spec.pixels {
        if x >= captured.width || y >= captured.height {
            return Err(JobError::Invalid(format!("--pixel {x},{y} is outside the {}×{} image", captured.width, captured.height)));
        }
    }
    let sub = spec.subset.indices(&captured)?;
    let pixels: Vec<usize> = spec.pixels.iter().map(|&(x, y)| y * captured.width + x).collect();
    let stack = captured.stack(&pixels)?.select(&sub);
    let palette = if spec.false_colour { inspect::Palette::FalseColour } else { inspect::Palette::Colour };
    let scale = inspect::scales(&stack);
    let mut disks = vec![Vec::new(); pixels.len()];
    let (mut methods, mut skipped) = (Vec::new(), Vec::new());
    for method in wanted {
        match inspect::disks(std::slice::from_ref(&method), &stack, palette, &scale, &[]) {
            Ok(drawn) => {
                disks.iter_mut().zip(drawn).for_each(|(all, drawn)| all.extend(drawn));
                methods.push(method);
            }
            Err(e) if spec.methods == Methods::All && cannot_take(&e) => {
                tracing::warn!("skipping {}: {e}", method.name());
                skipped.push(format!("{}: {e}", method.name()));
            }
            Err(e) => return Err(e.into()),
        }
    }
    if methods.is_empty() {
        return Err(JobError::Invalid(format!("no method can draw from the {} samples --subset leaves ({})", sub.len(), skipped.join("; "))));
    }
    let mut names: Vec<String> = methods.iter().map(|m| m.name()).collect();
    let mut fits = Vec::new();
    if let Some(rule) = &spec.lobes {
        let (fitted, rest) = lobe::take_off_all(&stack, &stack.directions, camera.camera, rule);
        let lobes: Vec<Vec<lobe::Lobe>> = fitted.iter().map(|f| f.lobes.clone()).collect();
        let with = inspect::disks(&methods, &rest, palette, &scale, &lobes)?;
        // Each method's column, then the same with lobes.
        for (p, with) in with.into_iter().enumerate() {
            let plain = std::mem::take(&mut disks[p]);
            disks[p] = plain.into_iter().zip(with).flat_map(|(a, b)| [a, b]).collect();
        }
        names = names.into_iter().flat_map(|n| [n.clone(), format!("{n}+lobes")]).collect();
        super::output_folder(&spec.out)?;
        write_lobes(&spec.out.join("lobes.csv"), &spec.pixels, &fitted)?;
        fits = fitted;
    }
    let sheet = inspect::write(&spec.out, &spec.pixels, &names, &disks).map_err(JobError::Draw)?;
    Ok(Inspected { sheet, fits })
}

/// `lobes.csv`: a line per fitted lobe (or per pixel without one), its centre as zenith
/// and azimuth angles in degrees (object frame), its width α and its height per channel.
fn write_lobes(path: &Path, pixels: &[(usize, usize)], fits: &[Fit]) -> Result<(), JobError> {
    let mut csv = String::from("x,y,outcome,lobe,theta_deg,phi_deg,alpha,r,g,b\n");
    for (&(x, y), fit) in pixels.iter().zip(fits) {
        if fit.lobes.is_empty() {
            csv += &format!("{x},{y},{},,,,,,,\n", fit.outcome.name());
        }
        for (k, l) in fit.lobes.iter().enumerate() {
            let (theta, phi) = l.centre_deg();
            csv += &format!("{x},{y},{},{k},{theta:.3},{phi:.3},{:.5},{:.6e},{:.6e},{:.6e}\n", fit.outcome.name(), l.alpha, l.rgb[0], l.rgb[1], l.rgb[2]);
        }
    }
    std::fs::write(path, csv).map_err(|e| JobError::Draw(format!("cannot write {}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_suggested_subset_of_a_small_import_leaves_hsh9_its_samples() {
        for (samples, want) in [(1, "all"), (16, "all"), (17, "every:2"), (27, "every:3"), (33, "every:4"), (1280, "every:4")] {
            assert_eq!(suggested_subset(samples), want, "{samples} samples");
        }
    }
}
