//! `study lobes`: what specular lobes (`process --lobes`, [`crate::recon::lobe`]) buy on a
//! simulated capture. The rotating sliver relit from the reconstruction without lobes and
//! from the reconstruction of the samples with their lobes taken off plus the lobes
//! relit analytically, both uncompressed and as `process`'s default field (CDF 9/7 at
//! the 0.2 % rule, f16) — against the simulator's ground truth per pixel class, by L2, H1
//! and the temporal jitter J, beside the plain sum of the samples with solid-angle
//! weights (a Light Stage's relighting), measured in one run. Also: the fit's outcomes,
//! the worst pixel a lobe made worse, and the fit's time against the reconstruction's.

use std::path::PathBuf;
use std::time::Instant;

use rayon::prelude::*;

use reflectrig_core::lighting::Lighting;
use reflectrig_core::sphere::LatLong;
use serde::Serialize;

use crate::dataset::read::Captured;
use crate::eval::compression::{self, errors_over, Errors, Video};
use crate::field::file::Precision;
use crate::field::Rule;
use crate::jobs::JobError;
use crate::recon::lobe::{self, Rule as LobeRule};
use crate::recon::tile::{apply_tiles, SampleStack};
use crate::recon::{Method, Operator, Reconstruction, Target};
use crate::relight::{project, LightSpec};
use crate::wavelet::Kernel;

#[derive(Debug, Clone)]
pub struct LobesSpec {
    pub dataset: PathBuf,
    /// The reconstruction of the smooth part (and of the pixels without lobes).
    pub method: Method,
    pub frames: usize,
    pub width_deg: f64,
    /// Object pixels reconstructed and relit at a time ([`super::CHUNK_PIXELS`] by
    /// default): R on the grid is held for one chunk only, whatever the image size. The
    /// size changes nothing but the timings and, unless it is a multiple of the field
    /// tile's pixels, the fields' bytes (each chunk's field is laid out in its own tiles).
    pub chunk_pixels: usize,
    pub out: PathBuf,
}

/// A pixel that a lobe makes worse by more than this share of its own truth norm is a
/// defect (issue 18's bound).
pub const WORSE_LIMIT: f64 = 0.01;

/// How many of the pixels a lobe made worse the report names.
pub const WORST_LISTED: usize = 10;

/// One line of the study: a way of relighting, over one class of pixels.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// `sample sum`, `mba`, `mba + lobes`, `mba field`, `mba + lobes field`.
    pub variant: String,
    /// `object` (every object pixel), or a class of the simulator's mask.
    pub class: String,
    pub pixels: usize,
    #[serde(flatten)]
    pub errors: Errors,
}

#[derive(Debug, Clone, Serialize)]
pub struct LobesReport {
    pub method: String,
    pub rows: Vec<Row>,
    /// Pixels per outcome of the fit ([`lobe::Outcome::name`]), and the lobes kept.
    pub outcomes: Vec<(String, usize)>,
    pub lobes: usize,
    /// Of the pixels with lobes, the most one got worse (relative to its truth norm),
    /// and how many got worse by more than [`WORSE_LIMIT`], uncompressed.
    pub worst_growth: f64,
    pub worse_than_limit: usize,
    /// The worst of those (at most [`WORST_LISTED`]), as (x, y, growth), the worst first:
    /// for `inspect --lobes`.
    pub worst_pixels: Vec<(usize, usize, f64)>,
    /// Bytes per object pixel of the default field, without and with lobes.
    pub bytes_per_pixel: [f64; 2],
    /// Seconds to reconstruct every pixel, and to fit and take off the lobes.
    pub reconstruct_seconds: f64,
    pub fit_seconds: f64,
    pub files: Vec<String>,
}

/// Which image pixels a row counts.
type Keep<'a> = Box<dyn Fn(usize) -> bool + 'a>;

