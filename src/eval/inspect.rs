//! Pictures of single pixels' reconstructed functions (the paper's figure 4): R over the
//! hemisphere, projected onto a disk by the paraboloid map (zenith in the centre, the
//! horizon on the rim, +x to the right, +y up), one PNG per pixel and method, and a contact
//! sheet of them all; with fitted lobes, the function without them plus the lobes, each
//! lobe outlined.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

use super::chart::{fill, text, text_width};
use crate::recon::lobe::{self, Lobe};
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

/// Each pixel's scale for drawing: the brightest valid sample of the pixel becomes white
/// (or red).
pub fn scales(stack: &SampleStack) -> Vec<f32> {
    (0..stack.pixels)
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
        .collect()
}

/// A pixel's lobes on the disk: their sum at each disk direction (none without lobes),
/// and the disk pixels that draw them.
type OnDisk = (Vec<[f64; 3]>, Vec<(u32, u32)>);

/// The colour the fitted lobes are outlined in: in neither palette.
const LOBE_INK: Rgb<u8> = Rgb([255, 0, 255]);

/// Renders pixel `p` of `stack` reconstructed by each method: one disk per method, drawn
/// at `scale[p]`. With `lobes[p]` (fitted by [`crate::recon::lobe::fit`] and taken off
/// `stack`), each disk is the reconstruction plus the lobes, with each lobe's half-maximum
/// outlined and its centre marked by four ticks, so that the fitted lobe is seen over the
/// function.
pub fn disks(
    methods: &[Box<dyn Reconstruction>],
    stack: &SampleStack,
    palette: Palette,
    scale: &[f32],
    lobes: &[Vec<Lobe>],
) -> Result<Vec<Vec<RgbImage>>, ReconError> {
    let (dirs, at) = disk();
    // Each pixel's lobes on the disk: their sum, and where their half-maximum is crossed.
    let on_disk: Vec<OnDisk> = (0..stack.pixels)
        .map(|p| match lobes.get(p).filter(|l| !l.is_empty()) {
            None => (Vec::new(), Vec::new()),
            Some(lobes) => (dirs.iter().map(|&d| lobes.iter().fold([0.0; 3], |acc, l| add(acc, l.value(d)))).collect(), outline(lobes, &dirs, &at)),
        })
        .collect();
    let target = Target::Points(dirs);
    let mut out = vec![Vec::new(); stack.pixels];
    for method in methods {
        let (tiles, _) = for_each_tile(method.as_ref(), stack, &target, |range, values| {
            let lanes = range.len() * 3;
            range
                .clone()
                .enumerate()
                .map(|(i, p)| {
                    let mut img = RgbImage::from_pixel(SIDE as u32, SIDE as u32, Rgb([255, 255, 255]));
                    let (lobe_values, ink) = &on_disk[p];
                    for (k, &pos) in at.iter().enumerate() {
                        let lobe = lobe_values.get(k).copied().unwrap_or([0.0; 3]);
                        let v = [0, 1, 2].map(|c| (values[k * lanes + 3 * i + c] + lobe[c] as f32).max(0.0) * scale[p]);
                        let colour = match palette {
                            Palette::Colour => v.map(srgb),
                            Palette::FalseColour => ramp(0.2126 * v[0] + 0.7152 * v[1] + 0.0722 * v[2]),
                        };
                        img.put_pixel((pos % SIDE) as u32, (pos / SIDE) as u32, Rgb(colour));
                    }
                    for &(x, y) in ink {
                        img.put_pixel(x, y, LOBE_INK);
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

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// The disk pixels that draw `lobes`: where a lobe's shape crosses half its height (a disk
/// pixel at or above it with a neighbour below), and four ticks pointing at each centre.
/// Nothing is drawn within [`CLEAR`] pixels of a centre, so that a lobe narrower than the
/// ticks stays visible between them.
fn outline(lobes: &[Lobe], dirs: &[[f64; 3]], at: &[usize]) -> Vec<(u32, u32)> {
    const CLEAR: i64 = 4;
    let mut ink = Vec::new();
    for lobe in lobes {
        let [u, v] = paraboloid::to_disk(lobe.centre);
        let (cx, cy) = (((u + 1.0) / 2.0 * SIDE as f64) as i64, ((1.0 - v) / 2.0 * SIDE as f64) as i64);
        let clear = |x: i64, y: i64| (x - cx).pow(2) + (y - cy).pow(2) < CLEAR * CLEAR;
        let mut above = vec![None; SIDE * SIDE];
        for (&d, &pos) in dirs.iter().zip(at) {
            above[pos] = Some(lobe::shape(lobe.centre, lobe.view, lobe.alpha, d) >= 0.5);
        }
        for (pos, a) in above.iter().enumerate() {
            let (x, y) = (pos % SIDE, pos / SIDE);
            let below = |nx: usize, ny: usize| above[ny * SIDE + nx] == Some(false);
            let edge = *a == Some(true)
                && ((x > 0 && below(x - 1, y)) || (x + 1 < SIDE && below(x + 1, y)) || (y > 0 && below(x, y - 1)) || (y + 1 < SIDE && below(x, y + 1)));
            if edge && !clear(x as i64, y as i64) {
                ink.push((x as u32, y as u32));
            }
        }
        for t in CLEAR..CLEAR + 5 {
            for (x, y) in [(cx + t, cy), (cx - t, cy), (cx, cy + t), (cx, cy - t)] {
                if (0..SIDE as i64).contains(&x) && (0..SIDE as i64).contains(&y) {
                    ink.push((x as u32, y as u32));
                }
            }
        }
    }
    ink
}

/// Writes every disk as `x{X}_y{Y}_{method}.png` and a contact sheet (`contact-sheet.png`:
/// a row per pixel, a column per method); returns the sheet's path.
pub fn write(dir: &Path, pixels: &[(usize, usize)], methods: &[String], disks: &[Vec<RgbImage>]) -> Result<PathBuf, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let save = |img: &RgbImage, path: &Path| reflectrig_core::image_io::save_png(path, img).map_err(|e| e.to_string());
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
