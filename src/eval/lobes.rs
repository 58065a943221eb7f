//! The lobe study's measures (issue 18): the relit rotating sliver with and without
//! specular lobes ([`crate::recon::lobe`]) against the simulator's ground truth, per pixel
//! class, by L2, H1 and the temporal jitter J ([`super::compression::Errors`]), beside
//! the plain sum of the samples with solid-angle weights (what a Light Stage does), and
//! the pixels a lobe made worse.

use rayon::prelude::*;
use reflectrig_core::sphere::{dot, LatLong};

use super::compression::Video;
use crate::recon::tile::SampleStack;

/// The relit video of the samples themselves: per frame, each sample weighted by the
/// lighting over its Voronoi cell (the cells of `grid` nearest its direction), radiance ×
/// solid angle. No reconstruction: a Light Stage's relighting. Invalid samples count as 0.
/// The weights are made once, for every chunk of pixels to relight.
pub struct SampleSum {
    /// Per frame, the samples it lights and their weights.
    frames: Vec<Vec<(usize, [f64; 3])>>,
}

impl SampleSum {
    /// The weights of samples in `directions` under each of `frames` (radiance on `grid`).
    pub fn new(directions: &[[f64; 3]], frames: &[[Vec<f64>; 3]], grid: &LatLong) -> SampleSum {
        let nearest: Vec<usize> = (0..grid.len())
            .into_par_iter()
            .map(|i| {
                let d = grid.direction(i / grid.cols, i % grid.cols);
                (0..directions.len()).max_by(|&a, &b| dot(directions[a], d).total_cmp(&dot(directions[b], d))).unwrap_or(0)
            })
            .collect();
        let frames = frames
            .iter()
            .map(|l| {
                let mut weights = vec![[0f64; 3]; directions.len()];
                for (i, &j) in nearest.iter().enumerate() {
                    let omega = grid.solid_angle(i / grid.cols);
                    for c in 0..3 {
                        weights[j][c] += l[c][i] * omega;
                    }
                }
                weights.into_iter().enumerate().filter(|(_, w)| w.iter().any(|&w| w != 0.0)).collect()
            })
            .collect();
        SampleSum { frames }
    }

    /// The pixels of `stack` (whose samples are in the directions this was made for)
    /// relit into `video` (a frame per lighting, of whole images) at `pixels[k]`, stack
    /// pixel k's image pixel.
    pub fn relight(&self, stack: &SampleStack, pixels: &[usize], video: &mut Video) {
        for (lit, image) in self.frames.iter().zip(video.iter_mut()) {
            let relit: Vec<[f32; 3]> = (0..stack.pixels)
                .into_par_iter()
                .map(|k| {
                    let mut acc = [0f64; 3];
                    for &(j, w) in lit {
                        if stack.valid[j * stack.pixels + k] {
                            let v = stack.rgb(j, k);
                            for c in 0..3 {
                                acc[c] += f64::from(v[c]) * w[c];
                            }
                        }
                    }
                    acc.map(|v| v as f32)
                })
                .collect();
            for (k, &p) in pixels.iter().enumerate() {
                image[p] = relit[k];
            }
        }
    }
}

/// How much the pixels `candidates`' error against `truth` over all frames grew from
/// `before` to `after`, relative to each pixel's own truth norm: every pixel that grew by
/// more than `limit`, the worst first, as (image pixel, growth), and the worst growth of
/// all (0 if none grew).
pub fn worst_growth(before: &Video, after: &Video, truth: &Video, candidates: &[usize], limit: f64) -> (Vec<(usize, f64)>, f64) {
    let norm = |v: &Video, p: usize| -> f64 {
        v.iter().zip(truth).map(|(f, t)| (0..3).map(|c| (f64::from(f[p][c]) - f64::from(t[p][c])).powi(2)).sum::<f64>()).sum::<f64>().sqrt()
    };
    let growth: Vec<f64> = candidates
        .par_iter()
        .map(|&p| {
            let own = truth.iter().map(|t| t[p].iter().map(|&v| f64::from(v).powi(2)).sum::<f64>()).sum::<f64>().sqrt();
            if own > 0.0 {
                (norm(after, p) - norm(before, p)) / own
            } else {
                0.0
            }
        })
        .collect();
    let mut worse: Vec<(usize, f64)> = candidates.iter().copied().zip(growth.iter().copied()).filter(|&(_, g)| g > limit).collect();
    worse.sort_by(|a, b| b.1.total_cmp(&a.1));
    (worse, growth.iter().copied().fold(0.0, f64::max))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sample_sum_of_a_constant_pixel_under_a_uniform_sky_is_the_hemispheres_solid_angle() {
        let grid = LatLong { cols: 64, rows: 16 };
        let directions: Vec<[f64; 3]> =
            (0..40).map(|k| reflectrig_core::sphere::direction_from_theta_phi(0.1 + 1.3 * (k % 5) as f64 / 4.0, k as f64 * 0.7)).collect();
        let n = directions.len();
        let stack = SampleStack { directions, pixels: 1, values: vec![0.5; n * 3], valid: vec![true; n] };
        let sky = [vec![1.0; grid.len()], vec![1.0; grid.len()], vec![1.0; grid.len()]];
        let mut v: Video = vec![vec![[0.0; 3]; 2]];
        SampleSum::new(&stack.directions, &[sky], &grid).relight(&stack, &[1], &mut v);
        let hemisphere: f64 = (0..grid.len()).map(|i| grid.solid_angle(i / grid.cols)).sum();
        assert_eq!(v[0][0], [0.0; 3]);
        assert!((f64::from(v[0][1][0]) - 0.5 * hemisphere).abs() < 1e-4, "{:?}", v[0][1]);
    }

    #[test]
    fn only_pixels_that_got_worse_count_as_grown() {
        let truth: Video = vec![vec![[1.0; 3], [1.0; 3]]; 2];
        let before: Video = vec![vec![[1.1; 3], [1.0; 3]]; 2];
        let after: Video = vec![vec![[1.0; 3], [1.05; 3]]; 2];
        let (worse, worst) = worst_growth(&before, &after, &truth, &[0, 1], 0.01);
        assert!((worst - 0.05).abs() < 1e-6 && worse.len() == 1 && worse[0].0 == 1, "{worst} {worse:?}");
    }
}