pub fn lobes(spec: &LobesSpec) -> Result<LobesReport, JobError> {
    super::compression::check_sliver(spec.frames, spec.width_deg)?;
    if spec.chunk_pixels == 0 {
        return Err(JobError::Invalid("a chunk of the study holds at least one pixel".into()));
    }
    crate::jobs::refuse_output_inside("--out", &spec.dataset, &spec.out)?;
    crate::jobs::check_output_folder(&spec.out)?;
    let captured = Captured::open(&spec.dataset)?;
    let camera = captured.camera_frame()?;
    let method = spec.method.reconstruction(&camera);
    let grid = LatLong::RIG;
    let pixels = captured.object_pixels();
    let lightings = LightSpec::SliverAnimation { frames: spec.frames, width_deg: spec.width_deg }.lightings()?;
    let (Some(truth), Some(classes)) = (super::compression::truth(&captured, &lightings), captured.classes.clone()) else {
        return Err(JobError::Invalid(format!(
            "{}: the lobe study needs the simulator's ground truth and pixel classes: a dry-run capture of a simulated rig, in a build with the simulated rig",
            spec.dataset.display()
        )));
    };
    let directions = captured.directions();
    let shared = method.operator(&directions, &Target::Grid(grid))?;
    let frames: Vec<[Vec<f64>; 3]> = lightings.iter().map(|l| l.on_grid(&grid)).collect();
    let lit = compression::Lit::new(&frames, &grid);
    let field_setting = (Kernel::Cdf97, Rule::Threshold(0.002), Precision::F16);
    let lights: Vec<[Vec<f32>; 3]> = frames.iter().map(|l| project(field_setting.0, &grid, l)).collect();
    let cells = lobe::grid_cells(&grid, camera.camera);
    let sample_sum = crate::eval::lobes::SampleSum::new(&directions, &frames, &grid);
    // The variants' videos, filled a chunk of pixels at a time (R on the grid is held for
    // one chunk only); the lobes are added once they are whole.
    let [mut summed, mut plain_video, mut lobes_video, mut plain_field, mut lobes_field]: [Video; 5] =
        std::array::from_fn(|_| vec![vec![[0f32; 3]; captured.width * captured.height]; frames.len()]);
    let (mut fits, mut image_lobes) = (Vec::with_capacity(pixels.len()), Vec::new());
    let (mut reconstruct_seconds, mut fit_seconds, mut bytes) = (0.0, 0.0, [0usize; 2]);
    tracing::info!(
        "reconstructing {} pixels by {}, without lobes and with, and relighting {} frames of the samples, both reconstructions and both fields, {} pixels at a time",
        pixels.len(),
        method.name(),
        frames.len(),
        spec.chunk_pixels
    );
    for chunk in pixels.chunks(spec.chunk_pixels) {
        let stack = captured.stack(chunk)?;
        let t = Instant::now();
        let plain = reconstruct(method.as_ref(), shared.as_ref(), &stack, grid)?;
        reconstruct_seconds += t.elapsed().as_secs_f64();
        let smooth = smooth(method.as_ref(), shared.as_ref(), &stack, grid, camera.camera)?;
        fit_seconds += smooth.fit_seconds;
        // The lobes' energy counts in the rule's allowance, as process counts it.
        let beyond: Vec<f64> = smooth.fits.par_iter().zip(&smooth.grids).map(|(f, rest)| lobe::energy_added(&f.lobes, |i, c| rest[c][i], &cells)).collect();
        let field = |grids: &[[Vec<f32>; 3]], beyond: &[f64]| {
            compression::compressed(grids, grid, field_setting, beyond, &lights)
                .ok_or_else(|| JobError::Failed("the field's tiles could not be laid out".into()))
        };
        let (plain_relit, plain_bytes) = field(&plain, &[])?;
        let (lobes_relit, lobes_bytes) = field(&smooth.grids, &beyond)?;
        bytes = [bytes[0] + plain_bytes, bytes[1] + lobes_bytes];
        sample_sum.relight(&stack, chunk, &mut summed);
        put(&mut plain_video, chunk, &lit.relight(&plain));
        put(&mut lobes_video, chunk, &lit.relight(&smooth.grids));
        put(&mut plain_field, chunk, &plain_relit);
        put(&mut lobes_field, chunk, &lobes_relit);
        image_lobes.extend(by_image_pixel(&smooth.fits, chunk));
        fits.extend(smooth.fits);
    }
    let lobes_video = add_lobes(lobes_video, &image_lobes, &lightings, &grid);
    let variants: Vec<(&str, Video)> = vec![
        ("sample sum", summed),
        ("mba", plain_video),
        ("mba + lobes", lobes_video),
        ("mba field", plain_field),
        ("mba + lobes field", add_lobes(lobes_field, &image_lobes, &lightings, &grid)),
    ];
    let (plain_video, lobes_video) = (&variants[1].1, &variants[2].1);
    let (worse, worst_growth) = crate::eval::lobes::worst_growth(
        plain_video,
        lobes_video,
        &truth.video,
        &fits.iter().zip(&pixels).filter(|(f, _)| !f.lobes.is_empty()).map(|(_, &p)| p).collect::<Vec<_>>(),
        WORSE_LIMIT,
    );
    let object: Vec<bool> = {
        let mut m = vec![false; captured.width * captured.height];
        for &p in &pixels {
            m[p] = true;
        }
        m
    };
    let mut rows = Vec::new();
    for (name, video) in &variants {
        let mut classes_of: Vec<(&str, Keep)> = vec![("object", Box::new(|p: usize| object[p]))];
        for &(class, grey) in &crate::eval::e_avg::CLASSES {
            let classes = &classes;
            classes_of.push((class, Box::new(move |p: usize| classes.get(p) == Some(&grey))));
        }
        for (class, keep) in &classes_of {
            let count = (0..object.len()).filter(|&p| keep(p)).count();
            rows.push(Row {
                variant: name.to_string(),
                class: class.to_string(),
                pixels: count,
                errors: errors_over(video, &truth.video, captured.width, captured.height, keep.as_ref()),
            });
        }
    }
    let tally = lobe::Tally::default();
    tally.count(&fits);
    let (counts, _) = tally.shares();
    let report = LobesReport {
        method: method.name(),
        rows,
        outcomes: counts,
        lobes: image_lobes.len(),
        worst_growth,
        worse_than_limit: worse.len(),
        worst_pixels: worse.iter().take(WORST_LISTED).map(|&(p, g)| (p % captured.width, p / captured.width, g)).collect(),
        bytes_per_pixel: bytes.map(|b| b as f64 / pixels.len().max(1) as f64),
        reconstruct_seconds,
        fit_seconds,
        files: vec!["lobes.csv".into(), "lobes.json".into()],
    };
    crate::jobs::output_folder(&spec.out)?;
    let mut csv = String::from("variant,class,pixels,l2,h1,jitter\n");
    for r in &report.rows {
        csv += &format!("{},{},{},{},{},{}\n", r.variant, r.class, r.pixels, r.errors.l2, r.errors.h1, r.errors.jitter);
    }
    let write = |name: &str, text: String| std::fs::write(spec.out.join(name), text).map_err(JobError::write(&spec.out.join(name)));
    write("lobes.csv", csv)?;
    write("lobes.json", serde_json::to_string_pretty(&report).map_err(|e| JobError::Draw(e.to_string()))? + "\n")?;
    Ok(report)
}

