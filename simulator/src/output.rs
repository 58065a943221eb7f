//! Files the world writes: linear f32 RGB EXRs and the pixel-class mask.

use std::path::Path;

use crate::scene::View;

/// Writes a linear RGB image as a 32-bit float EXR (half would clip at 65504).
pub fn write_exr(path: &Path, width: usize, height: usize, image: &[[f32; 3]]) -> Result<(), String> {
    if image.len() != width * height {
        return Err(format!("{}: image of {} pixels is not {width} × {height}", path.display(), image.len()));
    }
    exr::prelude::write_rgb_file(path, width, height, |x, y| {
        let p = image[y * width + x];
        (p[0], p[1], p[2])
    })
    .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// Writes `classes.png`: one 8-bit grey value per pixel, see [`crate::scene::PixelClass`].
pub fn write_classes(path: &Path, view: &View) -> Result<(), String> {
    let grey: Vec<u8> = view.classes.iter().map(|c| c.grey()).collect();
    image::GrayImage::from_raw(view.width as u32, view.height as u32, grey)
        .ok_or("class mask size mismatch")?
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// Writes an 8-bit sRGB preview of a linear image, exposed so that the 99th percentile of
/// the lit pixels is white.
pub fn write_preview(path: &Path, width: usize, height: usize, image: &[[f32; 3]]) -> Result<(), String> {
    let mut lum: Vec<f32> = image.iter().map(|p| p.iter().copied().fold(0.0, f32::max)).filter(|&v| v > 0.0).collect();
    lum.sort_by(f32::total_cmp);
    let white = lum.get(lum.len() * 99 / 100).copied().unwrap_or(1.0).max(1e-12);
    let srgb = |v: f32| {
        let v = (v / white).clamp(0.0, 1.0);
        let s = if v <= 0.003_130_8 { 12.92 * v } else { 1.055 * v.powf(1.0 / 2.4) - 0.055 };
        (s * 255.0).round() as u8
    };
    let data: Vec<u8> = image.iter().flat_map(|p| p.map(srgb)).collect();
    image::RgbImage::from_raw(width as u32, height as u32, data)
        .ok_or("preview size mismatch")?
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}
