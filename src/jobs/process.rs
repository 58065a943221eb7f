//! `process`: reconstruct each object pixel on the lat-long grid, transform it, keep its
//! largest coefficients, and write the field file tile by tile.
//!
//! The samples are read in bands of tiles straight from the sample files (each file's
//! line blocks for the band's rows), so memory holds one band whatever the image size and
//! nothing is copied to disk. Within a band, tiles go through in parallel in blocks of
//! pixels whose three channels lie side by side (lanes), so that the reconstruction, the
//! wavelet transform and the selection each run over many pixels at once.
//!
//! `--shard I/N` processes the I-th of N contiguous runs of tiles into a partial field;
//! `field merge` joins the parts into the very bytes an unsharded run writes.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use reflectrig_core::sphere::LatLong;

use super::{JobError, ProgressSink};
use crate::dataset::read::{Bands, Captured, BAND_BUDGET, TILE_PIXELS};
use crate::field::file::{Header, Part, Precision, Writer};
use crate::field::{Compressor, Rule, Selection, Sparse};
use crate::recon::auto::{AutoOperator, Model, Verdict};
use crate::recon::lobe::{self, Lobe, Rule as LobeRule};
use crate::recon::mba::Multilevel;
use crate::recon::tile::{padded_lanes, reconstruct_tile_into, SampleStack};
use crate::recon::{Method, Target};
use crate::wavelet::Kernel;

/// Which part of a sharded run: the `index`-th (1-based) of `count` runs of tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

/// Why a `--shard` names no shard.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ShardError {
    /// Not `I/N` with 1 ≤ I ≤ N.
    #[error("--shard {0}: give I/N with 1 ≤ I ≤ N (the I-th of N parts), or `slurm` inside a Slurm job array")]
    Syntax(String),
    /// `slurm`, outside a job array.
    #[error("--shard slurm: SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT are not set; run it as a task of `sbatch --array` (or give --shard I/N)")]
    NotInArray,
}

impl std::str::FromStr for Shard {
    type Err = ShardError;

