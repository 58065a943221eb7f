//! Reading a finished dataset back for processing: its manifest, the class mask when the
//! simulator wrote one, and the samples as one [`SampleStack`] over chosen pixels.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use reflectrig_core::sphere::{direction_from_az_el, CameraFrame};

use super::inflate::BlockInflater;
use super::{Manifest, CLASSES};
use crate::recon::tile::SampleStack;

/// The most pixels a sample may have (a 64-megapixel camera); a header that declares more
/// is refused before anything is allocated for it.
pub const MAX_SAMPLE_PIXELS: usize = 1 << 26;

/// Image pixels per tile: the unit in which processing reads the samples and a field
/// file stores its pixels.
pub const TILE_PIXELS: usize = 1024;

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The folder is not a dataset, or its manifest is unreadable.
    #[error(transparent)]
    Dataset(#[from] super::DatasetError),
    /// Samples of the plan are not on disk: the capture did not finish.
    #[error("{}: {missing} of {planned} samples are missing (first: {first}); finish the capture with `reflectrig capture --resume {}`", dir.display(), dir.display())]
    Incomplete { dir: PathBuf, missing: usize, planned: usize, first: String },
    /// A sample file is not a readable sample EXR of the dataset's size.
    #[error("{}: {message}; a capture's damaged sample is taken again by `reflectrig capture --resume DATASET --verify`", path.display())]
    Sample { path: PathBuf, message: String },
    /// The class mask is unreadable or of the wrong size.
    #[error("{}: {message}", path.display())]
    Classes { path: PathBuf, message: String },
    /// The manifest's rig config does not say where the camera stands.
    #[error("{}: the manifest's rig config gives no usable [camera] azimuth_deg and elevation_deg: {message}", path.display())]
    Camera { path: PathBuf, message: String },
}

/// One sample file: RGB interleaved, and the mask of channels clipped in every exposure.
pub struct SampleImage {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<f32>,
    pub clipped: Vec<bool>,
}

/// Reads a sample EXR: channels R, G, B (f32 or f16) and, if present, `clipped`.
pub fn read_sample(path: &Path) -> Result<SampleImage, String> {
    use exr::prelude::*;
    reflectrig_core::image_io::check_exr_size(path, MAX_SAMPLE_PIXELS).map_err(|e| e.to_string())?;
    let image = read_first_flat_layer_from_file(path).map_err(|e| e.to_string())?;
    let layer = image.layer_data;
    let (width, height) = (layer.size.width(), layer.size.height());
    let n = width * height;
    let mut rgb = vec![0f32; 3 * n];
    let mut clipped = vec![false; n];
    let mut found = 0;
    for channel in &layer.channel_data.list {
        let name = channel.name.to_string();
        let c = match name.as_str() {
            "R" => 0,
            "G" => 1,
            "B" => 2,
            "clipped" => {
                for (i, m) in clipped.iter_mut().enumerate() {
                    *m = channel.sample_data.value_by_flat_index(i).to_f32() != 0.0;
                }
                continue;
            }
            _ => continue,
        };
        found += 1;
        for i in 0..n {
            rgb[3 * i + c] = channel.sample_data.value_by_flat_index(i).to_f32();
        }
    }
    if found != 3 {
        return Err("not an RGB image (needs channels R, G and B)".into());
    }
    Ok(SampleImage { width, height, rgb, clipped })
}

/// A dataset opened for processing.
pub struct Captured {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub width: usize,
    pub height: usize,
    /// The simulator's class mask (grey 0 background, 85 diffuse, 170 shadowed, 255
    /// specular), when the dataset has one.
    pub classes: Option<Vec<u8>>,
    /// Whether non-finite samples were said in the log: once, not once per band.
    non_finite_said: std::sync::atomic::AtomicBool,
}

