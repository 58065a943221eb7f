//! The camera's sensor: linear response, shot and read noise, black level, clipping,
//! 16-bit output. Noise comes from a key, so the same scene state and exposure give the
//! same frame bit for bit, however often and whenever it is taken.

use crate::config::SimConfig;
use crate::rng::{key, Rng};

/// The simulated camera's colour filters: its red, green and blue photosites' response to
/// the scene's linear RGB, row by row. Their sums (0.55, 1, 0.7) are its response to white,
/// unequal as a real camera's are, so that the white balance has something to do.
pub const CAMERA_FROM_RGB: [f64; 9] = [0.45, 0.08, 0.02, 0.10, 0.80, 0.10, 0.02, 0.13, 0.55];

/// The mosaic's colours: `CFA[2 * (row % 2) + col % 2]`, 0 red, 1 green, 2 blue (RGGB).
pub const CFA: [u8; 4] = [0, 1, 1, 2];

/// One frame: 16-bit sensor values, row-major; RGB interleaved, or one value per
/// photosite for a mosaic ([`expose_mosaic`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub exposure_s: f64,
    pub data: Vec<u16>,
}

/// Exposes a radiance image (RGB, scene units) for `exposure_s` seconds. `noise_key`
/// identifies the scene state; frames of the same state and exposure are identical.
pub fn expose(config: &SimConfig, radiance: &[[f32; 3]], width: usize, height: usize, exposure_s: f64, noise_key: u64) -> Frame {
    let frame_key = key(&[noise_key, exposure_s.to_bits()]);
    let mut data = Vec::with_capacity(radiance.len() * 3);
    for (p, rgb) in radiance.iter().enumerate() {
        let mut rng = Rng::new(key(&[frame_key, p as u64]));
        for &l in rgb {
            data.push(photosite(config, f64::from(l) + config.ambient, exposure_s, &mut rng));
        }
    }
    Frame { width, height, exposure_s, data }
}

/// Exposes a radiance image as a Bayer mosaic ([`CFA`]) through the camera's filters
/// ([`CAMERA_FROM_RGB`]): one value per pixel, with the same noise model as [`expose`].
pub fn expose_mosaic(config: &SimConfig, radiance: &[[f32; 3]], width: usize, height: usize, exposure_s: f64, noise_key: u64) -> Frame {
    let frame_key = key(&[noise_key, exposure_s.to_bits(), 1]);
    let mut data = Vec::with_capacity(radiance.len());
    for (p, rgb) in radiance.iter().enumerate() {
        let (row, col) = (p / width.max(1), p % width.max(1));
        let l = filtered(rgb.map(|v| f64::from(v) + config.ambient), row, col);
        let mut rng = Rng::new(key(&[frame_key, p as u64]));
        data.push(photosite(config, l, exposure_s, &mut rng));
    }
    Frame { width, height, exposure_s, data }
}

/// What the photosite at `(row, col)` sees of linear RGB `rgb`: its colour filter's share.
pub fn filtered(rgb: [f64; 3], row: usize, col: usize) -> f64 {
    let c = usize::from(CFA[2 * (row % 2) + col % 2]);
    (0..3).map(|k| CAMERA_FROM_RGB[3 * c + k] * rgb[k]).sum()
}

/// One photosite's value for radiance `l` (in its filter's units): shot and read noise,
/// black level, clipping at full well.
fn photosite(config: &SimConfig, l: f64, exposure_s: f64, rng: &mut Rng) -> u16 {
    let signal_dn = l.max(0.0) * exposure_s * config.gain;
    let electrons = signal_dn * config.electrons_per_dn;
    let shot_dn = electrons.sqrt() * rng.normal() / config.electrons_per_dn;
    let read_dn = config.read_noise_dn * rng.normal();
    (f64::from(config.black_level) + signal_dn + shot_dn + read_dn).round().clamp(0.0, f64::from(config.saturation_level)) as u16
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> SimConfig {
        let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../rig-configs/sim-small.toml")).unwrap();
        SimConfig::parse(&text).unwrap().unwrap()
    }

    #[test]
    fn no_light_reads_the_black_level_with_read_noise() {
        let c = config();
        let frame = expose(&c, &vec![[0.0; 3]; 10_000], 100, 100, 0.01, 1);
        let values: Vec<f64> = frame.data.iter().map(|&v| f64::from(v)).collect();
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64).sqrt();
        assert!((mean - f64::from(c.black_level)).abs() < 0.1, "{mean}");
        assert!((sd - c.read_noise_dn).abs() < 0.1 * c.read_noise_dn, "{sd}");
    }

    #[test]
    fn the_signal_is_exposure_times_radiance_times_gain_with_shot_noise() {
        let c = config();
        let (l, t) = (0.5f32, 0.02);
        let frame = expose(&c, &vec![[l; 3]; 10_000], 100, 100, t, 2);
        let signal: Vec<f64> = frame.data.iter().map(|&v| f64::from(v) - f64::from(c.black_level)).collect();
        let mean = signal.iter().sum::<f64>() / signal.len() as f64;
        let expected = f64::from(l) * t * c.gain;
        assert!((mean - expected).abs() < 0.01 * expected, "{mean} vs {expected}");
        let var = signal.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / signal.len() as f64;
        let expected_var = expected / c.electrons_per_dn + c.read_noise_dn.powi(2);
        assert!((var - expected_var).abs() < 0.05 * expected_var, "{var} vs {expected_var}");
    }

    #[test]
    fn bright_pixels_clip_at_full_well_and_frames_repeat_bit_for_bit() {
        let c = config();
        let frame = expose(&c, &[[1e6; 3], [0.1; 3]], 2, 1, 0.01, 3);
        assert_eq!(&frame.data[..3], &[c.saturation_level; 3]);
        assert_eq!(frame, expose(&c, &[[1e6; 3], [0.1; 3]], 2, 1, 0.01, 3));
        assert_ne!(frame, expose(&c, &[[1e6; 3], [0.1; 3]], 2, 1, 0.01, 4));
    }
}