    fn from_str(s: &str) -> Result<Shard, ShardError> {
        let bad = || ShardError::Syntax(s.to_string());
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// The shard of this Slurm array task: its position in the array (from
    /// `SLURM_ARRAY_TASK_ID` and `SLURM_ARRAY_TASK_MIN`, so that `--array=0-3` and
    /// `--array=1-4` both work) of `SLURM_ARRAY_TASK_COUNT`.
    pub fn from_slurm(var: impl Fn(&str) -> Option<String>) -> Result<Shard, ShardError> {
        let num = |name: &str| var(name).and_then(|v| v.trim().parse::<usize>().ok());
        let (Some(id), Some(count)) = (num("SLURM_ARRAY_TASK_ID"), num("SLURM_ARRAY_TASK_COUNT")) else { return Err(ShardError::NotInArray) };
        let min = num("SLURM_ARRAY_TASK_MIN").unwrap_or(0).min(id);
        let index = id - min + 1;
        if index > count {
            return Err(ShardError::Syntax(format!("slurm (task {id} of an array of {count} from {min})")));
        }
        Ok(Shard { index, count })
    }

    /// The tiles of this shard out of `tiles`: a contiguous run, so that each part reads
    /// its rows of the sample files in one sweep.
    pub fn tiles(&self, tiles: usize) -> std::ops::Range<usize> {
        (self.index - 1) * tiles / self.count..self.index * tiles / self.count
    }
}

/// What to process, and into what.
#[derive(Debug, Clone)]
pub struct ProcessSpec {
    pub dataset: PathBuf,
    pub method: Method,
    pub basis: Kernel,
    pub rule: Rule,
    pub precision: Precision,
    /// The noise-aware rule's S (`--denoise S`), if it applies.
    pub denoise: Option<f64>,
    /// Specular lobes fitted by this rule and taken off before reconstruction
    /// (`--lobes`), if asked for.
    pub lobes: Option<LobeRule>,
    /// Only this part of the tiles, into a partial field.
    pub shard: Option<Shard>,
    /// Bytes one band of samples may take in memory ([`BAND_BUDGET`] by default).
    pub band_budget: usize,
    /// The field file to write (atomically: nothing is at this name until it is whole).
    pub out: PathBuf,
}

impl ProcessSpec {
    /// The spec of a capture's `[processing]` hand-off: the config's choices, into
    /// `<DATASET>.field` beside the dataset.
    pub fn hand_off(dataset: &Path, processing: &crate::rig::config::Processing) -> ProcessSpec {
        ProcessSpec {
            dataset: dataset.to_path_buf(),
            method: processing.method,
            basis: processing.basis,
            rule: processing.selection,
            precision: Precision::F16,
            denoise: None,
            lobes: None,
            shard: None,
            band_budget: BAND_BUDGET,
            out: processed_field(dataset),
        }
    }
}

/// Where a capture's `[processing]` hand-off writes its field: `<DATASET>.field` beside it.
pub fn processed_field(dataset: &Path) -> PathBuf {
    super::beside(dataset, ".field")
}

/// The stages of `process`, in order, as its report names them.
pub const STAGES: [&str; 6] = ["read", "reconstruct", "transform", "select", "write", "lobes"];

/// What `process` did.
#[derive(Debug, Clone)]
pub struct Processed {
    /// Object pixels processed (of this shard, when sharded).
    pub pixels: usize,
    pub average_coefficients: f64,
    pub bytes: u64,
    pub seconds: f64,
    pub peak_memory_mb: f64,
    /// Thread-seconds in each of [`STAGES`] (`lobes`: fitting and taking them off, with
    /// `--lobes`).
    pub stage_seconds: [f64; 6],
    /// Pixels per model (`auto`'s [`Model::name`]s, in order of depth; the method's name
    /// for any other method).
    pub models: Vec<(String, usize)>,
    /// With `--lobes`: pixels per outcome of the lobe fit ([`lobe::Tally`]), and the
    /// lobes kept.
    pub lobes: Option<(Vec<(String, usize)>, usize)>,
    /// With `auto` at a threshold: how many full-depth pixels took a looser one by their
    /// held-out error ([`AutoOperator::loosened_threshold`]), and its mean.
    pub loosened: Option<(usize, f64)>,
}

impl Processed {
    /// Object pixels per second of wall time.
    pub fn pixels_per_second(&self) -> f64 {
        self.pixels as f64 / self.seconds.max(1e-9)
    }
}

/// The batches of a band's tiles made before they are written: tiles until about
/// [`BATCH_PIXELS`] object pixels (at least one), so that memory holds a bounded number of
/// pixels' kept coefficients whatever the tiles hold.
fn batches(bands: &Bands, tiles: std::ops::Range<usize>) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = tiles.start;
    while start < tiles.end {
        let mut end = start + 1;
        let mut pixels = bands.tile_pixels(start).len();
        while end < tiles.end && pixels + bands.tile_pixels(end).len() <= BATCH_PIXELS {
            pixels += bands.tile_pixels(end).len();
            end += 1;
        }
        out.push(start..end);
        start = end;
    }
    out
}

/// Object pixels per batch: about 60 MB of kept coefficients at the 0.2 % rule.
const BATCH_PIXELS: usize = 2048;

/// Per pixel of a reconstructed tile (`values`, `lanes` lanes on the grid of
/// `grid_cells`), the energy its `lobes` add ([`lobe::energy_added`]).
fn lobe_energy(values: &[f32], lanes: usize, lobes: &[&[Lobe]], grid_cells: &[(Option<[f64; 3]>, f64)]) -> Vec<f64> {
    lobes.iter().enumerate().map(|(j, lobes)| lobe::energy_added(lobes, |i, c| values[i * lanes + 3 * j + c], grid_cells)).collect()
}

