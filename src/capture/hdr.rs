//! HDR merge of an exposure bracket into radiometrically calibrated samples.
//!
//! Per pixel and channel, the estimate of the signal rate is Σ s_j / Σ t_j over the
//! exposures j where the value is neither clipped nor under the noise floor: the
//! maximum-likelihood rate for shot-noise-limited values, which weights each exposure by
//! its time. Where every exposure is under the floor, all unclipped ones are used (a dark
//! pixel is measured as dark, not dropped). Where every exposure clips, the shortest one's
//! value is kept (a lower bound) and the pixel is flagged. The rate becomes a sample by
//! dividing by the camera's gain and the light's irradiance: radiance per unit irradiance.
//!
//! RAW frames are merged before demosaicing: the same estimate per photosite, each judged
//! against the file's own black and white levels, then one demosaic per sample and the
//! colour matrix with the rig's white balance ([`super::develop`]). A pixel is flagged
//! clipped in all three channels when a photosite of its 3 × 3 window was clipped in
//! every exposure, since the colour matrix mixes every channel into every other.

use rayon::prelude::*;

use super::develop::{Develop, DevelopError};
use crate::dataset::Merged;
use crate::devices::camera::{Frame, Mosaic};

/// Sensor facts the merge needs, from the config and the dark frame.
#[derive(Debug, Clone, Copy)]
pub struct Sensor {
    pub black_level: f64,
    pub saturation_level: f64,
    /// Signal (above black) under which a value is treated as noise, in DN.
    pub noise_floor_dn: f64,
    /// Digital numbers per unit radiance per second.
    pub gain: f64,
    /// How RAW frames become RGB.
    pub develop: Develop,
}

impl Sensor {
    /// The sensor of `config`, with its noise floor (three sigmas of read noise) measured
    /// on a dark frame. The engine and the studies take it from here, so they agree.
    pub fn from_dark(config: &crate::rig::RigConfig, dark: &DarkStats) -> Sensor {
        Sensor::with_noise_floor(config, (3.0 * dark.sigma_dn).max(1.0))
    }

    /// The sensor of `config` with a noise floor already known (a journaled one, for
    /// `remerge`).
    pub fn with_noise_floor(config: &crate::rig::RigConfig, noise_floor_dn: f64) -> Sensor {
        let cam = &config.camera;
        Sensor {
            black_level: f64::from(cam.black_level),
            saturation_level: f64::from(cam.saturation_level),
            noise_floor_dn,
            gain: cam.gain,
            develop: cam.develop,
        }
    }
}

/// A frame's black and white levels: a RAW file's own, per photosite, or the config's.
pub struct Levels<'a> {
    mosaic: Option<&'a Mosaic>,
    width: usize,
    black: f64,
    white: f64,
}

