//! HDR merge of an exposure bracket into radiometrically calibrated samples.
//!
//! Per pixel and channel, the estimate of the signal rate is Σ s_j / Σ t_j over the
//! exposures j where the value is neither clipped nor under the noise floor: the
//! maximum-likelihood rate for shot-noise-limited values, which weights each exposure by
//! its time. Where every exposure is under the floor, all unclipped ones are used (a dark
//! pixel is measured as dark, not dropped). Where every exposure clips, the shortest one's
//! value is kept (a lower bound) and the pixel is flagged. The rate becomes a sample by
//! dividing by the camera's gain and the light's irradiance: radiance per unit irradiance.

use crate::dataset::Merged;
use crate::devices::camera::Frame;

/// Sensor facts the merge needs, from the config and the dark frame.
#[derive(Debug, Clone, Copy)]
pub struct Sensor {
    pub black_level: f64,
    pub saturation_level: f64,
    /// Signal (above black) under which a value is treated as noise, in DN.
    pub noise_floor_dn: f64,
    /// Digital numbers per unit radiance per second.
    pub gain: f64,
}

impl Sensor {
    /// The sensor of `config`, with its noise floor (three sigmas of read noise) measured
    /// on a dark frame. The engine and the studies take it from here, so they agree.
    pub fn from_dark(config: &crate::rig::RigConfig, dark: &DarkStats) -> Sensor {
        let cam = &config.camera;
        Sensor {
            black_level: f64::from(cam.black_level),
            saturation_level: f64::from(cam.saturation_level),
            noise_floor_dn: (3.0 * dark.sigma_dn).max(1.0),
            gain: cam.gain,
        }
    }
}

/// Merges frames of one direction (any order) lit with `irradiance`.
pub fn merge(frames: &[Frame], sensor: &Sensor, irradiance: f64) -> Merged {
    let (width, height) = (frames[0].width, frames[0].height);
    let n = width * height * 3;
    let mut shortest = 0;
    for (j, f) in frames.iter().enumerate() {
        if f.exposure_s < frames[shortest].exposure_s {
            shortest = j;
        }
    }
    let scale = 1.0 / (sensor.gain * irradiance);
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
        rgb[k] = (rate * scale) as f32;
    }
    Merged { width, height, rgb, clipped }
}

/// Statistics of a dark frame: mean signal above black and its noise, in DN.
#[derive(Debug, Clone, Copy)]
pub struct DarkStats {
    pub mean_dn: f64,
    pub sigma_dn: f64,
}

pub fn dark_stats(frame: &Frame, black_level: f64) -> DarkStats {
    let n = frame.data.len() as f64;
    let mean = frame.data.iter().map(|&v| f64::from(v) - black_level).sum::<f64>() / n;
    let var = frame.data.iter().map(|&v| (f64::from(v) - black_level - mean).powi(2)).sum::<f64>() / n;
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

    const SENSOR: Sensor = Sensor { black_level: 100.0, saturation_level: 4000.0, noise_floor_dn: 6.0, gain: 1000.0 };

    fn frame(t: f64, values: &[u16]) -> Frame {
        Frame { width: values.len() / 3, height: 1, exposure_s: t, data: values.to_vec() }
    }

    #[test]
    fn a_linear_pixel_merges_to_its_rate_over_gain_and_irradiance() {
        // Rate 10000 DN/s: 100 + 10 at 1 ms, 100 + 40 at 4 ms, 100 + 160 at 16 ms.
        let frames = [frame(0.001, &[110; 3]), frame(0.004, &[140; 3]), frame(0.016, &[260; 3])];
        let m = merge(&frames, &SENSOR, 2.0);
        for v in m.rgb {
            assert!((f64::from(v) - 10000.0 / 1000.0 / 2.0).abs() < 1e-6, "{v}");
        }
        assert_eq!(m.clipped, vec![0]);
    }

    #[test]
    fn clipped_exposures_get_no_weight_and_all_clipped_keeps_the_shortest_flagged() {
        // Rate 500000 DN/s: 600 above black at 1.2 ms, clipped at 16 ms.
        let frames = [frame(0.0012, &[700, 4000, 4000]), frame(0.016, &[4000, 4000, 4000])];
        let m = merge(&frames, &SENSOR, 1.0);
        assert!((f64::from(m.rgb[0]) - 500.0).abs() < 1e-3);
        assert!((f64::from(m.rgb[1]) - 3900.0 / 0.0012 / 1000.0).abs() < 1e-2);
        assert_eq!(m.clipped, vec![0b110]);
        assert_eq!(m.clipped_pixels(), 1);
    }

    #[test]
    fn a_dark_pixel_is_measured_as_dark_and_never_nan() {
        let frames = [frame(0.001, &[100, 99, 101]), frame(0.004, &[101, 100, 100])];
        let m = merge(&frames, &SENSOR, 1.0);
        assert!(m.rgb.iter().all(|v| v.is_finite() && v.abs() < 1.0));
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