/// Thread-nanoseconds per stage, added to from every worker.
#[derive(Default)]
struct Clock([AtomicU64; 6]);

impl Clock {
    fn time<T>(&self, stage: usize, f: impl FnOnce() -> T) -> T {
        let t = Instant::now();
        let out = f();
        self.0[stage].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        out
    }

    fn seconds(&self) -> [f64; 6] {
        std::array::from_fn(|s| self.0[s].load(Ordering::Relaxed) as f64 / 1e9)
    }
}

pub fn process(spec: &ProcessSpec, progress: &dyn ProgressSink) -> Result<Processed, JobError> {
    super::refuse_output_inside("--out", &spec.dataset, &spec.out)?;
    super::output_file("--out", &spec.out)?;
    let started = Instant::now();
    let grid = LatLong::RIG;
    let captured = Captured::open(&spec.dataset)?;
    let camera = captured.camera_frame()?;
    let method = spec.method.reconstruction(&camera);
    let view = camera.camera;
    let object = captured.object_pixels();
    let pixels = captured.width * captured.height;
    let all_tiles = pixels.div_ceil(TILE_PIXELS);
    let tiles = spec.shard.map_or(0..all_tiles, |s| s.tiles(all_tiles));
    if let (Some(shard), true) = (spec.shard, tiles.is_empty()) {
        // Harmless (merge takes the empty part), but more shards than tiles is likely a slip.
        tracing::warn!("shard {shard} holds no tile: the image has {all_tiles} tiles of {TILE_PIXELS} pixels, fewer than {} shards", shard.count);
    }
    let samples = captured.manifest.sample.len();
    let bands = Bands::new(&object, pixels, TILE_PIXELS, tiles.clone(), samples, spec.band_budget);
    let target = Target::Grid(grid);
    // `auto`: its test and lattices, and the full depth's pixels go the `mba` way.
    let auto = match spec.method {
        Method::Auto { target: t } => {
            Some(AutoOperator::new(&crate::recon::auto::Auto { target: t, mba: Multilevel::PAPER }, &captured.directions(), &Target::Points(Vec::new()))?)
        }
        _ => None,
    };
    let method: Box<dyn crate::recon::Reconstruction> = if auto.is_some() { Box::new(Multilevel::PAPER) } else { method };
    let shared = method.operator(&captured.directions(), &target)?;
    let compressor = Compressor::new(spec.basis, grid, spec.rule);
    let compressor = match spec.denoise {
        Some(sigmas) => {
            let gain = crate::field::noise::NoiseGain::measure(shared.as_ref(), &compressor);
            compressor.denoising(gain, sigmas)
        }
        None => compressor,
    };
    let (kind, value) = spec.rule.describe();
    let header = Header {
        width: captured.width,
        height: captured.height,
        grid_cols: grid.cols,
        grid_rows: grid.rows,
        basis: spec.basis.name().into(),
        method: if auto.is_some() { spec.method.to_string() } else { method.name() },
        rule: kind.into(),
        value,
        precision: spec.precision,
        directions: captured.manifest.direction_set.clone(),
        source: spec.dataset.display().to_string(),
        tile_pixels: TILE_PIXELS,
        part: spec.shard.map(|s| Part { index: s.index, count: s.count, first_tile: tiles.start, tiles: tiles.len() }),
        lattice: auto.as_ref().map(|a| a.lattices()),
        denoise: spec.denoise,
        lobes: spec.lobes.map(|rule| crate::recon::lobe::Model { view, rule }),
    };
    let models = Models::new(auto.as_ref().map_or(0, |a| a.lattices().levels), spec.rule);
    let tally = lobe::Tally::default();
    let directions = captured.directions();
    // The grid's cells as the lobes' share of each pixel's energy needs them.
    let grid_cells = if spec.lobes.is_some() { lobe::grid_cells(&grid, view) } else { Vec::new() };
    let in_run: usize = bands.bands.iter().enumerate().map(|(b, _)| bands.band_pixels(b).len()).sum();
    tracing::info!(
        "{in_run} object pixels in {} tiles{}, read in {} band(s) of at most {} MB of samples",
        tiles.len(),
        spec.shard.map(|s| format!(" (shard {s})")).unwrap_or_default(),
        bands.bands.len(),
        spec.band_budget >> 20
    );
    // The operators can take seconds to build, and a band seconds to read: a stop is
    // looked for after the first, before each sample file of a band is read, and before
    // each block of pixels.
    super::go_on(progress)?;
    let writer = Writer::create(&spec.out, header)?;
    progress.start(in_run as u64, "pixels");
    let clock = Clock::default();
    let step = crate::recon::tile::tile_pixels(grid.len());
    let mut kept = 0usize;
    // The field is encoded and written on a thread of its own while the next tiles are
    // made, so that neither a batch's few tiles of uneven size nor the wait for the last of
    // its blocks leaves a core idle; the channel's bound keeps a few tiles in flight.
    let (to_writer, from_makers) = std::sync::mpsc::sync_channel::<(Vec<Sparse>, Vec<Vec<Lobe>>)>(4);
    std::thread::scope(|scope| -> Result<(), JobError> {
        let written = scope.spawn(|| -> Result<(), JobError> {
            let mut writer = writer;
            let encoder = writer.encoder();
            for (tile, lobes) in from_makers {
                let bytes = clock.time(4, || encoder.encode_with_lobes(&tile, &lobes))?;
                clock.time(4, || writer.append(bytes))?;
            }
            Ok(clock.time(4, || writer.finish())?)
        });
        let made = (|| -> Result<(), JobError> {
            for (b, range) in bands.bands.iter().enumerate() {
                let stack = clock.time(0, || captured.stack_unless(bands.band_pixels(b), &|| progress.stopped()))?.ok_or(JobError::Stopped)?;
                for batch in batches(&bands, range.clone()) {
                    super::go_on(progress)?;
                    // Every block of `step` pixels of the batch's tiles is one task, so
                    // that tiles of few object pixels do not leave a thread idle.
                    let blocks: Vec<(usize, std::ops::Range<usize>)> = batch
                        .clone()
                        .flat_map(|t| {
                            let within = bands.in_band(b, t);
                            within.clone().step_by(step).map(move |s| (t, s..(s + step).min(within.end)))
                        })
                        .collect();
                    // `lobes`: those of the range's pixels (none without --lobes).
                    let full = |stack: &SampleStack,
                                range: std::ops::Range<usize>,
                                values: &mut Vec<f32>,
                                selection: &mut Selection,
                                lobes: &[&[Lobe]],
                                loosened: &[f64]| {
                        let lanes = padded_lanes(range.len());
                        clock.time(1, || reconstruct_tile_into(method.as_ref(), shared.as_ref(), stack, &target, range.clone(), lanes, values))?;
                        let beyond = if lobes.is_empty() { Vec::new() } else { clock.time(5, || lobe_energy(values, lanes, lobes, &grid_cells)) };
                        clock.time(2, || compressor.transform_lanes(values, lanes));
                        Ok::<_, JobError>(clock.time(3, || compressor.select_lanes(values, lanes, range.len(), selection, &beyond, loosened)))
                    };
                    let mut done: Vec<Block> = blocks
                        .par_iter()
                        .map_init(
                            || (Vec::new(), Selection::default()),
                            |(values, selection), (_, sub)| -> Result<Block, JobError> {
                                super::go_on(progress)?;
                                // With lobes, the block's samples are copied and the lobes
                                // taken off them; the smooth rest goes on as any pixel.
                                let (lobes, rest) = match &spec.lobes {
                                    None => (Vec::new(), None),
                                    Some(rule) => {
                                        let (fits, rest) = clock.time(5, || lobe::take_off(&stack, sub.clone(), &directions, view, rule));
                                        tally.count(&fits);
                                        (fits.into_iter().map(|fit| fit.lobes).collect::<Vec<_>>(), Some(rest))
                                    }
                                };
                                let (from, within) = match &rest {
                                    None => (&stack, sub.clone()),
                                    Some(rest) => (rest, 0..sub.len()),
                                };
                                let block = match &auto {
                                    None => {
                                        let lobes_of: Vec<&[Lobe]> = lobes.iter().map(Vec::as_slice).collect();
                                        let pixels = full(from, within, values, selection, &lobes_of, &[])?;
                                        progress.advance(sub.len() as u64);
                                        Block { made: Chosen { pixels, ..Chosen::default() }, lobes, rest: None }
                                    }
                                    Some(auto) => {
                                        let chosen = clock.time(1, || lattice_pixels(auto, from, within.clone(), grid.len(), spec.rule, &models));
                                        progress.advance((sub.len() - chosen.deep.len()) as u64);
                                        Block { made: chosen, lobes, rest }
                                    }
                                };
                                Ok(block)
                            },
                        )
                        .collect::<Result<_, _>>()?;
                    // `auto`'s pixels at the full depth, pooled from the batch's blocks into
                    // whole blocks: a block's few of them alone would be padded to a whole
                    // one (see `padded_lanes`) and cost as much as `mba`'s block.
                    let pool: Vec<(usize, usize)> = done.iter().enumerate().flat_map(|(i, block)| block.made.deep.iter().map(move |&k| (i, k))).collect();
                    let pooled: Vec<Vec<Sparse>> = pool
                        .par_chunks(step)
                        .map_init(
                            || (Vec::new(), Selection::default()),
                            |(values, selection), part| -> Result<Vec<Sparse>, JobError> {
                                let gathered = clock.time(1, || {
                                    pooled(&done, part, &stack.directions, |i| match &done[i].rest {
                                        None => (&stack, blocks[i].1.start),
                                        Some(rest) => (rest, 0),
                                    })
                                });
                                let lobes: Vec<&[Lobe]> = part.iter().filter_map(|&(i, k)| done[i].lobes.get(k).map(Vec::as_slice)).collect();
                                let loosened: Vec<f64> = part.iter().map(|&(i, k)| done[i].made.loosened[k]).collect();
                                let pixels = full(&gathered, 0..part.len(), values, selection, &lobes, &loosened)?;
                                progress.advance(part.len() as u64);
                                Ok(pixels)
                            },
                        )
                        .collect::<Result<_, _>>()?;
                    for (&(i, k), pixel) in pool.iter().zip(pooled.into_iter().flatten()) {
                        done[i].made.pixels[k] = pixel;
                    }
                    // Into tiles of image pixels (background pixels keep nothing).
                    let mut cells: Vec<Vec<Sparse>> =
                        batch.clone().map(|t| vec![Sparse::default(); ((t + 1) * TILE_PIXELS).min(pixels) - t * TILE_PIXELS]).collect();
                    let mut lobe_cells: Vec<Vec<Vec<Lobe>>> =
                        if spec.lobes.is_some() { cells.iter().map(|c| vec![Vec::new(); c.len()]).collect() } else { vec![Vec::new(); cells.len()] };
                    for ((t, sub), Block { made: Chosen { pixels: block, .. }, lobes, .. }) in blocks.iter().zip(done) {
                        let (image, within) = (bands.tile_pixels(*t), bands.in_band(b, *t));
                        for (i, (k, pixel)) in sub.clone().zip(block).enumerate() {
                            kept += pixel.indices.len();
                            let at = image[k - within.start] - t * TILE_PIXELS;
                            cells[t - batch.start][at] = pixel;
                            if let Some(l) = lobes.get(i) {
                                lobe_cells[t - batch.start][at] = l.clone();
                            }
                        }
                    }
                    for tile in cells.into_iter().zip(lobe_cells) {
                        // A closed channel: the writer failed, and says why below.
                        if to_writer.send(tile).is_err() {
                            return Ok(());
                        }
                    }
                }
            }
            Ok(())
        })();
        drop(to_writer);
        let wrote = written.join().unwrap_or_else(|_| Err(JobError::Failed("the field writer stopped unexpectedly".into())));
        made.and(wrote)
    })?;
    progress.finish();
    let bytes = std::fs::metadata(&spec.out).map(|m| m.len()).unwrap_or(0);
    let peak_memory_mb = super::peak_memory_mb();
    let seconds = started.elapsed().as_secs_f64();
    tracing::info!("peak memory {peak_memory_mb:.0} MB");
    let loosened = models.loosened();
    let models = models.shares(in_run, &spec.method.to_string());
    Ok(Processed {
        pixels: in_run,
        average_coefficients: kept as f64 / in_run.max(1) as f64,
        bytes,
        seconds,
        peak_memory_mb,
        stage_seconds: clock.seconds(),
        models,
        lobes: spec.lobes.map(|_| tally.shares()),
        loosened,
    })
}

