//! relight's and OpenLIME's web format (`../shared/rti-formats.md`): a folder with
//! `info.json` and one RGB JPEG per coefficient, `plane_j.jpg` holding coefficient j of R,
//! G and B (`colorspace: "rgb"`), rows from the top. Each of the 3 × terms planes has its
//! own scale and bias: a texel t = q / 255 decodes to (t − bias) · scale, in 0..1 display
//! units. PTM planes follow the web order [1, a, b, a², ab, b²]; HSH planes H0…H8.
//!
//! With tiles, each plane is also a deep-zoom pyramid (`plane_j.dzi` and
//! `plane_j_files/LEVEL/COL_ROW.jpg`), the layout the viewers use for big images; the
//! flat JPEGs are then left out.

use std::path::Path;

use serde::Serialize;

use super::coefficients::Coefficients;
use super::fit::{Basis, FitReport, Lights};
use super::ExportError;
use crate::dataset::read::Captured;

/// The JPEG quality of the planes (relight's default).
pub const QUALITY: u8 = 95;

/// Deep-zoom tiles: the size and overlap libvips and relight use.
pub const TILE_SIZE: usize = 254;
pub const TILE_OVERLAP: usize = 1;

/// The widest side a flat JPEG plane may have; beyond it, tiles are needed.
pub const MAX_JPEG_SIDE: usize = 65_535;

/// Plane bytes built per pass over the coefficients: planes are made this many at a time.
const PLANE_BUDGET: usize = 256 << 20;

/// For PTM: the `.ptm` order's index of each web plane (web [1, a, b, a², ab, b²] from
/// `.ptm` [a², b², ab, a, b, 1]).
const PTM_WEB_ORDER: [usize; 6] = [5, 3, 4, 0, 2, 1];

#[derive(Serialize)]
struct Material {
    scale: Vec<f64>,
    bias: Vec<f64>,
}

#[derive(Serialize)]
struct Info {
    width: usize,
    height: usize,
    format: &'static str,
    #[serde(rename = "type")]
    kind: &'static str,
    colorspace: &'static str,
    nplanes: usize,
    quality: u8,
    lights: Vec<f64>,
    materials: Vec<Material>,
}

/// The store's term held by web plane file `j`.
fn term_of(basis: Basis, j: usize) -> usize {
    match basis {
        Basis::Ptm => PTM_WEB_ORDER[j],
        Basis::Hsh { .. } => j,
    }
}

/// Fits `captured` to `lights` in `basis` and writes the web folder into `dir` (an empty
/// folder: the caller stages it).
pub fn export(
    captured: &Captured,
    lights: &Lights,
    basis: Basis,
    exposure: f64,
    tiles: bool,
    dir: &Path,
    progress: &dyn crate::jobs::ProgressSink,
) -> Result<FitReport, ExportError> {
    let (width, height) = (captured.width, captured.height);
    if !tiles && width.max(height) > MAX_JPEG_SIDE {
        return Err(ExportError::TooLarge(format!("{width} × {height} pixels: a JPEG plane is at most {MAX_JPEG_SIDE} pixels a side; give --tiles")));
    }
    let terms = basis.terms();
    let (store, report) = Coefficients::fitted(dir, captured, lights, basis, exposure, 1.0, progress)?;
    // Plane 3j + c: its range over the image; a flat plane decodes to its one value.
    let (mut scale, mut bias) = (Vec::new(), Vec::new());
    for j in 0..terms {
        for c in 0..3 {
            let (lo, hi) = store.range(c, term_of(basis, j));
            let range = f64::from(hi) - f64::from(lo);
            let s = if range > 0.0 { range } else { 1.0 };
            scale.push(s);
            bias.push(-f64::from(lo) / s);
        }
    }
    let plane_bytes = width * height * 3;
    let per_pass = (PLANE_BUDGET / plane_bytes.max(1)).clamp(1, terms);
    let mut values = Vec::new();
    for first in (0..terms).step_by(per_pass) {
        let group: Vec<usize> = (first..(first + per_pass).min(terms)).collect();
        let mut planes: Vec<Vec<u8>> = group.iter().map(|_| vec![0u8; plane_bytes]).collect();
        for y in 0..height {
            store.row(y, &mut values).map_err(ExportError::write(dir))?;
            for (plane, &j) in planes.iter_mut().zip(&group) {
                let k = term_of(basis, j);
                for x in 0..width {
                    for c in 0..3 {
                        let p = 3 * j + c;
                        let v = f64::from(values[(x * 3 + c) * terms + k]);
                        plane[(y * width + x) * 3 + c] = (255.0 * (v / scale[p] + bias[p])).round().clamp(0.0, 255.0) as u8;
                    }
                }
            }
        }
        for (plane, &j) in planes.into_iter().zip(&group) {
            if tiles {
                deep_zoom(&plane, width, height, dir, &format!("plane_{j}"))?;
            } else {
                let path = dir.join(format!("plane_{j}.jpg"));
                write_jpeg(&path, &plane, width, height)?;
            }
        }
    }
    let info = Info {
        width,
        height,
        format: "jpg",
        kind: match basis {
            Basis::Ptm => "ptm",
            Basis::Hsh { .. } => "hsh",
        },
        colorspace: "rgb",
        nplanes: 3 * terms,
        quality: QUALITY,
        lights: lights.directions.iter().flatten().copied().collect(),
        materials: vec![Material { scale, bias }],
    };
    let path = dir.join("info.json");
    let text = serde_json::to_string_pretty(&info).map_err(|e| ExportError::Write { path: path.clone(), message: e.to_string() })?;
    std::fs::write(&path, text).map_err(ExportError::write(&path))?;
    Ok(report)
}

