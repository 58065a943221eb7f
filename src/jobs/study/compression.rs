//! `study compression`: the compression study on a dataset, written to a folder
//! (`compression.csv`, `compression.json`, the plots, the space-time figure and, with
//! ground truth, `truth_by_class.csv`). Ground truth comes from the simulated world the
//! dataset's manifest describes, in a build with the simulated rig.

use std::path::{Path, PathBuf};

use reflectrig_core::lighting::Lighting;
use reflectrig_core::sphere::LatLong;

use crate::dataset::read::Captured;
use crate::eval::compression::{self, column_of, Column, Errors, PerFrame, Row, Scored, Study, Video, COEFFS, THRESHOLDS};
use crate::field::Rule;
use crate::jobs::{JobError, ProgressSink};
use crate::recon::{Method, Target};
use crate::relight::LightSpec;

#[derive(Debug, Clone)]
pub struct CompressionSpec {
    pub dataset: PathBuf,
    /// The reconstruction to compress.
    pub method: Method,
    /// Frames of the rotating sliver.
    pub frames: usize,
    /// The sliver's width in degrees.
    pub width_deg: f64,
    pub out: PathBuf,
}

/// The error against the ground truth of one pixel class, before compression: the
/// reconstruction's, the same with specular lobes, and the L2 of the world's exact
/// reflectance on the same grid (what the grid alone costs).
#[derive(Debug, Clone)]
pub struct ClassError {
    pub class: &'static str,
    pub reconstructed: Errors,
    /// As `process --lobes` models the pixels: the reconstruction of the samples with their
    /// lobes taken off, plus the lobes relit analytically.
    pub with_lobes: Errors,
    pub exact_on_grid: f64,
}

/// What the study measured, and the files it wrote into `out`.
#[derive(Debug, Clone)]
pub struct CompressionReport {
    pub method: String,
    pub rows: Vec<Row>,
    /// Empty without ground truth.
    pub by_class: Vec<ClassError>,
    pub files: Vec<String>,
}

/// The ground truth of a dataset's slivers, and the world's exact reflectance of its
/// pixels on a grid, when the dataset comes from the simulated rig.
pub(super) struct Truth {
    pub(super) video: Video,
    /// The world's exact R of the given pixels on a grid (made only when asked: it is the
    /// size of the uncompressed field).
    exact: Box<ExactOnGrid>,
}

/// R per pixel, per channel, on a grid.
type ExactOnGrid = dyn Fn(&[usize], LatLong) -> Vec<[Vec<f32>; 3]>;

#[cfg(feature = "simulated-rig")]
pub(super) fn truth(captured: &Captured, lightings: &[Lighting]) -> Option<Truth> {
    use rayon::prelude::*;
    let sim = reflectrig_sim::config::SimConfig::parse(&captured.manifest.config_toml).ok().flatten()?;
    let optics = reflectrig_sim::optics::Optics::new(&sim);
    tracing::info!("rendering the ground truth of {} frames", lightings.len());
    let video = lightings.iter().map(|l| reflectrig_sim::truth::render(&optics, l)).collect();
    let exact = move |pixels: &[usize], grid: LatLong| {
        pixels
            .par_iter()
            .map(|&p| {
                let r: Vec<[f64; 3]> = (0..grid.len()).map(|i| optics.reflectance(p, grid.direction(i / grid.cols, i % grid.cols))).collect();
                std::array::from_fn(|c| r.iter().map(|v| v[c] as f32).collect())
            })
            .collect()
    };
    Some(Truth { video, exact: Box::new(exact) })
}

#[cfg(not(feature = "simulated-rig"))]
pub(super) fn truth(_: &Captured, _: &[Lighting]) -> Option<Truth> {
    None
}

/// Refuses a rotating sliver the studies cannot relight: no frames, too many, or a width
/// that relight refuses.
pub(crate) fn check_sliver(frames: usize, width_deg: f64) -> Result<(), JobError> {
    if frames == 0 || frames > 100_000 {
        return Err(JobError::Invalid(format!("--frames {frames}: give the rotating sliver's frames, from 1 to 100000")));
    }
    if !crate::relight::sliver_width_is_valid(width_deg) {
        return Err(JobError::Invalid(format!("--width {width_deg:?}: give the sliver's width in degrees, from 1e-20 to 360")));
    }
    Ok(())
}

