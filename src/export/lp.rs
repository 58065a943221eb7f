//! `.lp` export: the samples themselves, for other fitters (relight, RTIBuilder's
//! fitters): `lights.lp` (a line with the image count, then `file x y z` per image, the
//! light's unit direction in the camera's frame) and one image per sample in front of the
//! camera, named by its sample index.

use std::path::Path;

use super::fit::Lights;
use super::ExportError;
use crate::dataset::read::{read_sample, Captured};

/// The name of the light file in the folder.
pub const LP_FILE: &str = "lights.lp";

/// relight's `.lp` reader refuses more lights than this.
pub const RELIGHT_MAX_LIGHTS: usize = 1000;

/// What the images of an `.lp` folder hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Images {
    /// The samples as they are: linear f32 radiance per unit irradiance.
    Exr,
    /// Linear 16-bit, white (65535) at the exposure; clipped above it.
    Png16,
    /// 8-bit sRGB display values, white at the exposure.
    Jpg,
}

impl Images {
    pub fn extension(self) -> &'static str {
        match self {
            Images::Exr => "exr",
            Images::Png16 => "png",
            Images::Jpg => "jpg",
        }
    }
}

impl std::str::FromStr for Images {
    type Err = String;

    fn from_str(s: &str) -> Result<Images, String> {
        match s {
            "exr" => Ok(Images::Exr),
            "png16" => Ok(Images::Png16),
            "jpg" => Ok(Images::Jpg),
            other => Err(format!("`{other}`: the image kinds are exr (linear f32), png16 (linear 16-bit) and jpg (sRGB)")),
        }
    }
}

impl std::fmt::Display for Images {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Images::Exr => "exr",
            Images::Png16 => "png16",
            Images::Jpg => "jpg",
        })
    }
}

/// Writes the `.lp` folder of `lights` into `dir` (an empty folder: the caller stages it),
/// one sample file read at a time.
pub fn export(
    captured: &Captured,
    lights: &Lights,
    images: Images,
    exposure: f64,
    dir: &Path,
    progress: &dyn crate::jobs::ProgressSink,
) -> Result<(), ExportError> {
    let (width, height) = (captured.width, captured.height);
    let mut lp = format!("{}\n", lights.samples.len());
    progress.start(lights.samples.len() as u64, "images");
    for (&s, l) in lights.samples.iter().zip(&lights.directions) {
        let planned = &captured.manifest.sample[s];
        let from = captured.dir.join(&planned.file);
        let sample = read_sample(&from).map_err(|message| crate::dataset::read::ReadError::Sample { path: from.clone(), message })?;
        if (sample.width, sample.height) != (width, height) {
            return Err(crate::dataset::read::ReadError::Sample {
                path: from,
                message: format!("{}×{}, not the dataset's {width}×{height}", sample.width, sample.height),
            }
            .into());
        }
        let name = format!("{:04}.{}", planned.index, images.extension());
        let path = dir.join(&name);
        let image_error = |e: String| ExportError::Write { path: path.clone(), message: e };
        match images {
            Images::Exr => {
                let rgb: Vec<[f32; 3]> = sample.rgb.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
                reflectrig_core::image_io::write_exr(&path, width, height, &rgb).map_err(|e| image_error(e.reason()))?;
            }
            Images::Png16 => {
                let data: Vec<u16> = sample.rgb.iter().map(|&v| ((f64::from(v) / exposure).clamp(0.0, 1.0) * 65535.0).round() as u16).collect();
                let img =
                    image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(width as u32, height as u32, data).ok_or_else(|| image_error("image size".into()))?;
                reflectrig_core::image_io::save_png(&path, &img).map_err(|e| image_error(e.reason()))?;
            }
            Images::Jpg => {
                let data: Vec<u8> = sample.rgb.iter().map(|&v| (super::fit::display(v, exposure) * 255.0).round() as u8).collect();
                super::web::write_jpeg(&path, &data, width, height)?;
            }
        }
        lp += &format!("{name} {} {} {}\n", l[0], l[1], l[2]);
        progress.step();
    }
    progress.finish();
    let path = dir.join(LP_FILE);
    std::fs::write(&path, lp).map_err(ExportError::write(&path))?;
    Ok(())
}