/// Writes an 8-bit RGB image as a JPEG of [`QUALITY`].
pub(super) fn write_jpeg(path: &Path, rgb: &[u8], width: usize, height: usize) -> Result<(), ExportError> {
    let file = std::fs::File::create(path).map_err(ExportError::write(path))?;
    let mut out = std::io::BufWriter::new(file);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, QUALITY)
        .encode(rgb, width as u32, height as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| ExportError::Write { path: path.to_path_buf(), message: e.to_string() })?;
    std::io::Write::flush(&mut out).map_err(ExportError::write(path))
}

/// The deep-zoom level count of an image: level L is the image halved (rounding up)
/// `levels − 1 − L` times, level 0 is 1 × 1.
pub fn levels(width: usize, height: usize) -> usize {
    let mut side = width.max(height).max(1);
    let mut levels = 1;
    while side > 1 {
        side = side.div_ceil(2);
        levels += 1;
    }
    levels
}

/// Writes `name.dzi` and `name_files/LEVEL/COL_ROW.jpg` for one RGB plane.
fn deep_zoom(rgb: &[u8], width: usize, height: usize, dir: &Path, name: &str) -> Result<(), ExportError> {
    let dzi = dir.join(format!("{name}.dzi"));
    let xml = format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<Image xmlns=\"http://schemas.microsoft.com/deepzoom/2008\" Format=\"jpg\" Overlap=\"{TILE_OVERLAP}\" TileSize=\"{TILE_SIZE}\">\n  <Size Width=\"{width}\" Height=\"{height}\"/>\n</Image>\n"
    );
    std::fs::write(&dzi, xml).map_err(ExportError::write(&dzi))?;
    let mut level = levels(width, height) - 1;
    let (mut image, mut w, mut h) = (rgb.to_vec(), width, height);
    loop {
        let folder = dir.join(format!("{name}_files/{level}"));
        std::fs::create_dir_all(&folder).map_err(ExportError::write(&folder))?;
        for row in 0..h.div_ceil(TILE_SIZE) {
            for col in 0..w.div_ceil(TILE_SIZE) {
                let x0 = (col * TILE_SIZE).saturating_sub(TILE_OVERLAP);
                let y0 = (row * TILE_SIZE).saturating_sub(TILE_OVERLAP);
                let x1 = ((col + 1) * TILE_SIZE + TILE_OVERLAP).min(w);
                let y1 = ((row + 1) * TILE_SIZE + TILE_OVERLAP).min(h);
                let tile: Vec<u8> = (y0..y1).flat_map(|y| image[(y * w + x0) * 3..(y * w + x1) * 3].iter().copied()).collect();
                write_jpeg(&folder.join(format!("{col}_{row}.jpg")), &tile, x1 - x0, y1 - y0)?;
            }
        }
        if level == 0 {
            return Ok(());
        }
        (image, w, h) = halve(&image, w, h);
        level -= 1;
    }
}

/// The image at half size (rounding up): each pixel the mean of the up to 2 × 2 it covers.
fn halve(rgb: &[u8], width: usize, height: usize) -> (Vec<u8>, usize, usize) {
    let (w, h) = (width.div_ceil(2), height.div_ceil(2));
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let (mut sum, mut count) = (0u32, 0u32);
                for (sx, sy) in [(2 * x, 2 * y), (2 * x + 1, 2 * y), (2 * x, 2 * y + 1), (2 * x + 1, 2 * y + 1)] {
                    if sx < width && sy < height {
                        sum += u32::from(rgb[(sy * width + sx) * 3 + c]);
                        count += 1;
                    }
                }
                out[(y * w + x) * 3 + c] = ((sum + count / 2) / count) as u8;
            }
        }
    }
    (out, w, h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deep_zoom_levels_run_from_one_pixel_to_the_full_image() {
        assert_eq!(levels(1, 1), 1);
        assert_eq!(levels(2, 1), 2);
        assert_eq!(levels(48, 36), 7); // 48, 24, 12, 6, 3, 2, 1
        assert_eq!(levels(6000, 4000), 14);
    }

    #[test]
    fn halving_an_odd_image_averages_what_each_pixel_covers() {
        let rgb: Vec<u8> = (0..3 * 3).flat_map(|i| [i as u8 * 10; 3]).collect();
        let (half, w, h) = halve(&rgb, 3, 3);
        assert_eq!((w, h), (2, 2));
        // Top left: (0 + 10 + 30 + 40) / 4; bottom right: the corner pixel alone.
        assert_eq!(half[0], 20);
        assert_eq!(half[(3) * 3], 80);
    }
}