/// A block of a batch once its pixels are made, but for `auto`'s at the full depth: its
/// pixels as [`lattice_pixels`] left them (every one made, for any other method), its lobes
/// (with --lobes), and, with `auto`, the samples with the lobes taken off, which [`pooled`]
/// makes the full-depth pixels' samples from.
struct Block {
    made: Chosen,
    lobes: Vec<Vec<Lobe>>,
    /// The block's samples with the lobes taken off (with --lobes and `auto`).
    rest: Option<SampleStack>,
}

/// The samples of the pixels `part` (`(block, index in it)`) of `blocks`, copied from each
/// block's held-out input, which holds them side by side, instead of gathered again from
/// rows a band's width apart. Validity is read from the pixel's own stack (`source(block)`:
/// the stack and the block's first pixel in it) only for a pixel with invalid samples,
/// which the input holds as zeros, as [`SampleStack::tile_in`] would.
fn pooled<'a>(blocks: &[Block], part: &[(usize, usize)], directions: &[[f64; 3]], source: impl Fn(usize) -> (&'a SampleStack, usize)) -> SampleStack {
    let samples = directions.len();
    let mut values = Vec::with_capacity(samples * part.len() * 3);
    let mut valid = Vec::with_capacity(samples * part.len());
    for s in 0..samples {
        for &(b, k) in part {
            let block = &blocks[b];
            let lanes = block.made.input.len() / samples;
            values.extend_from_slice(&block.made.input[s * lanes + 3 * k..s * lanes + 3 * k + 3]);
            valid.push(
                block.made.whole[k] || {
                    let (stack, start) = source(b);
                    stack.valid[s * stack.pixels + start + k]
                },
            );
        }
    }
    SampleStack { directions: directions.to_vec(), pixels: part.len(), values, valid }
}

