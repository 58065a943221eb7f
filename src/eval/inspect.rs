//! Pictures of single pixels' reconstructed functions (the paper's figure 4): R over the
//! hemisphere, projected onto a disk by the paraboloid map (zenith in the centre, the
//! horizon on the rim, +x to the right, +y up), one PNG per pixel and method, and a contact
//! sheet of them all.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

use super::chart::{fill, text, text_width};
use crate::recon::tile::{for_each_tile, SampleStack};
use crate::recon::{ReconError, Reconstruction, Target};
use reflectrig_core::sphere::paraboloid;

/// Side of each disk picture, in pixels.
pub const SIDE: usize = 160;

/// How values become colours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Palette {
    /// The pixel's own colour, linear values scaled by its brightest sample, then sRGB.
    Colour,
    /// Luminance through a blue–green–yellow–red ramp, for seeing small differences.
    FalseColour,
}

/// The directions of the disk's pixels inside the unit circle, and where they go.
fn disk() -> (Vec<[f64; 3]>, Vec<usize>) {
    let mut dirs = Vec::new();
    let mut at = Vec::new();
    for y in 0..SIDE {
        for x in 0..SIDE {
            let u = (x as f64 + 0.5) / SIDE as f64 * 2.0 - 1.0;
            let v = 1.0 - (y as f64 + 0.5) / SIDE as f64 * 2.0;
            if u * u + v * v <= 1.0 {
                dirs.push(paraboloid::from_disk([u, v]));
                at.push(y * SIDE + x);
            }
        }
    }
    (dirs, at)
}

fn srgb(v: f32) -> u8 {
    (reflectrig_core::image_io::srgb_encode(v) * 255.0).round() as u8
}

fn ramp(t: f32) -> [u8; 3] {
    let stops = [[0.0, 0.0, 0.5], [0.0, 0.4, 1.0], [0.0, 0.8, 0.4], [1.0, 0.9, 0.0], [0.9, 0.1, 0.0]];
    let t = t.clamp(0.0, 1.0) * (stops.len() - 1) as f32;
    let i = (t.floor() as usize).min(stops.len() - 2);
    let f = t - i as f32;
    let c = |k: usize| ((stops[i][k] * (1.0 - f) + stops[i + 1][k] * f) * 255.0) as u8;
    [c(0), c(1), c(2)]
}

/// Renders pixel `p` of `stack` reconstructed by each method: one disk per method.
pub fn disks(methods: &[Box<dyn Reconstruction>], stack: &SampleStack, palette: Palette) -> Result<Vec<Vec<RgbImage>>, ReconError> {
    let (dirs, at) = disk();
    let target = Target::Points(dirs);
    // Scale: the brightest valid sample of each pixel is white (or red).
    let scale: Vec<f32> = (0..stack.pixels)
        .map(|p| {
            let m = (0..stack.samples())
                .filter(|&s| stack.valid[s * stack.pixels + p])
                .map(|s| stack.rgb(s, p).iter().copied().fold(0f32, f32::max))
                .fold(0f32, f32::max);
            if m > 0.0 && m.is_finite() {
                1.0 / m
            } else {
                1.0
            }
        })
        .collect();
    let mut out = vec![Vec::new(); stack.pixels];
    for method in methods {
        let (tiles, _) = for_each_tile(method.as_ref(), stack, &target, |range, values| {
            let lanes = range.len() * 3;
            range
                .clone()
                .enumerate()
                .map(|(i, p)| {
                    let mut img = RgbImage::from_pixel(SIDE as u32, SIDE as u32, Rgb([255, 255, 255]));
                    for (k, &pos) in at.iter().enumerate() {
                        let v = [0, 1, 2].map(|c| values[k * lanes + 3 * i + c].max(0.0) * scale[p]);
                        let colour = match palette {
                            Palette::Colour => v.map(srgb),
                            Palette::FalseColour => ramp(0.2126 * v[0] + 0.7152 * v[1] + 0.0722 * v[2]),
                        };
                        img.put_pixel((pos % SIDE) as u32, (pos / SIDE) as u32, Rgb(colour));
                    }
                    img
                })
                .collect::<Vec<_>>()
        })?;
        for (p, img) in tiles.into_iter().flatten().enumerate() {
            out[p].push(img);
        }
    }
    Ok(out)
}

/// Writes every disk as `x{X}_y{Y}_{method}.png` and a contact sheet (`contact-sheet.png`:
/// a row per pixel, a column per method); returns the sheet's path.
pub fn write(dir: &Path, pixels: &[(usize, usize)], methods: &[String], disks: &[Vec<RgbImage>]) -> Result<PathBuf, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let save = |img: &RgbImage, path: &Path| img.save_with_format(path, image::ImageFormat::Png).map_err(|e| format!("cannot write {}: {e}", path.display()));
    for (p, &(x, y)) in pixels.iter().enumerate() {
        for (m, name) in methods.iter().enumerate() {
            save(&disks[p][m], &dir.join(format!("x{x}_y{y}_{name}.png")))?;
        }
    }
    let (pad, label_w, head) = (8i64, 90i64, 24i64);
    let cell = SIDE as i64 + pad;
    let w = label_w + cell * methods.len() as i64 + pad;
    let h = head + cell * pixels.len() as i64 + pad;
    let mut sheet = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    let black = Rgb([0, 0, 0]);
    for (m, name) in methods.iter().enumerate() {
        let x = label_w + m as i64 * cell + (SIDE as i64 - text_width(name, 2)) / 2;
        text(&mut sheet, x, 6, name, 2, black);
    }
    for (p, &(px, py)) in pixels.iter().enumerate() {
        let y0 = head + p as i64 * cell;
        text(&mut sheet, 6, y0 + SIDE as i64 / 2 - 4, &format!("{px},{py}"), 1, black);
        for (m, disk) in disks[p].iter().enumerate() {
            let x0 = label_w + m as i64 * cell;
            fill(&mut sheet, x0 - 1, y0 - 1, SIDE as i64 + 2, SIDE as i64 + 2, Rgb([160, 160, 160]));
            image::imageops::overlay(&mut sheet, disk, x0, y0);
        }
    }
    let path = dir.join("contact-sheet.png");
    save(&sheet, &path)?;
    Ok(path)
}