/// A chunk's relit values (`relit[f][k]` for image pixel `pixels[k]`) into `video`.
fn put(video: &mut Video, pixels: &[usize], relit: &[Vec<[f32; 3]>]) {
    for (frame, values) in video.iter_mut().zip(relit) {
        for (&p, &v) in pixels.iter().zip(values) {
            frame[p] = v;
        }
    }
}

/// R of every pixel of a stack on the grid, by `method` with its `shared` operator.
pub(super) fn reconstruct(method: &dyn Reconstruction, shared: &dyn Operator, stack: &SampleStack, grid: LatLong) -> Result<Vec<[Vec<f32>; 3]>, JobError> {
    let (tiles, _) = apply_tiles(method, shared, stack, &Target::Grid(grid), |range, out| crate::recon::tile::pixel_channels(out, range.len(), grid.len()))?;
    Ok(tiles.into_iter().flatten().collect())
}

/// A stack's pixels as `process --lobes` models them before compression: each pixel's
/// lobes, and R of its samples with the lobes taken off, reconstructed on the grid.
pub(super) struct Smooth {
    pub(super) fits: Vec<lobe::Fit>,
    pub(super) grids: Vec<[Vec<f32>; 3]>,
    /// Seconds to fit and take off the lobes.
    pub(super) fit_seconds: f64,
}

/// Fits the lobes of every pixel of `stack` seen from `view` and reconstructs the rest.
pub(super) fn smooth(method: &dyn Reconstruction, shared: &dyn Operator, stack: &SampleStack, grid: LatLong, view: [f64; 3]) -> Result<Smooth, JobError> {
    tracing::debug!("fitting lobes");
    let t = Instant::now();
    let (fits, rest) = lobe::take_off_all(stack, &stack.directions, view, &LobeRule::DEFAULT);
    let fit_seconds = t.elapsed().as_secs_f64();
    tracing::debug!("reconstructing the pixels without their lobes");
    let grids = reconstruct(method, shared, &rest, grid)?;
    Ok(Smooth { fits, grids, fit_seconds })
}

/// The fits' lobes by image pixel (`pixels` maps a fit to its pixel).
pub(super) fn by_image_pixel(fits: &[lobe::Fit], pixels: &[usize]) -> Vec<(usize, lobe::Lobe)> {
    fits.iter().zip(pixels).flat_map(|(f, &p)| f.lobes.iter().map(move |l| (p, *l))).collect()
}

/// `video` (a frame per lighting) with the lobes relit under each lighting added.
pub(super) fn add_lobes(mut video: Video, lobes: &[(usize, lobe::Lobe)], lightings: &[Lighting], grid: &LatLong) -> Video {
    for (frame, lighting) in video.iter_mut().zip(lightings) {
        crate::relight::add_lobes(frame, lobes, lighting, grid);
    }
    video
}
