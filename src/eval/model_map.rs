//! The model map of a field: which model each pixel keeps (`process --method auto`'s MBA
//! lattice of L levels, or the full depth's wavelet coefficients), read from the field's
//! own indices, as a PNG with one colour per model.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::field::file::{FieldError, Reader};
use crate::field::Sparse;

/// What a pixel of a field keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kept {
    /// Nothing (a background pixel).
    Nothing,
    /// An MBA control lattice after this many levels.
    Lattice(usize),
    /// Wavelet coefficients (the method's full reconstruction).
    Wavelets,
}

impl Kept {
    /// Its name in reports: `mbaL` for a lattice, the field's method otherwise.
    pub fn name(&self, method: &str) -> String {
        match self {
            Kept::Nothing => "background".into(),
            Kept::Lattice(l) => format!("mba{l}"),
            Kept::Wavelets if method.starts_with("auto") => "mba".into(),
            Kept::Wavelets => method.to_string(),
        }
    }

    /// Its colour: black for nothing, white for wavelets, and the lattices from blue
    /// (one level) to red (eight).
    pub fn colour(&self) -> Rgb<u8> {
        const LATTICE: [[u8; 3]; 8] =
            [[49, 54, 149], [69, 117, 180], [116, 173, 209], [171, 217, 233], [254, 224, 144], [253, 174, 97], [244, 109, 67], [215, 48, 39]];
        match self {
            Kept::Nothing => Rgb([0, 0, 0]),
            Kept::Lattice(l) => Rgb(LATTICE[(l.max(&1) - 1).min(7)]),
            Kept::Wavelets => Rgb([255, 255, 255]),
        }
    }
}

/// Pixels per kind, in order of depth, and the map written to `out`.
pub fn model_map(field: &Path, out: &Path) -> Result<Vec<(Kept, usize)>, ModelMapError> {
    let mut reader = Reader::open(field)?;
    let header = reader.header.clone();
    let cells = header.grid_cols * header.grid_rows;
    let kept = |p: &Sparse| match (p.indices.first(), header.lattice) {
        (None, _) => Kept::Nothing,
        (Some(&i), Some(l)) if i as usize >= cells => l.level_of(i as usize - cells).map_or(Kept::Wavelets, Kept::Lattice),
        _ => Kept::Wavelets,
    };
    let mut image = RgbImage::new(header.width as u32, header.height as u32);
    let mut counts: std::collections::BTreeMap<Kept, usize> = Default::default();
    for t in 0..reader.tiles() {
        for (k, pixel) in reader.tile(t)?.iter().enumerate() {
            let p = t * header.tile_pixels + k;
            let what = kept(pixel);
            *counts.entry(what).or_default() += 1;
            image.put_pixel((p % header.width) as u32, (p / header.width) as u32, what.colour());
        }
    }
    image.save_with_format(out, image::ImageFormat::Png).map_err(|e| ModelMapError::Write { path: out.to_path_buf(), why: e.to_string() })?;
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