/// How many pixels `auto` gave each model: MBA stopped after 1, 2, … levels, then the full
/// depth (the last); and how many of the full depth's took a threshold looser than the
/// rule's, and its sum in units of [`LOOSENED_UNIT`] (an integer, so that the sum is the
/// same in whatever order the threads add to it).
struct Models {
    counts: Vec<AtomicU64>,
    /// The rule's threshold (None: a number of coefficients, which nothing loosens).
    rule: Option<f64>,
    loosened: AtomicU64,
    loosened_units: AtomicU64,
}

/// The unit [`Models`] sums loosened thresholds in.
const LOOSENED_UNIT: f64 = 1e-12;

impl Models {
    fn new(levels: usize, rule: Rule) -> Models {
        let rule = match rule {
            Rule::Threshold(t) => Some(t),
            Rule::Coeffs(_) => None,
        };
        Models { counts: (0..levels.max(1)).map(|_| AtomicU64::new(0)).collect(), rule, loosened: AtomicU64::new(0), loosened_units: AtomicU64::new(0) }
    }

    /// A pixel of `model` whose threshold may be loosened to `threshold`.
    fn count(&self, model: Model, threshold: f64) {
        let k = match model {
            Model::Lattice(l) => l - 1,
            Model::Full => self.counts.len() - 1,
        };
        self.counts[k].fetch_add(1, Ordering::Relaxed);
        if let Some(rule) = self.rule {
            if model == Model::Full && threshold > rule {
                self.loosened.fetch_add(1, Ordering::Relaxed);
                self.loosened_units.fetch_add((threshold / LOOSENED_UNIT).round() as u64, Ordering::Relaxed);
            }
        }
    }

