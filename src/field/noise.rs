//! The noise-aware rule (`--denoise S`): a pixel keeps no coefficient that its samples'
//! noise explains, and the selection rule chooses from the rest.
//!
//! The reconstruction is linear in the samples (R = A s), and so is the analysis (c = W R):
//! independent noise of σ on every sample puts noise of σ gₖ on coefficient k, with
//! gₖ² = Σᵢ (W A)ₖᵢ² over the samples i. [`NoiseGain::measure`] finds every gₖ once per
//! run, by pushing unit samples through the method's shared operator and the transform.
//!
//! A pixel's σ, per channel, comes from its own coefficients at the finest level the
//! noise reaches (the finest whose RMS gain is at least a tenth of the largest level's:
//! finer than the samples' spacing, where a reconstruction puts little signal), those
//! of them with a gain of at least 2 % of the largest. It is the median of |cₖ| / gₖ
//! over them, / 0.6745 (the median absolute value of a unit normal), so that a
//! highlight's few large coefficients there do not move it. A coefficient is then dropped
//! when its value over its noise, in RMS over the channels, is under S.
//!
//! The noise is whatever the samples differ by from a smooth truth at that scale: sensor
//! noise, and an uncalibrated spread of the lights' intensities. A pixel reconstructed
//! from fewer samples (some clipped or dark) has its own operator, whose gains are
//! larger; its σ, estimated over the shared gains, takes in the overall factor.
//!
//! Compared once on `sim.toml`'s capture with captures of the same scene without the
//! noise, the estimate was 1.2 to 3.7 times the noise the coefficients carry (10th and
//! 90th percentiles of 48 pixels, median 1.7; never under): what signal there is at that
//! level only adds to it, so the rule errs towards dropping coefficients a few noise
//! levels high, never towards keeping noise.

use super::Compressor;
use crate::recon::operator::{for_each_weight_batch, Operator};

/// The median absolute value of a unit normal variate.
const MEDIAN_OF_NORMAL: f64 = 0.674_489_75;
/// The estimator's level: the finest whose RMS gain is at least this fraction of the
/// largest level's.
const REFERENCE_LEVEL_GAIN: f64 = 0.1;
/// The estimator's coefficients in that level: those whose gain is at least this fraction
/// of the largest (the others are where the grid has no samples near, as under the camera).
const REFERENCE_GAIN: f32 = 0.02;

/// Each coefficient's noise per unit of sample noise, and the coefficients a pixel's σ is
/// estimated from.
#[derive(Debug, Clone)]
pub struct NoiseGain {
    /// gₖ per coefficient index.
    pub gain: Vec<f32>,
    /// The coefficients the pixels' σ is estimated from.
    reference: Vec<usize>,
    /// 1 / gₖ² in f64, NaN where gₖ is 0 (for [`TileNoise`]'s product form).
    inverse_square: Vec<f64>,
}

/// The relative margin around 3 S² within which [`TileNoise`] leaves the decision to
/// [`NoiseGain::clear`]: each computes z² within a few ulps (1e-15) of its exact value.
/// Neither underflows: of f32 values, σ and gₖ, every product and quotient on the way is
/// at least 1e-244 in f64.
const MARGIN: f64 = 1e-12;

/// The noise of a tile's pixels, to decide [`NoiseGain::clear`] for each of their
/// coefficients with multiplications: z² = Σ_c (v_c / (σ_c gₖ))² by 1 / σ_c, known per pixel,
/// and 1 / gₖ², per coefficient, in place of three divisions, with the same answer: where
/// z² is within [`MARGIN`] of 3 S², the divisions decide.
pub struct TileNoise<'a> {
    gain: &'a NoiseGain,
    sigmas: f64,
    sigma: Vec<[f32; 3]>,
    /// 1 / σ per pixel and channel; NaN for a pixel with a channel of no noise, which the
    /// divisions decide.
    inverse: Vec<f64>,
    /// z² above which a coefficient stands clear for sure, and below which it does not.
    above: f64,
    below: f64,
}

