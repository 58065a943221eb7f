//! `reflectrig import`: a dataset from another rig's captures, described by an `.lp` light
//! file (the RTI community's convention: a line with the image count, then one line
//! `filename x y z` per image, the unit direction toward the light with +z toward the
//! camera, which is this project's +z). Images are EXR (linear f32/f16 RGB) or 16-bit PNG
//! or TIFF, taken as linear; a 16-bit channel at its maximum counts as clipped. Directions
//! may be irregular; the samples then suit every method but wavelet interpolation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use super::read::read_sample;
use super::{self as dataset, sample_file, Manifest, Merged, PlannedSample};

/// The most images an `.lp` file may list (relight's own reader takes 1000).
pub const MAX_IMAGES: usize = 100_000;

/// The largest `.lp` file read: [`MAX_IMAGES`] lines of a path and three numbers.
const MAX_LP_BYTES: u64 = 64 << 20;

/// What the imported dataset's manifest records as its source, in `data`.
pub const IMPORTED_FROM: &str = "imported_from";

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The `.lp` file cannot be read.
    #[error("cannot read {}: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    /// A line of the `.lp` file is not what the format says.
    #[error("{}:{line}: {message}", path.display())]
    Syntax { path: PathBuf, line: usize, message: String },
    /// An image cannot be read, or its size differs from the first image's.
    #[error("{}: {message}", path.display())]
    Image { path: PathBuf, message: String },
    /// The dataset cannot be written.
    #[error(transparent)]
    Dataset(#[from] dataset::DatasetError),
}

/// One light of an `.lp` file.
#[derive(Debug, Clone, PartialEq)]
pub struct Light {
    pub file: PathBuf,
    pub direction: [f64; 3],
}

/// Parses an `.lp` file; image paths are relative to the file's folder.
pub fn parse_lp(path: &Path, text: &str) -> Result<Vec<Light>, ImportError> {
    let syntax = |line: usize, message: String| ImportError::Syntax { path: path.to_path_buf(), line, message };
    let base = path.parent().unwrap_or(Path::new("."));
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let (first, count) = lines.next().ok_or_else(|| syntax(1, "empty file; an .lp file starts with the number of images".into()))?;
    let count: usize = count.parse().map_err(|_| syntax(first, format!("expected the number of images, found `{count}`")))?;
    if count == 0 {
        return Err(syntax(first, "0 images: an .lp file lists at least one image".into()));
    }
    if count > MAX_IMAGES {
        return Err(syntax(first, format!("{count} images: more than the {MAX_IMAGES} an import takes")));
    }
    let mut lights = Vec::with_capacity(count);
    // Each image's line, so that one listed twice (a copy-paste slip, which would give
    // one image two directions and leave another out) is named with both lines.
    let mut named: std::collections::HashMap<PathBuf, usize> = std::collections::HashMap::new();
    for (line, l) in lines {
        let fields: Vec<&str> = l.split_whitespace().collect();
        if fields.len() != 4 {
            return Err(syntax(line, format!("expected `filename x y z`, found `{l}`")));
        }
        let mut d = [0f64; 3];
        for (k, f) in fields[1..].iter().enumerate() {
            d[k] = f.parse().ok().filter(|v: &f64| v.is_finite()).ok_or_else(|| syntax(line, format!("`{f}` is not a number")))?;
        }
        let Some(direction) = reflectrig_core::sphere::unit(d) else {
            return Err(syntax(line, "the direction is zero".into()));
        };
        if direction[2] < -1e-6 {
            return Err(syntax(line, format!("the light is below the horizon (z = {})", direction[2])));
        }
        let file = base.join(fields[0]);
        if let Some(earlier) = named.insert(file.clone(), line) {
            return Err(syntax(line, format!("`{}` is listed already, on line {earlier}: each image once", fields[0])));
        }
        lights.push(Light { file, direction });
    }
    if lights.len() != count {
        return Err(syntax(first, format!("says {count} images but lists {}", lights.len())));
    }
    Ok(lights)
}