impl<'a> Levels<'a> {
    pub fn of(frame: &'a Frame, sensor: &Sensor) -> Levels<'a> {
        let mosaic = frame.mosaic();
        Levels { mosaic, width: frame.width.max(1), black: sensor.black_level, white: mosaic.map_or(sensor.saturation_level, |m| m.white) }
    }

    /// The black level of value `k` of the frame's data.
    #[inline]
    pub fn black(&self, k: usize) -> f64 {
        match self.mosaic {
            Some(m) => m.black_at(k / self.width, k % self.width),
            None => self.black,
        }
    }

    /// The value from which a photosite (or channel) counts as clipped.
    #[inline]
    pub fn white(&self) -> f64 {
        self.white
    }
}

/// Merges frames of one direction (any order) lit with `irradiance` (per channel: R, G,
/// B). RGB frames always merge; RAW frames fail only where their colour cannot be
/// developed.
pub fn merge(frames: &[Frame], sensor: &Sensor, irradiance: [f64; 3]) -> Result<Merged, DevelopError> {
    match frames[0].mosaic() {
        Some(mosaic) => merge_mosaic(frames, mosaic, sensor, irradiance),
        None => Ok(merge_rgb(frames, sensor, irradiance)),
    }
}

fn merge_rgb(frames: &[Frame], sensor: &Sensor, irradiance: [f64; 3]) -> Merged {
    let (width, height) = (frames[0].width, frames[0].height);
    let n = width * height * 3;
    let shortest = shortest(frames);
    let scale = irradiance.map(|e| 1.0 / (sensor.gain * e));
    let mut rgb = vec![0f32; n];
    let mut clipped = vec![0u8; width * height];
    for k in 0..n {
        let (mut good_s, mut good_t, mut any_s, mut any_t) = (0.0, 0.0, 0.0, 0.0);
        for f in frames {
            let v = f64::from(f.data[k]);
            if v >= sensor.saturation_level {
                continue;
            }
            let s = v - sensor.black_level;
            any_s += s;
            any_t += f.exposure_s;
            if s >= sensor.noise_floor_dn {
                good_s += s;
                good_t += f.exposure_s;
            }
        }
        let rate = if good_t > 0.0 {
            good_s / good_t
        } else if any_t > 0.0 {
            any_s / any_t
        } else {
            clipped[k / 3] |= 1 << (k % 3);
            (sensor.saturation_level - sensor.black_level) / frames[shortest].exposure_s
        };
        rgb[k] = (rate * scale[k % 3]) as f32;
    }
    Merged { width, height, rgb, clipped }
}

/// The index of the shortest exposure among `frames`.
fn shortest(frames: &[Frame]) -> usize {
    let mut shortest = 0;
    for (j, f) in frames.iter().enumerate() {
        if f.exposure_s < frames[shortest].exposure_s {
            shortest = j;
        }
    }
    shortest
}

fn merge_mosaic(frames: &[Frame], mosaic: &Mosaic, sensor: &Sensor, irradiance: [f64; 3]) -> Result<Merged, DevelopError> {
    let rgb_from_camera = sensor.develop.rgb_from_camera(mosaic.camera_from_xyz)?;
    let (width, height) = (frames[0].width, frames[0].height);
    let t_shortest = frames[shortest(frames)].exposure_s;
    let levels: Vec<Levels> = frames.iter().map(|f| Levels::of(f, sensor)).collect();
    // Per photosite: the rate in DN/s, and whether every exposure clipped it.
    let mut rates = vec![0f32; width * height];
    let mut clipped_sites = vec![false; width * height];
    rates.par_chunks_mut(width).zip(clipped_sites.par_chunks_mut(width)).enumerate().for_each(|(row, (rates, clipped))| {
        for col in 0..width {
            let k = row * width + col;
            let (mut good_s, mut good_t, mut any_s, mut any_t) = (0.0, 0.0, 0.0, 0.0);
            for (f, l) in frames.iter().zip(&levels) {
                let v = f64::from(f.data[k]);
                if v >= l.white() {
                    continue;
                }
                let s = v - l.black(k);
                any_s += s;
                any_t += f.exposure_s;
                if s >= sensor.noise_floor_dn {
                    good_s += s;
                    good_t += f.exposure_s;
                }
            }
            rates[col] = if good_t > 0.0 {
                good_s / good_t
            } else if any_t > 0.0 {
                any_s / any_t
            } else {
                clipped[col] = true;
                (mosaic.white - mosaic.black_at(row, col)) / t_shortest
            } as f32;
        }
    });
    let camera = sensor.develop.demosaic.run(&rates, width, height, mosaic.cfa);
    let radius = super::demosaic::REACH;
    let scale = irradiance.map(|e| 1.0 / (sensor.gain * e));
    let mut rgb = vec![0f32; width * height * 3];
    let mut clipped = vec![0u8; width * height];
    rgb.par_chunks_mut(width * 3).zip(clipped.par_chunks_mut(width)).enumerate().for_each(|(row, (out, flags))| {
        for col in 0..width {
            let p = 3 * (row * width + col);
            let cam = [f64::from(camera[p]), f64::from(camera[p + 1]), f64::from(camera[p + 2])];
            for c in 0..3 {
                out[3 * col + c] = ((rgb_from_camera[(c, 0)] * cam[0] + rgb_from_camera[(c, 1)] * cam[1] + rgb_from_camera[(c, 2)] * cam[2]) * scale[c]) as f32;
            }
            let rows = row.saturating_sub(radius)..(row + radius + 1).min(height);
            let near = rows.into_iter().any(|r| (col.saturating_sub(radius)..(col + radius + 1).min(width)).any(|c| clipped_sites[r * width + c]));
            if near {
                flags[col] = 0b111;
            }
        }
    });
    Ok(Merged { width, height, rgb, clipped })
}

/// Statistics of a dark frame: mean signal above black and its noise, in DN.
#[derive(Debug, Clone, Copy)]
pub struct DarkStats {
    pub mean_dn: f64,
    pub sigma_dn: f64,
}

/// Dark-frame statistics against `black_level`, or a RAW frame's own levels.
pub fn dark_stats(frame: &Frame, black_level: f64) -> DarkStats {
    let n = frame.data.len() as f64;
    let width = frame.width.max(1);
    let black = |k: usize| frame.mosaic().map_or(black_level, |m| m.black_at(k / width, k % width));
    let mean = frame.data.iter().enumerate().map(|(k, &v)| f64::from(v) - black(k)).sum::<f64>() / n;
    let var = frame.data.iter().enumerate().map(|(k, &v)| (f64::from(v) - black(k) - mean).powi(2)).sum::<f64>() / n;
    DarkStats { mean_dn: mean, sigma_dn: var.sqrt() }
}

/// Whether a frame shows any light beyond the dark frame: enough pixels well above its
/// noise. A light that did not come on leaves none.
pub fn shows_light(frame: &Frame, dark: &Frame, dark_sigma_dn: f64) -> bool {
    let threshold = 6.0 * dark_sigma_dn.max(0.5);
    let bright = frame.data.iter().zip(&dark.data).filter(|(&v, &d)| f64::from(v) - f64::from(d) > threshold).count();
    bright * 10_000 >= frame.data.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    const SENSOR: Sensor = Sensor {
        black_level: 100.0,
        saturation_level: 4000.0,
        noise_floor_dn: 6.0,
        gain: 1000.0,
        develop: Develop { demosaic: crate::capture::demosaic::Demosaic::Malvar, color_matrix: None, white_balance: None },
    };

    fn frame(t: f64, values: &[u16]) -> Frame {
        Frame::rgb(values.len() / 3, 1, t, values.to_vec())
    }

    #[test]
    fn a_linear_pixel_merges_to_its_rate_over_gain_and_irradiance() {
        // Rate 10000 DN/s: 100 + 10 at 1 ms, 100 + 40 at 4 ms, 100 + 160 at 16 ms.
        let frames = [frame(0.001, &[110; 3]), frame(0.004, &[140; 3]), frame(0.016, &[260; 3])];
        let m = merge(&frames, &SENSOR, [2.0; 3]).unwrap();
        for v in m.rgb {
            assert!((f64::from(v) - 10000.0 / 1000.0 / 2.0).abs() < 1e-6, "{v}");
        }
        assert_eq!(m.clipped, vec![0]);
    }

    #[test]
    fn clipped_exposures_get_no_weight_and_all_clipped_keeps_the_shortest_flagged() {
        // Rate 500000 DN/s: 600 above black at 1.2 ms, clipped at 16 ms.
        let frames = [frame(0.0012, &[700, 4000, 4000]), frame(0.016, &[4000, 4000, 4000])];
        let m = merge(&frames, &SENSOR, [1.0; 3]).unwrap();
        assert!((f64::from(m.rgb[0]) - 500.0).abs() < 1e-3);
        assert!((f64::from(m.rgb[1]) - 3900.0 / 0.0012 / 1000.0).abs() < 1e-2);
        assert_eq!(m.clipped, vec![0b110]);
        assert_eq!(m.clipped_pixels(), 1);
    }

    #[test]
    fn a_dark_pixel_is_measured_as_dark_and_never_nan() {
        let frames = [frame(0.001, &[100, 99, 101]), frame(0.004, &[101, 100, 100])];
        let m = merge(&frames, &SENSOR, [1.0; 3]).unwrap();
        assert!(m.rgb.iter().all(|v| v.is_finite() && v.abs() < 1.0));
    }

    /// A 6 × 4 RGGB mosaic frame of `value` everywhere but `(2, 3)`, which reads `hot`.
    fn mosaic_frame(t: f64, value: u16, hot: u16) -> Frame {
        use crate::devices::camera::{Layout, Mosaic};
        let mut data = vec![value; 24];
        data[2 * 6 + 3] = hot;
        let identity = reflectrig_core::colour::rows(&reflectrig_core::colour::inverse(&reflectrig_core::colour::xyz_from_linear_srgb()).unwrap());
        let mosaic = Mosaic { cfa: [0, 1, 1, 2], black: [100.0; 4], white: 4000.0, camera_from_xyz: Some(identity), iso: None, f_number: None, file: None };
        Frame { width: 6, height: 4, exposure_s: t, data, layout: Layout::Mosaic(Box::new(mosaic)) }
    }

    #[test]
    fn a_photosite_clipped_in_every_exposure_flags_its_3x3_neighbourhood_in_all_channels() {
        let frames = [mosaic_frame(0.001, 110, 4000), mosaic_frame(0.004, 140, 4000)];
        let m = merge(&frames, &SENSOR, [2.0; 3]).unwrap();
        for y in 0..4usize {
            for x in 0..6usize {
                let near = y.abs_diff(2) <= 1 && x.abs_diff(3) <= 1;
                assert_eq!(m.clipped[y * 6 + x], if near { 0b111 } else { 0 }, "({x}, {y})");
            }
        }
        // Away from it, an identity camera gives the flat rate back in every channel.
        for c in 0..3 {
            assert!((f64::from(m.rgb[c]) - 10000.0 / 1000.0 / 2.0).abs() < 1e-6, "{}", m.rgb[c]);
        }
        // Clipped in one exposure only, it is measured by the other and not flagged.
        let frames = [mosaic_frame(0.001, 110, 600), mosaic_frame(0.004, 140, 4000)];
        assert_eq!(merge(&frames, &SENSOR, [2.0; 3]).unwrap().clipped_pixels(), 0);
    }

    #[test]
    fn a_frame_like_the_dark_one_shows_no_light() {
        let dark = frame(0.01, &[100; 30_000]);
        let mut lit = dark.clone();
        assert!(!shows_light(&lit, &dark, 2.0));
        for v in lit.data.iter_mut().take(300) {
            *v = 400;
        }
        assert!(shows_light(&lit, &dark, 2.0));
    }
}
