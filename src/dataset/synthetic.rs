//! Synthetic datasets for benchmarks and tests of scale: a `width` × `height` image of a
//! matte sphere with a glossy lobe, under the rig's nominal 1280 directions, written as a
//! dataset (no class mask, so every pixel is an object pixel). Made analytically, a few
//! images at a time, so that a dataset of any size is quick to make and never held whole.

use std::path::Path;

use super::import::{build, ImportError};
use super::Merged;

/// Writes the synthetic dataset of `width` × `height` into `out`; returns its samples.
pub fn write(out: &Path, width: usize, height: usize) -> Result<usize, ImportError> {
    let set = crate::rig::DirectionSet::nominal(32, 40);
    let directions = set.directions().to_vec();
    let lights = directions.clone();
    build(out, width, height, &directions, "synthetic", |i| {
        let d = lights[i];
        let mut rgb = Vec::with_capacity(3 * width * height);
        for y in 0..height {
            for x in 0..width {
                let nx = (x as f64 / width as f64 - 0.5) * 0.8;
                let ny = (y as f64 / height as f64 - 0.5) * 0.8;
                let nz = (1.0 - nx * nx - ny * ny).sqrt();
                let cos = (nx * d[0] + ny * d[1] + nz * d[2]).max(0.0);
                let v = 0.4 * cos + 0.3 * cos.powi(40);
                rgb.extend([(0.9 * v) as f32, (0.75 * v) as f32, (0.6 * v) as f32]);
            }
        }
        Ok(Merged { width, height, rgb, clipped: vec![0; width * height] })
    })
}