impl TileNoise<'_> {
    /// 1 / σ of every lane (three per pixel, as the tile's), NaN for a pixel the product
    /// form cannot decide.
    pub fn inverse(&self) -> &[f64] {
        &self.inverse
    }

    /// 1 / gₖ² of coefficient k, NaN where gₖ is 0.
    #[inline(always)]
    pub fn inverse_square(&self, k: usize) -> f64 {
        self.gain.inverse_square[k]
    }

    /// Whether a coefficient whose z² in product form is `z2` stands clear, if that form
    /// is sure of it: (sure, clear). Without branches, since the answers follow no pattern.
    #[inline(always)]
    pub fn clear_if_sure(&self, z2: f64) -> (bool, bool) {
        let (clear, not) = (z2 > self.above, z2 < self.below);
        (clear | not, clear)
    }

    /// [`NoiseGain::clear`] for pixel `j`'s coefficient k of value `rgb`, by the divisions.
    pub fn clear(&self, k: usize, j: usize, rgb: [f32; 3]) -> bool {
        self.gain.clear(k, rgb, self.sigma[j], self.sigmas)
    }
}

/// Buffers reused from pixel to pixel.
#[derive(Default)]
pub struct NoiseScratch {
    /// [`NoiseGain::sigmas_of_tile`]'s ratios, one list per pixel and channel.
    tile_ratios: Vec<Vec<f32>>,
}

