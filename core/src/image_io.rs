//! Linear image files: f32 RGB EXRs (read and written), 8-bit sRGB previews and 8-bit
//! grey masks as PNG. EXR half would clip radiance at 65504, so every EXR here is f32.

use std::path::{Path, PathBuf};

/// Why an image could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The pixels given do not fill the stated size.
    #[error("{}: an image of {pixels} pixels is not {width} × {height}", path.display())]
    Size { path: PathBuf, pixels: usize, width: usize, height: usize },
    /// The file could not be read or decoded.
    #[error("{}: {why}", path.display())]
    Read { path: PathBuf, why: String },
    /// The file could not be encoded or written.
    #[error("cannot write {}: {why}", path.display())]
    Write { path: PathBuf, why: String },
}

impl ImageError {
    /// What went wrong, without the path: for a caller whose own error names it.
    pub fn reason(&self) -> String {
        match self {
            ImageError::Read { why, .. } | ImageError::Write { why, .. } => why.clone(),
            ImageError::Size { pixels, width, height, .. } => format!("an image of {pixels} pixels is not {width} × {height}"),
        }
    }
}

fn check_size(path: &Path, pixels: usize, width: usize, height: usize) -> Result<(), ImageError> {
    if pixels != width * height {
        return Err(ImageError::Size { path: path.to_path_buf(), pixels, width, height });
    }
    Ok(())
}

/// Writes `image` as a PNG (or another of `image`'s formats), encoded in memory first:
/// `image`'s own `save` writes through a `BufWriter` it never flushes, so the failure of
/// the last write, made as the buffer is dropped (a full disk), is lost: any file may lose
/// its last 8 KB, and one smaller than that is left empty, as if written. A failed write
/// here removes the regular file it left (never a device or anything else at `path`).
pub fn save_image<P>(path: &Path, image: &image::ImageBuffer<P, Vec<P::Subpixel>>, format: image::ImageFormat) -> Result<(), ImageError>
where
    P: image::Pixel + image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    let failed = |why: String| ImageError::Write { path: path.to_path_buf(), why };
    let mut bytes = std::io::Cursor::new(Vec::new());
    image.write_to(&mut bytes, format).map_err(|e| failed(e.to_string()))?;
    std::fs::write(path, bytes.into_inner()).map_err(|e| {
        if std::fs::symlink_metadata(path).is_ok_and(|m| m.is_file()) {
            let _ = std::fs::remove_file(path);
        }
        failed(e.to_string())
    })
}

/// [`save_image`] as a PNG.
pub fn save_png<P>(path: &Path, image: &image::ImageBuffer<P, Vec<P::Subpixel>>) -> Result<(), ImageError>
where
    P: image::Pixel + image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    save_image(path, image, image::ImageFormat::Png)
}

/// Writes a linear RGB image as a 32-bit float EXR.
pub fn write_exr(path: &Path, width: usize, height: usize, image: &[[f32; 3]]) -> Result<(), ImageError> {
    check_size(path, image.len(), width, height)?;
    exr::prelude::write_rgb_file(path, width, height, |x, y| {
        let p = image[y * width + x];
        (p[0], p[1], p[2])
    })
    .map_err(|e| ImageError::Write { path: path.to_path_buf(), why: e.to_string() })
}

/// The size an EXR's header declares for its first layer, read without decoding a pixel:
/// what a reader checks before it allocates for them.
pub fn exr_size(path: &Path) -> Result<(usize, usize), ImageError> {
    let meta = exr::meta::MetaData::read_from_file(path, false).map_err(|e| ImageError::Read { path: path.to_path_buf(), why: e.to_string() })?;
    let header = meta.headers.first().ok_or_else(|| ImageError::Read { path: path.to_path_buf(), why: "no layer".into() })?;
    Ok((header.layer_size.width(), header.layer_size.height()))
}

/// Refuses an EXR whose header declares more than `max_pixels`, before decoding it.
pub fn check_exr_size(path: &Path, max_pixels: usize) -> Result<(usize, usize), ImageError> {
    let (w, h) = exr_size(path)?;
    match w.checked_mul(h) {
        Some(n) if n <= max_pixels => Ok((w, h)),
        _ => Err(ImageError::Read { path: path.to_path_buf(), why: format!("declares {w} × {h} pixels, more than the {max_pixels} this reads") }),
    }
}

/// Reads the first RGB(A) layer of an EXR of at most `max_pixels`: width, height and the
/// pixels, row-major.
pub fn read_exr_rgb(path: &Path, max_pixels: usize) -> Result<(usize, usize, Vec<[f32; 3]>), ImageError> {
    use exr::prelude::*;
    check_exr_size(path, max_pixels)?;
    let image = read_first_rgba_layer_from_file(
        path,
        |resolution, _| {
            let (w, h) = (resolution.width(), resolution.height());
            (w, h, vec![[0f32; 3]; w * h])
        },
        |(w, _, data), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
            data[pos.y() * *w + pos.x()] = [r, g, b];
        },
    )
    .map_err(|e| ImageError::Read { path: path.to_path_buf(), why: e.to_string() })?;
    Ok(image.layer_data.channel_data.pixels)
}

/// Writes one 8-bit grey value per pixel as a PNG.
pub fn write_grey_png(path: &Path, width: usize, height: usize, grey: Vec<u8>) -> Result<(), ImageError> {
    check_size(path, grey.len(), width, height)?;
    let image = image::GrayImage::from_raw(width as u32, height as u32, grey)
        .ok_or_else(|| ImageError::Write { path: path.to_path_buf(), why: "size mismatch".into() })?;
    save_png(path, &image)
}