impl Captured {
    /// Opens `dir`; refuses an unfinished capture.
    pub fn open(dir: &Path) -> Result<Captured, ReadError> {
        let manifest = Manifest::read(dir)?;
        let missing: Vec<&str> = manifest.sample.iter().filter(|s| !dir.join(&s.file).is_file()).map(|s| s.file.as_str()).collect();
        if !missing.is_empty() {
            return Err(ReadError::Incomplete {
                dir: dir.to_path_buf(),
                missing: missing.len(),
                planned: manifest.sample.len(),
                first: missing[0].to_string(),
            });
        }
        let (mut width, mut height) = (manifest.width, manifest.height);
        if width == 0 || height == 0 {
            // The first sample's header says; its pixels are read with the rest.
            let first = dir.join(&manifest.sample[0].file);
            (width, height) = reflectrig_core::image_io::check_exr_size(&first, MAX_SAMPLE_PIXELS)
                .map_err(|e| ReadError::Sample { path: first.clone(), message: e.to_string() })?;
        }
        let path = dir.join(CLASSES);
        let classes = if path.is_file() {
            let img = image::open(&path).map_err(|e| ReadError::Classes { path: path.clone(), message: e.to_string() })?.to_luma8();
            if (img.width() as usize, img.height() as usize) != (width, height) {
                return Err(ReadError::Classes { path, message: format!("{}×{} does not match the samples' {width}×{height}", img.width(), img.height()) });
            }
            Some(img.into_raw())
        } else {
            None
        };
        Ok(Captured { dir: dir.to_path_buf(), manifest, width, height, classes, non_finite_said: Default::default() })
    }

    /// The frame of the camera that took the samples: from the rig config the capture
    /// recorded, or the identity for an imported dataset (an `.lp` file's directions are
    /// already in the camera's frame).
    pub fn camera_frame(&self) -> Result<CameraFrame, ReadError> {
        if self.manifest.config_toml.is_empty() {
            return Ok(CameraFrame::IDENTITY);
        }
        // Only the two keys: the rest of the config is the capture's business, and a build
        // without the simulator must still read a simulated capture's camera.
        #[derive(serde::Deserialize)]
        struct Config {
            camera: Camera,
        }
        #[derive(serde::Deserialize)]
        struct Camera {
            azimuth_deg: f64,
            elevation_deg: f64,
        }
        let path = self.dir.join(super::MANIFEST);
        let camera = |message: String| ReadError::Camera { path: path.clone(), message };
        let config: Config = toml::from_str(&self.manifest.config_toml).map_err(|e| camera(e.message().to_string()))?;
        let (az, el) = (config.camera.azimuth_deg, config.camera.elevation_deg);
        if !(az.is_finite() && el.is_finite() && el > 0.0 && el <= 90.0) {
            return Err(camera(format!("azimuth {az}°, elevation {el}°")));
        }
        Ok(CameraFrame::looking_from(direction_from_az_el(az.to_radians(), el.to_radians())))
    }

    pub fn directions(&self) -> Vec<[f64; 3]> {
        self.manifest.sample.iter().map(|s| s.direction).collect()
    }

    /// The pixels of the object: not background in the class mask, or every pixel.
    pub fn object_pixels(&self) -> Vec<usize> {
        match &self.classes {
            Some(c) => (0..c.len()).filter(|&p| c[p] != 0).collect(),
            None => (0..self.width * self.height).collect(),
        }
    }

    /// Every sample of `pixels` (image indices y·width + x, in any order), validated: only
    /// the rows they lie in are read from each sample file, in parallel over the files.
    pub fn stack(&self, pixels: &[usize]) -> Result<SampleStack, ReadError> {
        Ok(self.stack_unless(pixels, &|| false)?.unwrap_or_else(|| unreachable!("never asked to stop")))
    }

    /// [`Captured::stack`], or `None` once `stopped` says so: it is asked before each
    /// sample file is read, so that a band of a camera-size capture (seconds of reading)
    /// does not hold up a stop.
    pub fn stack_unless(&self, pixels: &[usize], stopped: &(dyn Fn() -> bool + Sync)) -> Result<Option<SampleStack>, ReadError> {
        if let Some(&p) = pixels.iter().find(|&&p| p >= self.width * self.height) {
            return Err(ReadError::Sample { path: self.dir.clone(), message: format!("pixel {p} is outside the {}×{} image", self.width, self.height) });
        }
        if pixels.windows(2).all(|w| w[0] < w[1]) {
            return self.stack_ascending(pixels, stopped);
        }
        // Read in image order, then put each pixel where it was asked for.
        let mut sorted = pixels.to_vec();
        sorted.sort_unstable();
        sorted.dedup();
        let Some(read) = self.stack_ascending(&sorted, stopped)? else { return Ok(None) };
        let at: Vec<usize> = pixels.iter().map(|p| sorted.partition_point(|q| q < p)).collect();
        let mut values = Vec::with_capacity(read.samples() * pixels.len() * 3);
        let mut valid = Vec::with_capacity(read.samples() * pixels.len());
        for s in 0..read.samples() {
            for &k in &at {
                values.extend(read.rgb(s, k));
                valid.push(read.valid[s * read.pixels + k]);
            }
        }
        Ok(Some(SampleStack { directions: read.directions, pixels: pixels.len(), values, valid }))
    }

