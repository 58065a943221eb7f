//! Reading a finished dataset back for processing: its manifest, the class mask when the
//! simulator wrote one, and the samples as one [`SampleStack`] over chosen pixels.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::dataset::{Manifest, CLASSES};
use crate::recon::tile::SampleStack;

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The folder is not a dataset, or its manifest is unreadable.
    #[error(transparent)]
    Dataset(#[from] super::dataset::DatasetError),
    /// Samples of the plan are not on disk: the capture did not finish.
    #[error("{}: {missing} of {planned} samples are missing (first: {first}); finish the capture with `reflectrig capture --resume {}`", dir.display(), dir.display())]
    Incomplete { dir: PathBuf, missing: usize, planned: usize, first: String },
    /// A sample file is not a readable sample EXR of the dataset's size.
    #[error("{}: {message}", path.display())]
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
                return Err(ReadError::Classes {
                    path,
                    message: format!("{}×{} does not match the samples' {width}×{height}", img.width(), img.height()),
                });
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

    /// Every sample of `pixels` (image indices y·width + x), validated.
    pub fn stack(&self, pixels: &[usize]) -> Result<SampleStack, ReadError> {
        let per_sample: Vec<(Vec<f32>, Vec<bool>)> = self
            .manifest
            .sample
            .par_iter()
            .map(|s| {
                let path = self.dir.join(&s.file);
                let img = read_sample(&path).map_err(|message| ReadError::Sample { path: path.clone(), message })?;
                if (img.width, img.height) != (self.width, self.height) {
                    return Err(ReadError::Sample {
                        path,
                        message: format!("{}×{}, the dataset's samples are {}×{}", img.width, img.height, self.width, self.height),
                    });
                }
                let rgb = pixels.iter().flat_map(|&p| [img.rgb[3 * p], img.rgb[3 * p + 1], img.rgb[3 * p + 2]]).collect();
                let valid = pixels.iter().map(|&p| !img.clipped[p]).collect();
                Ok((rgb, valid))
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