/// An image's width and height, from its header alone.
fn image_size(path: &Path) -> Result<(usize, usize), String> {
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("exr")) {
        return reflectrig_core::image_io::exr_size(path).map_err(|e| e.reason());
    }
    let (w, h) = image::image_dimensions(path).map_err(|e| e.to_string())?;
    Ok((w as usize, h as usize))
}

/// An image as linear RGB and its clipped mask.
fn read_image(path: &Path) -> Result<Merged, String> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
    if ext == "exr" {
        let s = read_sample(path)?;
        return Ok(Merged { width: s.width, height: s.height, rgb: s.rgb, clipped: s.clipped.iter().map(|&c| u8::from(c) * 7).collect() });
    }
    let img = image::open(path).map_err(|e| e.to_string())?;
    let img = match img {
        image::DynamicImage::ImageRgb16(i) => i,
        image::DynamicImage::ImageLuma16(_) | image::DynamicImage::ImageRgba16(_) | image::DynamicImage::ImageLumaA16(_) => img.to_rgb16(),
        other => return Err(format!("{:?} pixels: import takes EXR or 16-bit PNG/TIFF (8-bit images are tone-mapped, not radiance)", other.color())),
    };
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw = img.into_raw();
    let clipped = raw.chunks_exact(3).map(|p| p.iter().enumerate().fold(0u8, |m, (c, &v)| if v == u16::MAX { m | (1 << c) } else { m })).collect();
    Ok(Merged { width: w, height: h, rgb: raw.iter().map(|&v| f32::from(v) / f32::from(u16::MAX)).collect(), clipped })
}

/// Builds the dataset in `out` (which must not hold one) from the `.lp` file at `lp`;
/// returns the number of samples.
pub fn import(lp: &Path, out: &Path) -> Result<usize, ImportError> {
    // The output first: nothing is read for a folder that cannot take the dataset.
    dataset::check_new_folder(out)?;
    let text = reflectrig_core::text::read_bounded(lp, MAX_LP_BYTES).map_err(|e| ImportError::Read {
        path: lp.to_path_buf(),
        source: match e {
            reflectrig_core::text::BoundedReadError::Io(source) => source,
            other => std::io::Error::other(other),
        },
    })?;
    let lights = parse_lp(lp, &text)?;
    // The first image's header gives the dataset's size; every image, the first too, is
    // read and checked once, as it is written.
    let (width, height) = image_size(&lights[0].file).map_err(|message| ImportError::Image { path: lights[0].file.clone(), message })?;
    let directions: Vec<[f64; 3]> = lights.iter().map(|l| l.direction).collect();
    // Images that hold infinite or NaN values (an EXR can): how many, and the first.
    let (non_finite, first_non_finite) = (AtomicUsize::new(0), AtomicUsize::new(usize::MAX));
    let n = build(out, width, height, &directions, &lp.display().to_string(), |i| {
        let path = &lights[i].file;
        let image = read_image(path).map_err(|message| ImportError::Image { path: path.clone(), message })?;
        if image.rgb.iter().any(|v| !v.is_finite()) {
            non_finite.fetch_add(1, Ordering::Relaxed);
            first_non_finite.fetch_min(i, Ordering::Relaxed);
        }
        Ok(image)
    })?;
    if let Some(light) = lights.get(first_non_finite.into_inner()) {
        tracing::warn!(
            "{} of {n} images hold infinite or NaN values (the first: {}); processing drops those values from their pixels, as clipped ones",
            non_finite.into_inner(),
            light.file.display()
        );
    }
    Ok(n)
}