    /// How many full-depth pixels took a looser threshold than the rule's, and its mean;
    /// None if none did.
    fn loosened(&self) -> Option<(usize, f64)> {
        let n = self.loosened.load(Ordering::Relaxed);
        (n > 0).then(|| (n as usize, self.loosened_units.load(Ordering::Relaxed) as f64 * LOOSENED_UNIT / n as f64))
    }

    /// Each model's name and pixels, those of none left out; all `pixels` under `method`
    /// when nothing was counted (every method but `auto`).
    fn shares(&self, pixels: usize, method: &str) -> Vec<(String, usize)> {
        let counted: Vec<usize> = self.counts.iter().map(|c| c.load(Ordering::Relaxed) as usize).collect();
        if counted.iter().sum::<usize>() == 0 {
            return vec![(method.to_string(), pixels)];
        }
        let last = counted.len() - 1;
        counted
            .into_iter()
            .enumerate()
            .filter(|&(_, n)| n > 0)
            .map(|(k, n)| (if k == last { Model::Full } else { Model::Lattice(k + 1) }.name_in(method), n))
            .collect()
    }
}

/// What [`lattice_pixels`] made of a block (for any other method than `auto`, its
/// pixels alone, the rest empty).
#[derive(Default)]
struct Chosen {
    /// Every pixel's coefficients, the full depth's still empty.
    pixels: Vec<Sparse>,
    /// The pixels at the full depth (indices into the block).
    deep: Vec<usize>,
    /// The held-out test's input: the block as [`SampleStack::tile_in`] lays it out.
    input: Vec<f32>,
    /// Whether each pixel has every sample valid.
    whole: Vec<bool>,
    /// Each pixel's threshold loosened by its full depth's held-out error
    /// ([`AutoOperator::loosened_threshold`]); 0 for a pixel not tested.
    loosened: Vec<f64>,
}