pub fn compression(spec: &CompressionSpec, progress: &dyn ProgressSink) -> Result<CompressionReport, JobError> {
    check_sliver(spec.frames, spec.width_deg)?;
    super::super::refuse_output_inside("--out", &spec.dataset, &spec.out)?;
    crate::jobs::check_output_folder(&spec.out)?;
    let captured = Captured::open(&spec.dataset)?;
    let camera = captured.camera_frame()?;
    let method = spec.method.reconstruction(&camera);
    let grid = LatLong::RIG;
    let pixels = captured.object_pixels();
    let shared = method.operator(&captured.directions(), &Target::Grid(grid))?;
    let sliver = LightSpec::SliverAnimation { frames: spec.frames, width_deg: spec.width_deg };
    let lightings = sliver.lightings()?;
    let frames: Vec<[Vec<f64>; 3]> = lightings.iter().map(|l| l.on_grid(&grid)).collect();
    let truth = truth(&captured, &lightings);
    if truth.is_none() {
        tracing::warn!("{}: not a simulated capture, so no ground truth; only the compression's own errors", spec.dataset.display());
    }
    let (width, height) = (captured.width, captured.height);
    let mut study = Study::new(width, height, grid, &frames, truth.as_ref().map(|t| &t.video), Some(shared.as_ref()), Rule::Coeffs(256));
    let mut by_class = match (&truth, &captured.classes) {
        (Some(truth), Some(classes)) => Some(ByClass::new(width, &truth.video, classes)),
        _ => None,
    };
    tracing::info!(
        "reconstructing {} pixels by {}, compressing and relighting them {} at a time: 3 bases × {} rules ({} of them denoised) × {} precisions",
        pixels.len(),
        method.name(),
        compression::CHUNK_PIXELS,
        COEFFS.len() + 2 * THRESHOLDS.len(),
        THRESHOLDS.len(),
        compression::PRECISIONS.len()
    );
    progress.start(pixels.len() as u64, "pixels");
    for chunk in pixels.chunks(compression::CHUNK_PIXELS) {
        let stack = captured.stack(chunk)?;
        let grids = super::lobes::reconstruct(method.as_ref(), shared.as_ref(), &stack, grid)?;
        let reference = study.add(chunk, &grids);
        // Where the error against the truth comes from: the uncompressed reconstruction,
        // per class, beside the same with specular lobes and the world's exact reflectance
        // on the same grid (the grid's own share).
        if let (Some(by_class), Some(truth)) = (&mut by_class, &truth) {
            drop(grids);
            let lit = study.lit();
            let exact = lit.relight(&(truth.exact)(chunk, grid));
            let lobed = super::lobes::smooth(method.as_ref(), shared.as_ref(), &stack, grid, camera.camera)?;
            let within: Vec<usize> = (0..chunk.len()).collect();
            let with_lobes = super::lobes::add_lobes(lit.relight(&lobed.grids), &super::lobes::by_image_pixel(&lobed.fits, &within), &lightings, &grid);
            by_class.add(chunk, [reference, with_lobes, exact]);
        }
        progress.advance(chunk.len() as u64);
    }
    progress.finish();
    let (rows, shown, reference) = study.finish();

    let out = &spec.out;
    crate::jobs::output_folder(out)?;
    let write = |name: &str, text: String| std::fs::write(out.join(name), text).map_err(JobError::write(&out.join(name)));
    let mut csv = String::from("basis,rule,value,denoise,precision,l2,h1,l2_truth,h1_truth,avg_coeffs,bytes_per_pixel,ratio,relight_seconds\n");
    for r in &rows {
        csv += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.basis,
            r.rule,
            r.value,
            r.denoise.map(|s| s.to_string()).unwrap_or_default(),
            r.precision,
            r.l2,
            r.h1,
            r.l2_truth,
            r.h1_truth,
            r.avg_coeffs,
            r.bytes_per_pixel,
            r.ratio,
            r.relight_seconds
        );
    }
    write("compression.csv", csv)?;
    let json = serde_json::to_string_pretty(&rows).map_err(|e| JobError::Draw(e.to_string()))?;
    write("compression.json", json + "\n")?;
    plots(out, &rows)?;
    let by_class = match by_class {
        Some(by_class) => {
            let rows = by_class.finish();
            let mut csv =
                String::from("class,l2_uncompressed,l2_exact_on_grid,h1_uncompressed,jitter_uncompressed,l2_with_lobes,h1_with_lobes,jitter_with_lobes\n");
            for r in &rows {
                let (a, b) = (&r.reconstructed, &r.with_lobes);
                csv += &format!("{},{},{},{},{},{},{},{}\n", r.class, a.l2, r.exact_on_grid, a.h1, a.jitter, b.l2, b.h1, b.jitter);
            }
            write("truth_by_class.csv", csv)?;
            rows
        }
        None => Vec::new(),
    };

    let mut columns = Vec::new();
    if let Some(t) = &truth {
        columns.push(("truth".to_string(), column_of(&t.video, width / 2, width)));
    }
    columns.push(("uncompressed".to_string(), reference));
    columns.extend(shown.into_iter().map(|(k, v)| (format!("{} k=256", k.name()), v)));
    spacetime(&out.join("spacetime.png"), height, &columns)?;

    let mut files: Vec<String> =
        ["compression.csv", "compression.json", "h1_vs_coeffs.png", "l2_vs_coeffs.png", "h1_by_threshold.png", "spacetime.png"].map(String::from).to_vec();
    if !by_class.is_empty() {
        files.push("truth_by_class.csv".into());
    }
    Ok(CompressionReport { method: method.name(), rows, by_class, files })
}