/// Builds a dataset in `out` (which must not hold one) of `width` × `height` samples taken
/// in `directions`, the i-th made by `image(i)`, recorded as imported from `source`.
/// Images are made, checked and written a few at a time (in parallel), so memory holds a
/// few images whatever their number; the benchmarks' synthetic datasets come this way too.
/// The dataset is built in a hidden folder beside `out` and renamed into place when
/// whole, so a bad image leaves nothing behind.
pub fn build(
    out: &Path,
    width: usize,
    height: usize,
    directions: &[[f64; 3]],
    source: &str,
    image: impl Fn(usize) -> Result<Merged, ImportError> + Sync,
) -> Result<usize, ImportError> {
    let mut data = BTreeMap::new();
    data.insert("directions".to_string(), crate::rig::geometry::hash_directions(directions));
    data.insert(IMPORTED_FROM.to_string(), source.to_string());
    let sample: Vec<PlannedSample> = directions
        .iter()
        .enumerate()
        .map(|(i, &direction)| PlannedSample {
            index: i,
            step: 0,
            light: i as u32,
            table_deg: 0.0,
            direction,
            irradiance: 1.0,
            colour: None,
            file: sample_file(i),
        })
        .collect();
    let manifest = Manifest::imported(data, width, height, sample);
    dataset::check_new_folder(out)?;
    let name = out.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "dataset".into());
    let staging = out.with_file_name(format!(".{name}.importing"));
    if staging.exists() {
        // What an import killed before its rename left.
        std::fs::remove_dir_all(&staging).map_err(|source| ImportError::Read { path: staging.clone(), source })?;
    }
    let _unfinished = dataset::unfinished::Unfinished::register(&staging);
    let built = write_all(&staging, &manifest, image);
    let placed = built.and_then(|()| std::fs::rename(&staging, out).map_err(|source| ImportError::Read { path: out.to_path_buf(), source }));
    if placed.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    placed?;
    Ok(manifest.sample.len())
}

fn write_all(out: &Path, manifest: &Manifest, image: impl Fn(usize) -> Result<Merged, ImportError> + Sync) -> Result<(), ImportError> {
    let (width, height) = (manifest.width, manifest.height);
    let _lock = dataset::create(out)?;
    manifest.write(out)?;
    manifest.sample.par_iter().try_for_each(|planned| {
        let path = out.join(&planned.file);
        let merged = image(planned.index)?;
        if (merged.width, merged.height) != (width, height) {
            return Err(ImportError::Image { path, message: format!("{}×{}, the first image is {width}×{height}", merged.width, merged.height) });
        }
        let bytes = dataset::encode_sample(&merged, planned, &[]).map_err(|message| ImportError::Image { path: path.clone(), message })?;
        dataset::write_atomic(&path, &bytes)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lp_files_parse_with_relative_paths_and_normalised_directions() {
        let lights = parse_lp(Path::new("/data/set/lights.lp"), "2\nimg_0.png 0 0 2\n\n img_1.png 0.6 0 0.8 \n").unwrap();
        assert_eq!(lights[0], Light { file: PathBuf::from("/data/set/img_0.png"), direction: [0.0, 0.0, 1.0] });
        assert_eq!(lights[1].direction, [0.6, 0.0, 0.8]);
    }

    #[test]
    fn bad_lp_lines_are_refused_with_their_line_numbers() {
        let p = Path::new("l.lp");
        for (text, want) in [
            ("", "empty file"),
            ("two\n", "l.lp:1: expected the number of images"),
            ("1\na.png 0 0\n", "l.lp:2: expected `filename x y z`"),
            ("1\na.png 0 x 1\n", "l.lp:2: `x` is not a number"),
            ("1\na.png 0 0 0\n", "the direction is zero"),
            ("1\na.png 0 0 -1\n", "below the horizon"),
            ("3\na.png 0 0 1\n", "says 3 images but lists 1"),
            ("3\na.png 0 0 1\nb.png 0 1 1\na.png 1 0 1\n", "l.lp:4: `a.png` is listed already, on line 2"),
        ] {
            let e = parse_lp(p, text).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }
}