/// `auto` on the pixels `range` of `stack`: each one's model by its held-out test (the full
/// depth for a pixel with samples to leave out, which `mba` handles); the pixels that stop
/// short keep their lattice, its controls indexed after the grid's `cells`, unless `rule`
/// keeps K coefficients and the lattice has more controls than K: such a pixel would
/// hold more than `mba`'s, so it takes the full depth, cut to K as `mba`'s is.
fn lattice_pixels(auto: &AutoOperator, stack: &SampleStack, range: std::ops::Range<usize>, cells: usize, rule: Rule, models: &Models) -> Chosen {
    let lanes = padded_lanes(range.len());
    let input = stack.tile_in(range.clone(), lanes);
    let Verdict { models: mut chosen, held_out } = auto.choose(&input, lanes);
    chosen.truncate(range.len());
    let whole = stack.whole(range.clone());
    let mut loosened = Vec::with_capacity(range.len());
    for ((m, &e), &whole) in chosen.iter_mut().zip(&held_out).zip(&whole) {
        // A pixel with samples missing was tested on zeros in their place: the full depth,
        // at the rule's threshold.
        if !whole {
            *m = Model::Full;
        }
        if let (Model::Lattice(level), Rule::Coeffs(k)) = (*m, rule) {
            if auto.lattices().controls(level) > k {
                *m = Model::Full;
            }
        }
        let t = if whole { auto.loosened_threshold(e) } else { 0.0 };
        models.count(*m, t);
        loosened.push(t);
    }
    let mut pixels = vec![Sparse::default(); range.len()];
    let shallow: Vec<usize> = (0..range.len()).filter(|&j| chosen[j] != Model::Full).collect();
    if !shallow.is_empty() {
        // Their lanes side by side, fitted together (padded, the padding's model the full
        // depth, which `fit_lattices` leaves alone).
        let narrow_lanes = padded_lanes(shallow.len());
        let mut narrow = vec![0f32; stack.samples() * narrow_lanes];
        for (to, row) in narrow.chunks_exact_mut(narrow_lanes).zip(input.chunks_exact(lanes)) {
            for (k, &j) in shallow.iter().enumerate() {
                to[3 * k..3 * k + 3].copy_from_slice(&row[3 * j..3 * j + 3]);
            }
        }
        let mut their: Vec<Model> = shallow.iter().map(|&j| chosen[j]).collect();
        their.resize(narrow_lanes / 3, Model::Full);
        let lattices = auto.lattices();
        auto.fit_lattices(&narrow, narrow_lanes, &their, |k, level, values| {
            let first = cells + lattices.offset(level);
            pixels[shallow[k]] = Sparse { indices: (first..first + lattices.controls(level)).map(|i| i as u16).collect(), values };
        });
    }
    let deep = (0..range.len()).filter(|&j| chosen[j] == Model::Full).collect();
    Chosen { pixels, deep, input, whole, loosened }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_as_one_based_i_of_n_and_split_the_tiles_end_to_end() {
        assert_eq!("2/7".parse::<Shard>(), Ok(Shard { index: 2, count: 7 }));
        for bad in ["0/3", "4/3", "3", "a/b", "1/0", ""] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        for (tiles, count) in [(48, 1), (48, 7), (2, 3), (0, 2)] {
            let ranges: Vec<_> = (1..=count).map(|index| Shard { index, count }.tiles(tiles)).collect();
            assert_eq!(ranges[0].start, 0);
            assert_eq!(ranges[count - 1].end, tiles);
            assert!(ranges.windows(2).all(|w| w[0].end == w[1].start), "{ranges:?}");
        }
    }

    #[test]
    fn only_full_depth_pixels_past_a_threshold_rule_count_as_loosened() {
        let models = Models::new(6, Rule::Threshold(0.002));
        for (model, t) in [(Model::Full, 0.01), (Model::Full, 0.004), (Model::Full, 0.002), (Model::Full, 0.0), (Model::Lattice(5), 0.01)] {
            models.count(model, t);
        }
        let (n, mean) = models.loosened().unwrap();
        assert_eq!(n, 2);
        assert!((mean - 0.007).abs() < 1e-12, "{mean}");
        assert_eq!(models.shares(5, "auto"), vec![("mba5".to_string(), 1), ("mba".to_string(), 4)]);
        let by_count = Models::new(6, Rule::Coeffs(256));
        by_count.count(Model::Full, 0.01);
        assert_eq!(by_count.loosened(), None);
    }

    #[test]
    fn a_slurm_array_task_is_its_shard_whatever_the_array_starts_at() {
        let env = |id: &'static str, min: &'static str, count: &'static str| {
            move |k: &str| match k {
                "SLURM_ARRAY_TASK_ID" => Some(id.to_string()),
                "SLURM_ARRAY_TASK_MIN" => Some(min.to_string()),
                "SLURM_ARRAY_TASK_COUNT" => Some(count.to_string()),
                _ => None,
            }
        };
        assert_eq!(Shard::from_slurm(env("0", "0", "4")), Ok(Shard { index: 1, count: 4 }));
        assert_eq!(Shard::from_slurm(env("4", "1", "4")), Ok(Shard { index: 4, count: 4 }));
        assert!(Shard::from_slurm(env("9", "1", "4")).is_err());
        assert_eq!(Shard::from_slurm(|_| None), Err(ShardError::NotInArray));
    }
}