impl NoiseGain {
    /// The gains of `shared` (the method's operator to the compressor's grid) followed by
    /// the compressor's transform, from unit samples.
    pub fn measure(shared: &dyn Operator, compressor: &Compressor) -> NoiseGain {
        let mut squares = vec![0f64; shared.outputs()];
        for_each_weight_batch(shared, |out, lanes| {
            compressor.transform_lanes(out, lanes);
            for (k, row) in out.chunks_exact(lanes).enumerate() {
                squares[k] += row.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>();
            }
        });
        let gain: Vec<f32> = squares.iter().map(|&s| s.sqrt() as f32).collect();
        let grid = &compressor.grid;
        let level: Vec<usize> = (0..gain.len()).map(|k| crate::wavelet::grid::level_of(grid, k)).collect();
        let levels = level.iter().copied().max().unwrap_or(0);
        let rms: Vec<f64> = (0..=levels)
            .map(|l| {
                let (sum, n) = (0..gain.len()).filter(|&k| level[k] == l).fold((0f64, 0usize), |(s, n), k| (s + f64::from(gain[k]).powi(2), n + 1));
                if n > 0 {
                    (sum / n as f64).sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        let loudest = rms.iter().fold(0f64, |a, &r| a.max(r));
        let finest = (1..=levels).find(|&l| rms[l] > 0.0 && rms[l] >= REFERENCE_LEVEL_GAIN * loudest).unwrap_or(1);
        let largest = gain.iter().fold(0f32, |a, &g| a.max(g));
        let reference = (0..gain.len()).filter(|&k| level[k] == finest && gain[k] > 0.0 && gain[k] >= REFERENCE_GAIN * largest).collect();
        NoiseGain::new(gain, reference)
    }

    /// The gains `gain`, and the coefficients σ is estimated from.
    pub(super) fn new(gain: Vec<f32>, reference: Vec<usize>) -> NoiseGain {
        let inverse_square = gain.iter().map(|&g| if g > 0.0 { (1.0 / f64::from(g)).powi(2) } else { f64::NAN }).collect();
        NoiseGain { gain, reference, inverse_square }
    }

    /// The noise of the first `pixels` pixels of a transformed tile (`lanes` lanes, three
    /// per pixel), to drop what stands less than `sigmas` clear of it.
    pub fn of_tile(&self, data: &[f32], lanes: usize, pixels: usize, sigmas: f64, scratch: &mut NoiseScratch) -> TileNoise<'_> {
        self.tile_noise(self.sigmas_of_tile(data, lanes, pixels, scratch), sigmas)
    }

    /// The noise of pixels of noise `sigma`.
    pub(super) fn tile_noise(&self, sigma: Vec<[f32; 3]>, sigmas: f64) -> TileNoise<'_> {
        let inverse = sigma.iter().flat_map(|s| if s.iter().all(|&s| s > 0.0) { s.map(|s| 1.0 / f64::from(s)) } else { [f64::NAN; 3] }).collect();
        let threshold = 3.0 * sigmas * sigmas;
        let (above, below) = (threshold * (1.0 + MARGIN), threshold * (1.0 - MARGIN));
        TileNoise { gain: self, sigmas, sigma, inverse, above, below }
    }

    /// The σ per channel of each of the first `pixels` pixels of a transformed tile: the
    /// median of |cₖ| / gₖ over the reference coefficients (see the module's comment),
    /// read cell by cell for all pixels at once, since one pixel's lie a whole cell of
    /// lanes apart.
    fn sigmas_of_tile(&self, data: &[f32], lanes: usize, pixels: usize, scratch: &mut NoiseScratch) -> Vec<[f32; 3]> {
        let ratios = &mut scratch.tile_ratios;
        ratios.resize_with(ratios.len().max(3 * pixels), Vec::new);
        ratios.iter_mut().for_each(Vec::clear);
        for &k in &self.reference {
            let (row, g) = (&data[k * lanes..][..3 * pixels], self.gain[k]);
            for (list, &v) in ratios.iter_mut().zip(row) {
                let r = (v / g).abs();
                if r.is_finite() {
                    list.push(r);
                }
            }
        }
        (0..pixels).map(|j| std::array::from_fn(|c| median_sigma(&mut ratios[3 * j + c]))).collect()
    }

    /// Whether coefficient k, of value `rgb`, stands out of a pixel's noise `sigma` by at
    /// least `sigmas` (in RMS over the channels). A value where a channel has no noise
    /// stands out of it.
    pub fn clear(&self, k: usize, rgb: [f32; 3], sigma: [f32; 3], sigmas: f64) -> bool {
        let g = f64::from(self.gain[k]);
        let mut z2 = 0.0;
        for c in 0..3 {
            let noise = f64::from(sigma[c]) * g;
            if noise > 0.0 {
                z2 += (f64::from(rgb[c]) / noise).powi(2);
            } else if rgb[c] != 0.0 {
                return true;
            }
        }
        z2 >= 3.0 * sigmas * sigmas
    }
}

/// σ from a channel's ratios |cₖ| / gₖ: their median over that of a unit normal's
/// absolute value; 0 without any.
fn median_sigma(ratios: &mut [f32]) -> f32 {
    if ratios.is_empty() {
        return 0.0;
    }
    let mid = ratios.len() / 2;
    let (_, median, _) = ratios.select_nth_unstable_by(mid, f32::total_cmp);
    (f64::from(*median) / MEDIAN_OF_NORMAL) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::Rule;
    use crate::wavelet::Kernel;
    use reflectrig_core::sphere::LatLong;

    /// Samples on the grid's own cells: R is the samples, so their noise is white on it.
    struct Identity(usize);

    impl Operator for Identity {
        fn inputs(&self) -> usize {
            self.0
        }
        fn outputs(&self) -> usize {
            self.0
        }
        fn apply(&self, input: &[f32], _lanes: usize, out: &mut [f32]) {
            out.copy_from_slice(input);
        }
    }

    /// A unit normal variate from a seed (Box–Muller on two splitmix64 draws).
    fn normal(seed: u64) -> f32 {
        let mix = |mut z: u64| {
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let (u, v) = (mix(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(1)).max(1e-300), mix(seed ^ 0xdead_beef_cafe));
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    }

    #[test]
    fn a_pixels_noise_is_estimated_from_its_own_coefficients_and_its_signal_stands_clear_of_it() {
        let grid = LatLong { cols: 64, rows: 16 };
        for kernel in Kernel::ALL {
            let compressor = Compressor::new(kernel, grid, Rule::Threshold(0.002));
            let gain = NoiseGain::measure(&Identity(grid.len()), &compressor);
            assert!(gain.gain.iter().all(|g| g.is_finite() && *g > 0.0), "{kernel:?}");
            for (trial, sigma) in [1e-3f32, 0.05, 3e4].into_iter().enumerate() {
                // A smooth lobe of height 100 σ, its colour in the channels, plus white noise.
                let noise = |c: usize| -> Vec<f32> { (0..grid.len()).map(|i| sigma * normal((trial * 3 + c) as u64 * 1_000_003 + i as u64)).collect() };
                let lobe: Vec<f32> = (0..grid.len()).map(|i| (100.0 * sigma) * (-(((i % grid.cols) as f32 - 20.0) / 6.0).powi(2)).exp()).collect();
                let noisy = compressor.transform([0, 1, 2].map(|c| lobe.iter().zip(noise(c)).map(|(s, n)| s * (1.0 + c as f32) / 3.0 + n).collect()));
                let tile: Vec<f32> = (0..grid.len()).flat_map(|k| [noisy[0][k], noisy[1][k], noisy[2][k]]).collect();
                let estimate = gain.sigmas_of_tile(&tile, 3, 1, &mut NoiseScratch::default())[0];
                for (c, e) in estimate.iter().enumerate() {
                    assert!((0.8..1.5).contains(&(e / sigma)), "{kernel:?} σ {sigma}: channel {c} estimated at {e}");
                }
                // Of pure noise, S = 3 keeps almost nothing; the lobe's largest coefficient stands clear.
                let pure = compressor.transform([0, 1, 2].map(noise));
                let kept = (0..grid.len()).filter(|&k| gain.clear(k, [pure[0][k], pure[1][k], pure[2][k]], estimate, 3.0)).count();
                assert!(kept * 200 < grid.len(), "{kernel:?}: {kept} noise coefficients of {} kept", grid.len());
                let largest = (0..grid.len()).max_by(|&a, &b| noisy[0][a].abs().total_cmp(&noisy[0][b].abs())).unwrap();
                assert!(gain.clear(largest, [noisy[0][largest], noisy[1][largest], noisy[2][largest]], estimate, 3.0));
            }
        }
    }

    #[test]
    fn a_tiles_noise_aware_selection_keeps_what_each_pixel_alone_keeps() {
        let grid = LatLong { cols: 64, rows: 16 };
        let n = grid.len();
        for kernel in Kernel::ALL {
            let gain = NoiseGain::measure(&Identity(n), &Compressor::new(kernel, grid, Rule::Threshold(0.002)));
            let denoiser = Compressor::new(kernel, grid, Rule::Threshold(0.002)).denoising(gain, 2.0);
            // Pixels of their own noise levels (so that one pixel's σ on another's would
            // change what it keeps), a noise-free channel, all zeros, and a NaN.
            let pixel = |j: usize| -> [Vec<f32>; 3] {
                let sigma = [1e-3f32, 0.05, 2.0, 0.3, 1e-2][j];
                let r = [0, 1, 2].map(|c| {
                    (0..n)
                        .map(|i| {
                            let lobe = (100.0 * sigma) * (-(((i % grid.cols) as f32 - 20.0 - j as f32) / 6.0).powi(2)).exp();
                            let noise = if j == 3 && c == 2 { 0.0 } else { sigma * normal((j * 3 + c) as u64 * 1_000_003 + i as u64) };
                            if j == 4 {
                                0.0
                            } else {
                                lobe + noise
                            }
                        })
                        .collect()
                });
                let mut coeffs = denoiser.transform(r);
                if j == 1 {
                    coeffs[0][9] = f32::NAN;
                }
                coeffs
            };
            let pixels: Vec<[Vec<f32>; 3]> = (0..5).map(pixel).collect();
            // Two lanes of padding after them.
            let lanes = 3 * pixels.len() + 2;
            let mut tile = vec![0f32; n * lanes];
            for (j, coeffs) in pixels.iter().enumerate() {
                for (c, channel) in coeffs.iter().enumerate() {
                    for (i, &v) in channel.iter().enumerate() {
                        tile[i * lanes + 3 * j + c] = v;
                    }
                }
            }
            let together = denoiser.select_lanes(&tile, lanes, pixels.len(), &mut crate::field::Selection::default(), &[], &[]);
            for (j, coeffs) in pixels.iter().enumerate() {
                assert_eq!(together[j], denoiser.select(coeffs), "{kernel:?} pixel {j}");
            }
        }
    }

    #[test]
    fn a_channel_without_noise_keeps_what_it_holds_and_a_denoised_pixel_keeps_fewer() {
        let grid = LatLong { cols: 32, rows: 8 };
        let compressor = Compressor::new(Kernel::Cdf97, grid, Rule::Threshold(0.002));
        let gain = NoiseGain::measure(&Identity(grid.len()), &compressor);
        assert!(gain.clear(3, [0.0, 0.0, 1e-30], [1.0, 1.0, 0.0], 2.0));
        assert!(!gain.clear(3, [0.0, 0.0, 0.0], [1.0, 1.0, 0.0], 2.0));
        let r: [Vec<f32>; 3] = [0, 1, 2].map(|c| (0..grid.len()).map(|i| 1.0 + 0.01 * normal((c * 1000 + i) as u64)).collect());
        let plain = compressor.compress(r.clone());
        let denoiser = Compressor::new(Kernel::Cdf97, grid, Rule::Threshold(0.002)).denoising(gain, 2.0);
        let denoised = denoiser.compress(r.clone());
        assert!(denoised.indices.len() * 4 < plain.indices.len(), "{} of {}", denoised.indices.len(), plain.indices.len());
        assert!(denoised.indices.contains(&0), "the constant survives");
    }
}