    /// Non-finite samples (written before the config refused a gain f32 cannot hold, or
    /// imported from such images) are dropped from their pixels by
    /// [`SampleStack::validate`], as clipped ones are; this says so, with the first file
    /// that holds them, once per dataset opened.
    fn say_non_finite(&self, per_sample: &[usize]) {
        let Some(first) = per_sample.iter().position(|&k| k > 0) else { return };
        if self.non_finite_said.swap(true, std::sync::atomic::Ordering::Relaxed) {
            return;
        }
        let files = per_sample.iter().filter(|&&k| k > 0).count();
        tracing::warn!(
            "{files} of {} sample files hold infinite or NaN values (the first: {}); those values are dropped from their pixels, as clipped ones are",
            per_sample.len(),
            self.dir.join(&self.manifest.sample[first].file).display()
        );
    }

    /// [`Captured::stack`] of pixels in ascending order.
    fn stack_ascending(&self, pixels: &[usize], stopped: &(dyn Fn() -> bool + Sync)) -> Result<Option<SampleStack>, ReadError> {
        let (n, p) = (self.manifest.sample.len(), pixels.len());
        let mut values = vec![0f32; n * p * 3];
        let mut valid = vec![true; n * p];
        if p > 0 {
            // `Err(None)`: asked to stop.
            let read = values.par_chunks_mut(p * 3).zip(valid.par_chunks_mut(p)).zip(self.manifest.sample.par_iter()).try_for_each(|((rgb, ok), planned)| {
                if stopped() {
                    return Err(None);
                }
                let path = self.dir.join(&planned.file);
                read_sample_pixels(&path, self.width, self.height, pixels, rgb, ok).map_err(|message| Some(ReadError::Sample { path, message }))
            });
            match read {
                Ok(()) => {}
                Err(None) => return Ok(None),
                Err(Some(e)) => return Err(e),
            }
        }
        let mut stack = SampleStack { directions: self.directions(), pixels: p, values, valid };
        let non_finite = stack.validate();
        self.say_non_finite(&non_finite);
        Ok(Some(stack))
    }
}

/// The rows of one sample file that `pixels` (image indices, ascending) lie in, read
/// straight from its line blocks (an EXR's blocks can be read alone): each pixel's RGB into
/// `rgb` (three per pixel) and, from the `clipped` channel, whether it is valid.
fn read_sample_pixels(path: &Path, width: usize, height: usize, pixels: &[usize], rgb: &mut [f32], valid: &mut [bool]) -> Result<(), String> {
    use exr::block::reader::ChunksReader;
    use exr::meta::attribute::SampleType;
    let (Some(&first), Some(&last)) = (pixels.first(), pixels.last()) else { return Ok(()) };
    let (y0, y1) = (first / width, last / width);
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let reader = exr::block::read(std::io::BufReader::new(file), false).map_err(|e| e.to_string())?;
    let header = reader.meta_data().headers.first().ok_or("no layer")?.clone();
    let size = (header.layer_size.width(), header.layer_size.height());
    if size != (width, height) {
        return Err(format!("{}×{}, the dataset's samples are {width}×{height}", size.0, size.1));
    }
    // Which of R, G, B (0..3) or the clipped mask (3) each channel is, and its type.
    let roles: Vec<(Option<usize>, SampleType)> = header
        .channels
        .list
        .iter()
        .map(|c| {
            let role = match c.name.to_string().as_str() {
                "R" => Some(0),
                "G" => Some(1),
                "B" => Some(2),
                "clipped" => Some(3),
                _ => None,
            };
            (role, c.sample_type)
        })
        .collect();
    for (role, name) in [(0, "R"), (1, "G"), (2, "B")] {
        if !roles.iter().any(|r| r.0 == Some(role)) {
            return Err(format!("not an RGB image (no channel {name})"));
        }
    }
    // Where each row's pixels start in `pixels`.
    let starts: Vec<usize> = (y0..=y1 + 1).map(|y| pixels.partition_point(|&p| p < y * width)).collect();
    let mut line = vec![0f32; width];
    let mut lines_read = 0usize;
    let chunks = reader
        .filter_chunks(false, |_, _, block| block.layer == 0 && block.pixel_position.y() <= y1 && block.pixel_position.y() + block.pixel_size.height() > y0)
        .map_err(|e| e.to_string())?;
    let meta = chunks.meta_data().clone();
    let mut inflater = BlockInflater::default();
    let read_lines = || -> exr::error::UnitResult {
        for chunk in chunks {
            let block = inflater.decompress(chunk?, &meta)?;
            for l in block.lines(&header.channels) {
                let y = l.location.position.y();
                let (Some(role), sample_type) = roles[l.location.channel] else { continue };
                if !(y0..=y1).contains(&y) {
                    continue;
                }
                if l.location.sample_count != width {
                    return Err(exr::error::Error::NotSupported("subsampled channels".into()));
                }
                match sample_type {
                    SampleType::F32 => l.read_samples_into_slice(&mut line)?,
                    SampleType::F16 => {
                        for (o, v) in line.iter_mut().zip(l.read_samples::<half::f16>()) {
                            *o = v?.to_f32();
                        }
                    }
                    SampleType::U32 => {
                        for (o, v) in line.iter_mut().zip(l.read_samples::<u32>()) {
                            *o = v? as f32;
                        }
                    }
                }
                let row = starts[y - y0]..starts[y - y0 + 1];
                if role < 3 {
                    lines_read += 1;
                    for k in row {
                        rgb[3 * k + role] = line[pixels[k] - y * width];
                    }
                } else {
                    for k in row {
                        valid[k] = line[pixels[k] - y * width] == 0.0;
                    }
                }
            }
            inflater.recycle(block.data);
        }
        Ok(())
    };
    read_lines().map_err(|e| e.to_string())?;
    let rows = y1 + 1 - y0;
    if lines_read != 3 * rows {
        return Err(format!("{} of the {} colour lines of rows {y0}..={y1} are in the file", lines_read, 3 * rows));
    }
    Ok(())
}