/// The sRGB transfer function of a linear value, clamped to [0, 1].
pub fn srgb_encode(v: f32) -> f32 {
    let v = v.clamp(0.0, 1.0);
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// The white of a preview: the 99th percentile of the pixels' largest channel, over the
/// pixels with light (1 for an image without any). No floor, however dim the image, so
/// that a preview is the same at any scale (one of 1e-12 made a dimmer image black).
pub fn preview_white(image: &[[f32; 3]]) -> f32 {
    let mut lum: Vec<f32> = image.iter().map(|p| p.iter().copied().fold(0.0, f32::max)).filter(|&v| v > 0.0).collect();
    lum.sort_by(f32::total_cmp);
    lum.get(lum.len() * 99 / 100).copied().unwrap_or(1.0)
}

/// 8-bit RGB for display: each value over `white`, clamped to [0, 1], sRGB-encoded or
/// left linear, rounded (NaN shows black).
pub fn display_bytes(image: &[[f32; 3]], white: f32, srgb: bool) -> Vec<u8> {
    let map = |v: f32| {
        let v = (v / white).clamp(0.0, 1.0);
        let v = if v.is_nan() { 0.0 } else { v };
        ((if srgb { srgb_encode(v) } else { v }) * 255.0).round() as u8
    };
    image.iter().flat_map(|p| p.map(map)).collect()
}

/// Writes an 8-bit sRGB preview of a linear image, exposed so that the 99th percentile of
/// the lit pixels is white.
pub fn write_preview(path: &Path, width: usize, height: usize, image: &[[f32; 3]]) -> Result<(), ImageError> {
    check_size(path, image.len(), width, height)?;
    let data = display_bytes(image, preview_white(image), true);
    let image = image::RgbImage::from_raw(width as u32, height as u32, data)
        .ok_or_else(|| ImageError::Write { path: path.to_path_buf(), why: "size mismatch".into() })?;
    save_png(path, &image)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `image`'s own save reported success on a full disk for a small PNG, and left an
    /// empty file: its buffer was flushed, and failed, only when it was dropped.
    #[test]
    fn a_png_written_to_a_full_device_is_an_error() {
        let full = Path::new("/dev/full");
        assert!(full.exists(), "this test needs Linux's /dev/full");
        let e = write_preview(full, 2, 2, &[[0.5; 3]; 4]).unwrap_err().to_string();
        assert!(e.contains("No space left"), "{e}");
        assert!(write_grey_png(full, 3, 1, vec![1, 2, 3]).is_err());
        assert!(full.exists(), "the device is left alone");
        // And where it can be written, it is whole.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        write_preview(&path, 2, 2, &[[0.5; 3]; 4]).unwrap();
        assert_eq!(image::open(&path).unwrap().to_rgb8().dimensions(), (2, 2));
    }

    #[test]
    fn a_preview_is_the_same_whatever_the_images_scale_and_finite_whatever_its_values() {
        let image: Vec<[f32; 3]> = (0..300).map(|i| [i as f32 / 300.0, (i % 7) as f32 / 9.0, 0.25]).collect();
        let preview = |scale: f32| {
            let scaled: Vec<[f32; 3]> = image.iter().map(|p| p.map(|v| v * scale)).collect();
            display_bytes(&scaled, preview_white(&scaled), true)
        };
        let unit = preview(1.0);
        // Powers of two scale exactly; 1e-20 rounds, by at most one level.
        for scale in [2f32.powi(-100), 2f32.powi(-40), 2f32.powi(100)] {
            assert_eq!(preview(scale), unit, "× {scale:e}");
        }
        assert!(preview(1e-20).iter().zip(&unit).all(|(a, b)| a.abs_diff(*b) <= 1), "× 1e-20");
        // The smallest values f32 holds, and the largest, are still an image.
        for v in [f32::from_bits(1), f32::MIN_POSITIVE, f32::MAX, f32::NAN] {
            let white = preview_white(&[[v, 0.0, v]; 4]);
            assert!(white > 0.0 && !white.is_nan(), "{v}: white {white}");
            let bytes = display_bytes(&[[v, 0.0, v]; 4], white, true);
            assert!(v.is_nan() || bytes[0] == 255, "{v}: {bytes:?}");
        }
    }

    #[test]
    fn an_exr_round_trips_odd_sizes_and_values_beyond_half_float() {
        let dir = tempfile::tempdir().unwrap();
        for (w, h) in [(1, 1), (7, 3), (33, 17)] {
            let image: Vec<[f32; 3]> = (0..w * h).map(|i| [i as f32 * 1e5, -0.5 / (i + 1) as f32, 1e-30]).collect();
            let path = dir.path().join(format!("{w}x{h}.exr"));
            write_exr(&path, w, h, &image).unwrap();
            let (rw, rh, back) = read_exr_rgb(&path, 1 << 20).unwrap();
            assert_eq!((rw, rh), (w, h));
            assert_eq!(back, image);
        }
    }

    #[test]
    fn a_wrong_size_is_refused_before_anything_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.exr");
        let e = write_exr(&path, 3, 3, &[[0.0; 3]; 8]).unwrap_err();
        assert!(e.to_string().contains("8 pixels is not 3 × 3"), "{e}");
        assert!(!path.exists());
        assert!(write_grey_png(&dir.path().join("bad.png"), 2, 2, vec![0; 3]).is_err());
    }

    #[test]
    fn a_file_that_is_not_an_exr_is_a_read_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("text.exr");
        std::fs::write(&path, b"not an image").unwrap();
        let e = read_exr_rgb(&path, 1 << 20).unwrap_err().to_string();
        assert!(e.contains("text.exr"), "{e}");
    }
}