/// The error against K per basis (H1 and L2), and H1 by threshold, of the f16 fields.
fn plots(out: &Path, rows: &[Row]) -> Result<(), JobError> {
    let rows: Vec<&Row> = rows.iter().filter(|r| r.precision == "f16" && r.denoise.is_none()).collect();
    let series = |rule: &str, pick: &dyn Fn(&Row) -> f64| -> Vec<(String, Vec<f64>)> {
        crate::wavelet::Kernel::ALL
            .iter()
            .map(|k| (k.name().to_string(), rows.iter().filter(|r| r.basis == k.name() && r.rule == rule).map(|r| pick(r)).collect()))
            .collect()
    };
    let xs: Vec<f64> = COEFFS.iter().map(|&k| k as f64).collect();
    use crate::eval::chart;
    chart::lines(&out.join("h1_vs_coeffs.png"), "H1 error of the relit sliver, vs K", "coefficients per pixel", &xs, &series("coeffs", &|r| r.h1))
        .map_err(JobError::Draw)?;
    chart::lines(&out.join("l2_vs_coeffs.png"), "L2 error of the relit sliver, vs K", "coefficients per pixel", &xs, &series("coeffs", &|r| r.l2))
        .map_err(JobError::Draw)?;
    let groups: Vec<String> = THRESHOLDS.iter().map(|t| format!("{}%", t * 100.0)).collect();
    let names: Vec<String> = crate::wavelet::Kernel::ALL.iter().map(|k| k.name().to_string()).collect();
    let values: Vec<Vec<f64>> = THRESHOLDS
        .iter()
        .map(|&t| names.iter().map(|b| rows.iter().find(|r| &r.basis == b && r.rule == "threshold" && r.value == t).map_or(f64::NAN, |r| r.h1)).collect())
        .collect();
    chart::grouped_bars(&out.join("h1_by_threshold.png"), "H1 error by threshold", &groups, &names, &values).map_err(JobError::Draw)
}

/// The space-time images of the middle column (figure 12): for each video, the column over
/// the frames (time to the right), side by side, all at the first one's 99th percentile.
fn spacetime(path: &Path, height: usize, columns: &[(String, Column)]) -> Result<(), JobError> {
    use crate::eval::chart::{text, text_width};
    let frames = columns.first().map_or(0, |c| c.1.len());
    let (sx, sy) = (6usize, 4usize);
    let (cell_w, cell_h, pad, head) = (frames * sx, height * sy, 12usize, 20usize);
    let total_w = columns.len() * (cell_w.max(110) + pad) + pad;
    let mut img = image::RgbImage::from_pixel(total_w as u32, (cell_h + head + pad) as u32, image::Rgb([255, 255, 255]));
    // One exposure for all: the reference's 99th percentile.
    let mut lum: Vec<f32> = columns[0].1.iter().flat_map(|f| f.iter().map(|v| v.iter().sum::<f32>() / 3.0)).collect();
    lum.sort_by(f32::total_cmp);
    let white = lum.get(lum.len() * 99 / 100).copied().filter(|v| *v > 0.0).unwrap_or(1.0);
    for (k, (name, video)) in columns.iter().enumerate() {
        let x0 = pad + k * (cell_w.max(110) + pad);
        text(&mut img, x0 as i64 + (cell_w as i64 - text_width(name, 1)) / 2, 6, name, 1, image::Rgb([0, 0, 0]));
        for (f, frame) in video.iter().enumerate() {
            for (y, value) in frame.iter().take(height).enumerate() {
                let v = value.map(|c| {
                    let t = (c / white).clamp(0.0, 1.0);
                    (t.powf(1.0 / 2.2) * 255.0) as u8
                });
                for dy in 0..sy {
                    for dx in 0..sx {
                        img.put_pixel((x0 + f * sx + dx) as u32, (head + y * sy + dy) as u32, image::Rgb(v));
                    }
                }
            }
        }
    }
    reflectrig_core::image_io::save_png(path, &img).map_err(|e| JobError::Draw(e.to_string()))
}

/// The error against the truth per pixel class of the uncompressed reconstruction, the same
/// with specular lobes, and the world's exact R on the grid, summed a chunk at a time as
/// [`Study`] sums its rows.
struct ByClass<'a>([Scored<'a>; 3]);

impl<'a> ByClass<'a> {
    fn new(width: usize, truth: &'a Video, classes: &'a [u8]) -> ByClass<'a> {
        ByClass(std::array::from_fn(|_| Scored::new(width, truth, Some(classes))))
    }

    /// A chunk's object pixels relit by each video (`[frame][pixel]`).
    fn add(&mut self, pixels: &[usize], relit: [PerFrame; 3]) {
        for (scored, relit) in self.0.iter_mut().zip(&relit) {
            scored.put(pixels, relit);
        }
    }

    fn finish(self) -> Vec<ClassError> {
        let [reconstructed, with_lobes, exact] = self.0.map(|s| s.finish().1);
        // Every column by one measure, so that a class without pixels reads alike in all.
        reconstructed
            .into_iter()
            .zip(with_lobes)
            .zip(exact)
            .map(|((r, l), e)| ClassError { class: r.class, reconstructed: r.errors, with_lobes: l.errors, exact_on_grid: e.errors.l2 })
            .collect()
    }
}
