//! The model map of a field: which model each pixel keeps (`process --method auto`'s MBA
//! lattice of L levels, or the full reconstruction's wavelet coefficients), read from the
//! field's own indices, as a PNG with one colour per model.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::field::file::{FieldError, Reader};
use crate::field::Sparse;
use crate::recon::auto::Model;

/// A model's colour (None: a background pixel, which keeps nothing): black for none, white
/// for the full reconstruction, and the lattices from blue (one level) to red (eight).
pub fn colour(model: Option<Model>) -> Rgb<u8> {
    const LATTICE: [[u8; 3]; 8] =
        [[49, 54, 149], [69, 117, 180], [116, 173, 209], [171, 217, 233], [254, 224, 144], [253, 174, 97], [244, 109, 67], [215, 48, 39]];
    match model {
        None => Rgb([0, 0, 0]),
        Some(Model::Lattice(l)) => Rgb(LATTICE[l.clamp(1, 8) - 1]),
        Some(Model::Full) => Rgb([255, 255, 255]),
    }
}

/// Pixels per model (None: background), in order of depth, and the map written to `out`.
pub fn model_map(field: &Path, out: &Path) -> Result<Vec<(Option<Model>, usize)>, ModelMapError> {
    let mut reader = Reader::open(field)?;
    let header = reader.header.clone();
    let cells = header.grid_cols * header.grid_rows;
    let model = |p: &Sparse| match (p.indices.first(), header.lattice) {
        (None, _) => None,
        (Some(&i), Some(l)) if i as usize >= cells => Some(l.level_of(i as usize - cells).map_or(Model::Full, Model::Lattice)),
        _ => Some(Model::Full),
    };
    let mut image = RgbImage::new(header.width as u32, header.height as u32);
    let mut counts: std::collections::BTreeMap<Option<Model>, usize> = Default::default();
    for t in 0..reader.tiles() {
        let (pixels, lobes) = reader.tile_with_lobes(t)?;
        let mut lobed = vec![false; pixels.len()];
        for &(at, _) in &lobes {
            if let Some(l) = lobed.get_mut(at) {
                *l = true;
            }
        }
        for (k, pixel) in pixels.iter().enumerate() {
            let p = t * header.tile_pixels + k;
            // A pixel of lobes alone (with --lobes, its smooth rest under the rule's
            // allowance) is an object pixel modelled in full, not background.
            let m = match model(pixel) {
                None if lobed[k] => Some(Model::Full),
                m => m,
            };
            *counts.entry(m).or_default() += 1;
            image.put_pixel((p % header.width) as u32, (p / header.width) as u32, colour(m));
        }
    }
    reflectrig_core::image_io::save_png(out, &image).map_err(|e| ModelMapError::Write { path: out.to_path_buf(), why: e.reason() })?;
    Ok(counts.into_iter().collect())
}

#[derive(Debug, thiserror::Error)]
pub enum ModelMapError {
    /// The field could not be read.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// The PNG could not be written.
    #[error("cannot write {}: {why}", path.display())]
    Write { path: std::path::PathBuf, why: String },
}
