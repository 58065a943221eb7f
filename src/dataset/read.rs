//! Reading a finished dataset back for processing: its manifest, the class mask when the
//! simulator wrote one, and the samples as one [`SampleStack`] over chosen pixels.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::{Manifest, PlannedSample, CLASSES};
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
            let first = dir.join(&manifest.sample[0].file);
            let s = read_sample(&first).map_err(|message| ReadError::Sample { path: first, message })?;
            (width, height) = (s.width, s.height);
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
        Ok(Captured { dir: dir.to_path_buf(), manifest, width, height, classes })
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

    /// One planned sample's image, checked to be of the dataset's size.
    pub fn sample(&self, planned: &PlannedSample) -> Result<SampleImage, ReadError> {
        let path = self.dir.join(&planned.file);
        let img = read_sample(&path).map_err(|message| ReadError::Sample { path: path.clone(), message })?;
        if (img.width, img.height) != (self.width, self.height) {
            return Err(ReadError::Sample {
                path, message: format!("{}×{}, the dataset's samples are {}×{}", img.width, img.height, self.width, self.height)
            });
        }
        Ok(img)
    }

    /// Every sample of `pixels` (image indices y·width + x), validated.
    pub fn stack(&self, pixels: &[usize]) -> Result<SampleStack, ReadError> {
        let per_sample: Vec<(Vec<f32>, Vec<bool>)> = self
            .manifest
            .sample
            .par_iter()
            .map(|s| {
                let img = self.sample(s)?;
                let rgb = pixels.iter().flat_map(|&p| [img.rgb[3 * p], img.rgb[3 * p + 1], img.rgb[3 * p + 2]]).collect();
                let valid = pixels.iter().map(|&p| !img.clipped[p]).collect();
                Ok::<_, ReadError>((rgb, valid))
            })
            .collect::<Result<_, _>>()?;
        let mut values = Vec::with_capacity(per_sample.len() * pixels.len() * 3);
        let mut valid = Vec::with_capacity(per_sample.len() * pixels.len());
        for (v, m) in per_sample {
            values.extend(v);
            valid.extend(m);
        }
        let mut stack = SampleStack { directions: self.directions(), pixels: pixels.len(), values, valid };
        stack.validate();
        Ok(stack)
    }
}

/// A dataset's samples rearranged on disk tile by tile (a tile: the object pixels of a run
/// of image pixels), so that processing reads each tile's samples in one piece and holds
/// one tile at a time, whatever the image size. Built in one pass over the sample files;
/// the temporary file goes away with the store.
pub struct TileStore {
    file: tempfile::NamedTempFile,
    directions: Vec<[f64; 3]>,
    /// `bounds[t]..bounds[t+1]`: tile t's pixels, as indices into `pixels`.
    bounds: Vec<usize>,
    pixels: Vec<usize>,
}

/// Bytes per pixel and sample in the store: f32 RGB and a validity byte.
const STORED: usize = 13;

impl TileStore {
    pub fn tiles(&self) -> usize {
        self.bounds.len() - 1
    }

    /// Image indices of tile `t`'s pixels.
    pub fn pixels(&self, t: usize) -> &[usize] {
        &self.pixels[self.bounds[t]..self.bounds[t + 1]]
    }

    fn offset(&self, t: usize) -> u64 {
        (self.bounds[t] * self.directions.len() * STORED) as u64
    }

    /// The samples of tile `t`, validated.
    pub fn stack(&self, t: usize) -> Result<SampleStack, ReadError> {
        use std::os::unix::fs::FileExt;
        let (n, len) = (self.directions.len(), self.bounds[t + 1] - self.bounds[t]);
        if len == 0 {
            // A tile of background only (the rows above an object) stores nothing.
            return Ok(SampleStack { directions: self.directions.clone(), pixels: 0, values: Vec::new(), valid: Vec::new() });
        }
        let mut bytes = vec![0u8; n * len * STORED];
        self.file
            .as_file()
            .read_exact_at(&mut bytes, self.offset(t))
            .map_err(|e| ReadError::Sample { path: self.file.path().to_path_buf(), message: e.to_string() })?;
        let mut values = Vec::with_capacity(n * len * 3);
        let mut valid = Vec::with_capacity(n * len);
        for block in bytes.chunks_exact(len * STORED) {
            let (v, m) = block.split_at(len * 12);
            values.extend(v.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
            valid.extend(m.iter().map(|&b| b != 0));
        }
        let mut stack = SampleStack { directions: self.directions.clone(), pixels: len, values, valid };
        stack.validate();
        Ok(stack)
    }
}

impl Captured {
    /// Rearranges the samples of `pixels` (image indices, ascending) into a [`TileStore`]
    /// in `dir`, one tile per `tile_pixels` image pixels.
    pub fn tile_store(&self, pixels: &[usize], tile_pixels: usize, dir: &Path) -> Result<TileStore, ReadError> {
        use std::os::unix::fs::FileExt;
        let io = |e: std::io::Error| ReadError::Sample { path: dir.to_path_buf(), message: format!("temporary tile store: {e}") };
        let file = tempfile::NamedTempFile::new_in(dir).map_err(io)?;
        let tiles = (self.width * self.height).div_ceil(tile_pixels.max(1));
        let bounds: Vec<usize> = (0..=tiles).map(|t| pixels.partition_point(|&p| p < t * tile_pixels)).collect();
        let n = self.manifest.sample.len();
        let store = TileStore { file, directions: self.directions(), bounds, pixels: pixels.to_vec() };
        store.file.as_file().set_len((pixels.len() * n * STORED) as u64).map_err(io)?;
        self.manifest.sample.par_iter().enumerate().try_for_each(|(s, planned)| {
            let img = self.sample(planned)?;
            for t in 0..tiles {
                let px = store.pixels(t);
                let mut block = Vec::with_capacity(px.len() * STORED);
                for &p in px {
                    for c in 0..3 {
                        block.extend_from_slice(&img.rgb[3 * p + c].to_le_bytes());
                    }
                }
                block.extend(px.iter().map(|&p| u8::from(!img.clipped[p])));
                let at = store.offset(t) + (s * px.len() * STORED) as u64;
                store.file.as_file().write_all_at(&block, at).map_err(io)?;
            }
            Ok::<_, ReadError>(())
        })?;
        Ok(store)
    }
}