/// A run of tiles (a tile: the object pixels of `tile_pixels` consecutive image pixels)
/// split into bands that are read together: each band's samples fit the memory budget,
/// so that memory stays flat whatever the image size, and no copy of the samples is made.
pub struct Bands {
    /// `bounds[t]..bounds[t + 1]`: tile `first + t`'s pixels, as indices into `pixels`.
    bounds: Vec<usize>,
    pixels: Vec<usize>,
    first: usize,
    /// Tile ranges (absolute tile numbers), in order.
    pub bands: Vec<std::ops::Range<usize>>,
}

/// The samples of one band may take this much memory; with a band's working buffers and
/// the writer, a run stays well under 1 GB whatever the image size.
pub const BAND_BUDGET: usize = 384 << 20;

/// Bytes a band's samples take in memory per pixel and sample (f32 RGB and a validity).
pub const BAND_BYTES_PER_SAMPLE: usize = 13;

impl Bands {
    /// The bands of tiles `tiles` of `pixels` (image indices, ascending) in an image of
    /// `image_pixels`, for `samples` samples, each band's samples at most `budget` bytes
    /// (but at least one tile).
    pub fn new(pixels: &[usize], image_pixels: usize, tile_pixels: usize, tiles: std::ops::Range<usize>, samples: usize, budget: usize) -> Bands {
        let tile_pixels = tile_pixels.max(1);
        let bounds: Vec<usize> = (tiles.start..=tiles.end).map(|t| pixels.partition_point(|&p| p < (t * tile_pixels).min(image_pixels))).collect();
        let per_pixel = samples.max(1) * BAND_BYTES_PER_SAMPLE;
        let mut bands = Vec::new();
        let mut start = tiles.start;
        while start < tiles.end {
            let mut end = start + 1;
            while end < tiles.end && (bounds[end + 1 - tiles.start] - bounds[start - tiles.start]) * per_pixel <= budget {
                end += 1;
            }
            bands.push(start..end);
            start = end;
        }
        Bands { bounds, pixels: pixels.to_vec(), first: tiles.start, bands }
    }

    /// The object pixels of tile `t` (image indices).
    pub fn tile_pixels(&self, t: usize) -> &[usize] {
        &self.pixels[self.bounds[t - self.first]..self.bounds[t + 1 - self.first]]
    }

    /// The object pixels of band `b` (image indices), tile after tile.
    pub fn band_pixels(&self, b: usize) -> &[usize] {
        let r = &self.bands[b];
        &self.pixels[self.bounds[r.start - self.first]..self.bounds[r.end - self.first]]
    }

    /// Tile `t`'s pixels as a range of its band's stack.
    pub fn in_band(&self, b: usize, t: usize) -> std::ops::Range<usize> {
        let base = self.bounds[self.bands[b].start - self.first];
        self.bounds[t - self.first] - base..self.bounds[t + 1 - self.first] - base
    }
}
