//! `auto`: each pixel modelled only as much as its own samples need.
//!
//! MBA's levels are nested: after level l the fit is one spline of `start · 2^(l−1)`
//! patches per side, and each further level fits what the levels before it left. Per
//! pixel, a held-out fit (a quarter of the samples left out, the others fitted level by
//! level) measures each level's error on the left-out samples; the pixel keeps the fewest
//! levels whose held-out error is within `target` (relative) of the full depth's and that
//! fit their own samples as closely as the full depth predicts the left-out ones (or whose
//! held-out error is under a tenth of `target` relative to the left-out samples), plus one
//! ([`DEEPER`]). That is where the held-out error stops falling: the finer levels would fit
//! the samples' noise, or nothing. A pixel that needs the full depth is the `mba` method's,
//! but for the coefficients it keeps: as few as its own held-out error allows
//! ([`loosened_threshold`]), never more than the rule's. One that stops earlier keeps its
//! control lattice, refitted from all its samples, which needs no grid, transform or
//! selection.
//!
//! As a [`Reconstruction`] (for `eval`, `inspect` and the studies) the chosen spline is
//! evaluated at the target; `process` stores the lattice itself (see `jobs::process`).

use super::mba::{Lattices, MbaOperator, Multilevel};
use super::operator::Sparse;
use super::{Operator, ReconError, Reconstruction, Target};

/// The default target: a level may be left out if the held-out error grows by at most 2 %.
pub const DEFAULT_TARGET: f64 = 0.02;
/// A level is also enough when its held-out error is under this fraction of `target`
/// relative to the samples: noise-free samples of a smooth function would otherwise
/// always call for the full depth, whose error keeps falling where none is visible.
const FLOOR: f64 = 0.1;
/// Levels kept beyond what the held-out fit needs: it has three quarters of the samples,
/// and the fit of all of them resolves finer detail. Measured on `sim.toml`'s capture
/// (`eval --methods mba,auto`): E_avg 14.63 % without it, 13.69 % with it, 13.52 % for
/// `mba`.
const DEEPER: usize = 1;
/// Below this many samples a pixel is not validated (a quarter of them would be too few to
/// judge by) and gets the full depth.
const MIN_SAMPLES: usize = 16;

/// `auto[:TARGET]`: per pixel, MBA stopped at the level its held-out error calls for.
#[derive(Debug, Clone, Copy)]
pub struct Auto {
    /// The relative growth of the held-out error a pixel may take for fewer levels.
    pub target: f64,
    pub mba: Multilevel,
}

/// What a pixel keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Model {
    /// MBA stopped after this many levels, kept as its control lattice.
    Lattice(usize),
    /// MBA at its full depth, kept as the `mba` method's wavelet coefficients.
    Full,
}

impl Model {
    /// `mba` for the full depth, `mbaL` for MBA stopped after L levels.
    pub fn name(&self) -> String {
        self.name_in("auto")
    }

    /// Its name in a field of `method`: there, the full model is the method's own
    /// reconstruction (`mba` for `auto`).
    pub fn name_in(&self, method: &str) -> String {
        match self {
            Model::Lattice(l) => format!("mba{l}"),
            Model::Full if method.starts_with("auto") => "mba".into(),
            Model::Full => method.to_string(),
        }
    }
}

/// The held-out test of every pixel: the fit of the kept three quarters of the samples,
/// and each level's spline at the left-out quarter.
pub struct Chooser {
    train: Vec<usize>,
    test: Vec<usize>,
    fit: MbaOperator,
    at_test: Vec<Sparse>,
    target: f64,
}

/// Whether sample `i` is in the held-out quarter: a fixed hash of its index (splitmix64),
/// so that the choice is the same on every run and machine.
fn held_out(i: usize) -> bool {
    let mut z = (i as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) % 4 == 3
}

impl Chooser {
    /// The test for samples at `directions`; None if they are too few to test with.
    pub fn new(auto: &Auto, directions: &[[f64; 3]]) -> Result<Option<Chooser>, ReconError> {
        if directions.len() < MIN_SAMPLES {
            return Ok(None);
        }
        // A quarter spread over the whole set, not every fourth index: the rig's samples
        // run light by light, so every fourth would leave out whole elevations.
        let (test, train): (Vec<usize>, Vec<usize>) = (0..directions.len()).partition(|&i| held_out(i));
        let at = |set: &[usize]| set.iter().map(|&i| directions[i]).collect::<Vec<_>>();
        let fit = auto.mba.fitter(&at(&train), &Target::Points(at(&test)))?;
        let lattices = fit.lattices();
        let at_test = (1..=lattices.levels).map(|l| lattices.evaluation(l, &at(&test))).collect();
        Ok(Some(Chooser { train, test, fit, at_test, target: auto.target }))
    }

    /// The model of each pixel of `input` (samples × `lanes`, three lanes a pixel), and its
    /// full depth's held-out error.
    pub fn choose(&self, input: &[f32], lanes: usize) -> Verdict {
        let levels = self.at_test.len();
        let pixels = lanes / 3;
        let rows = |set: &[usize]| -> Vec<f32> { set.iter().flat_map(|&s| input[s * lanes..(s + 1) * lanes].iter().copied()).collect() };
        let (train, test) = (rows(&self.train), rows(&self.test));
        // Per level and pixel, the squared error on the left-out samples, and the squared
        // residual on the fitted ones (which the fit tracks itself, but for the last level).
        let mut error = vec![0f64; levels * pixels];
        let mut residual = vec![0f64; levels * pixels];
        let mut predicted = vec![0f32; test.len()];
        self.fit.fit(&train, lanes, levels, |level, control, mean, left| {
            self.at_test[level - 1].apply(control, lanes, &mut predicted);
            let error = &mut error[(level - 1) * pixels..level * pixels];
            for (p, s) in predicted.chunks_exact(lanes).zip(test.chunks_exact(lanes)) {
                for (j, e) in error.iter_mut().enumerate() {
                    for c in 3 * j..3 * j + 3 {
                        *e += f64::from(s[c] - p[c] - mean[c]).powi(2);
                    }
                }
            }
            let residual = &mut residual[(level - 1) * pixels..level * pixels];
            for row in left.unwrap_or_default().chunks_exact(lanes) {
                for (j, e) in residual.iter_mut().enumerate() {
                    *e += row[3 * j..3 * j + 3].iter().map(|&r| f64::from(r).powi(2)).sum::<f64>();
                }
            }
        });
        let share = self.test.len() as f64 / self.train.len() as f64;
        let mut energy = vec![0f64; pixels];
        for s in test.chunks_exact(lanes) {
            for (j, e) in energy.iter_mut().enumerate() {
                *e += (3 * j..3 * j + 3).map(|c| f64::from(s[c]).powi(2)).sum::<f64>();
            }
        }
        let (allowed, floor) = ((1.0 + self.target).powi(2), (FLOOR * self.target).powi(2));
        let held_out = (0..pixels)
            .map(|j| {
                let e = (error[(levels - 1) * pixels + j] / energy[j]).sqrt();
                if e.is_finite() {
                    e
                } else {
                    0.0
                }
            })
            .collect();
        let models = (0..pixels)
            .map(|j| {
                let at = |level: usize| error[(level - 1) * pixels + j];
                let full = at(levels);
                if !(full.is_finite() && energy[j].is_finite()) {
                    return Model::Full;
                }
                if energy[j] == 0.0 {
                    // Nothing to judge by: a pixel of zeros needs one level, anything else
                    // the full depth.
                    let zero = input.chunks_exact(lanes).all(|row| row[3 * j..3 * j + 3].iter().all(|&v| v == 0.0));
                    return if zero { Model::Lattice(1) } else { Model::Full };
                }
                // A level must also fit its own samples as well as the full depth predicts
                // the left-out ones: a highlight that only a few samples catch is as
                // unpredictable at every depth, and a shallow spline would smear it.
                let fits = |level: usize| residual[(level - 1) * pixels + j] * share <= full;
                (1..levels)
                    .find(|&l| (at(l) <= allowed * full && fits(l)) || at(l) <= floor * energy[j])
                    .map(|l| l + DEEPER)
                    .filter(|&l| l < levels)
                    .map_or(Model::Full, Model::Lattice)
            })
            .collect();
        Verdict { models, held_out }
    }
}

/// The held-out test's verdict on the pixels of a tile.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    /// Each pixel's model.
    pub models: Vec<Model>,
    /// Each pixel's relative error on the left-out samples at the full depth (0 where it
    /// was not measured): how far off its reconstruction is between its samples.
    pub held_out: Vec<f64>,
}

impl Verdict {
    /// The full depth for every one of `pixels`, nothing measured.
    fn untested(pixels: usize) -> Verdict {
        Verdict { models: vec![Model::Full; pixels], held_out: vec![0.0; pixels] }
    }
}

/// The coefficients a full-depth pixel keeps are its model too. A pixel whose
/// reconstruction is `held_out` off between its samples (relative) gains nothing from
/// coefficients far under that: dropping a relative `t` of it, unrelated to the
/// reconstruction's own error, makes the error √(e² + t²), which `target` bounds by
/// (1 + target)·e when t = e·√((1 + target)² − 1) (0.2·e at the default 2 %). Never above
/// [`CEILING`]: the held-out error counts the samples' noise too, which is no error of the
/// reconstruction, and a highlight that a few samples catch is unpredictable between them
/// while its coefficients still hold it where it was seen.
pub fn loosened_threshold(target: f64, held_out: f64) -> f64 {
    let t = held_out * ((1.0 + target).powi(2) - 1.0).sqrt();
    if t.is_finite() {
        t.clamp(0.0, CEILING)
    } else {
        0.0
    }
}

/// The loosest threshold [`loosened_threshold`] gives. Measured on `sim.toml`'s capture
/// (`study auto`, relit L2 against the ground truth, `mba` 12.83 %): `auto` 13.06 % at
/// 1 %, 13.09 % at 2 % and 13.46 % at 5 %, its field 2.98×, 4.27× and 5.02× smaller than
/// `mba`'s; 1 % keeps it within 2 % of `mba`'s error.
pub const CEILING: f64 = 0.01;

impl Reconstruction for Auto {
    fn name(&self) -> String {
        if self.target == DEFAULT_TARGET {
            "auto".into()
        } else {
            format!("auto:{}", self.target)
        }
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        Ok(Box::new(AutoOperator::new(self, samples, target)?))
    }
}

/// The operator of `auto` for one set of sample directions: the test, the fit of all the
/// samples, and each level's spline at the target.
pub struct AutoOperator {
    chooser: Option<Chooser>,
    fit: MbaOperator,
    at_target: Vec<Sparse>,
    target: f64,
}

impl AutoOperator {
    pub fn new(auto: &Auto, samples: &[[f64; 3]], target: &Target) -> Result<AutoOperator, ReconError> {
        let fit = auto.mba.fitter(samples, target)?;
        let lattices = fit.lattices();
        let directions = target.directions();
        let at_target = (1..=lattices.levels).map(|l| lattices.evaluation(l, &directions)).collect();
        Ok(AutoOperator { chooser: Chooser::new(auto, samples)?, fit, at_target, target: auto.target })
    }

    /// The lattices a pixel's [`Model::Lattice`] is one of.
    pub fn lattices(&self) -> Lattices {
        self.fit.lattices()
    }

    /// Each pixel's model; the full depth for all if the samples are too few to test.
    pub fn choose(&self, input: &[f32], lanes: usize) -> Verdict {
        match &self.chooser {
            Some(c) => c.choose(input, lanes),
            None => Verdict::untested(lanes / 3),
        }
    }

    /// The threshold a full-depth pixel may take, by [`loosened_threshold`].
    pub fn loosened_threshold(&self, held_out: f64) -> f64 {
        loosened_threshold(self.target, held_out)
    }

    /// Fits the pixels of `input` whose model is a lattice, up to their level, and hands
    /// `visit` each one's index and level and its lattice with its mean folded in
    /// (controls × 3, RGB interleaved): the B-spline weights sum to one, so the lattice
    /// alone is R.
    pub fn fit_lattices(&self, input: &[f32], lanes: usize, models: &[Model], mut visit: impl FnMut(usize, usize, Vec<f32>)) {
        let deepest = models.iter().filter_map(|m| if let Model::Lattice(l) = m { Some(*l) } else { None }).max();
        let Some(deepest) = deepest else { return };
        self.fit.fit(input, lanes, deepest, |level, control, mean, _| {
            for (j, _) in models.iter().enumerate().filter(|(_, m)| **m == Model::Lattice(level)) {
                let values = control.chunks_exact(lanes).flat_map(|row| (3 * j..3 * j + 3).map(|c| row[c] + mean[c])).collect();
                visit(j, level, values);
            }
        });
    }
}

impl Operator for AutoOperator {
    fn inputs(&self) -> usize {
        self.fit.inputs()
    }

    fn outputs(&self) -> usize {
        self.fit.outputs()
    }

    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        let models = self.choose(input, lanes).models;
        let levels = self.at_target.len();
        let outputs = self.outputs();
        self.fit.fit(input, lanes, levels, |level, control, mean, _| {
            let chosen: Vec<usize> = (0..models.len()).filter(|&j| models[j] == if level == levels { Model::Full } else { Model::Lattice(level) }).collect();
            if chosen.is_empty() {
                return;
            }
            // The chosen pixels' lanes side by side, through this level's spline.
            let narrow = 3 * chosen.len();
            let gathered: Vec<f32> =
                control.chunks_exact(lanes).flat_map(|row| chosen.iter().flat_map(move |&j| row[3 * j..3 * j + 3].iter().copied())).collect();
            let mut values = vec![0f32; outputs * narrow];
            self.at_target[level - 1].apply(&gathered, narrow, &mut values);
            for (o, v) in out.chunks_exact_mut(lanes).zip(values.chunks_exact(narrow)) {
                for (k, &j) in chosen.iter().enumerate() {
                    for c in 0..3 {
                        o[3 * j + c] = v[3 * k + c] + mean[3 * j + c];
                    }
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use reflectrig_core::sphere::{direction_from_az_el, dot};

    fn rig() -> Vec<[f64; 3]> {
        crate::rig::DirectionSet::nominal(32, 40).directions().to_vec()
    }

    /// Pixels (three lanes each) of R(ω) = f(ω) at `directions`, as samples × lanes.
    fn samples(directions: &[[f64; 3]], pixels: &[&dyn Fn([f64; 3]) -> f64]) -> Vec<f32> {
        directions.iter().flat_map(|&d| pixels.iter().flat_map(move |f| [f(d) as f32; 3])).collect()
    }

    #[test]
    fn a_smooth_pixel_keeps_few_levels_and_a_sharp_highlight_the_full_depth() {
        let directions = rig();
        let n = direction_from_az_el(0.7, 1.0);
        let smooth = |d: [f64; 3]| 0.4 + 0.3 * d[2];
        let highlight = |d: [f64; 3]| 0.05 + 5.0 * dot(d, n).max(0.0).powi(60);
        let input = samples(&directions, &[&smooth, &highlight, &|_| 0.0]);
        let choose = |target: f64| {
            let auto = Auto { target, mba: Multilevel::PAPER };
            AutoOperator::new(&auto, &directions, &Target::Points(directions.clone())).unwrap().choose(&input, 9).models
        };
        let (strict, loose) = (choose(0.2), choose(1.0));
        let Model::Lattice(l) = strict[0] else { panic!("{strict:?}") };
        assert!(matches!(loose[0], Model::Lattice(k) if k < l), "{loose:?} against {strict:?}");
        assert_eq!(choose(DEFAULT_TARGET)[1], Model::Full);
        assert_eq!((strict[2], loose[2]), (Model::Lattice(1), Model::Lattice(1)));
    }

    #[test]
    fn a_full_depth_pixel_is_exactly_mba_and_a_lattice_pixel_its_spline() {
        let directions = rig();
        let n = direction_from_az_el(2.0, 0.8);
        let highlight = |d: [f64; 3]| 0.05 + 5.0 * dot(d, n).max(0.0).powi(60);
        let smooth = |d: [f64; 3]| 0.2 + 0.1 * d[0];
        let input = samples(&directions, &[&highlight, &smooth]);
        let target = Target::Points(crate::rig::DirectionSet::nominal(7, 9).directions().to_vec());
        let auto = Auto { target: DEFAULT_TARGET, mba: Multilevel::PAPER };
        let op = AutoOperator::new(&auto, &directions, &target).unwrap();
        let models = op.choose(&input, 6).models;
        let Model::Lattice(level) = models[1] else { panic!("{models:?}") };
        assert_eq!(models[0], Model::Full);
        let mut got = vec![0f32; target.len() * 6];
        op.apply(&input, 6, &mut got);
        let mut mba = vec![0f32; target.len() * 6];
        Multilevel::PAPER.operator(&directions, &target).unwrap().apply(&input, 6, &mut mba);
        for (g, m) in got.chunks_exact(6).zip(mba.chunks_exact(6)) {
            assert_eq!(g[..3], m[..3]);
        }
        // The lattice pixel: its folded lattice through its level's spline.
        let mut kept = Vec::new();
        op.fit_lattices(&input, 6, &models, |j, l, values| kept.push((j, l, values)));
        assert_eq!(kept.len(), 1);
        let (j, l, values) = &kept[0];
        assert_eq!((*j, *l), (1, level));
        let lattices = op.lattices();
        for (d, g) in target.directions().iter().zip(got.chunks_exact(6)) {
            let r: f64 = lattices.weights(level, *d).iter().map(|&(k, w)| w * f64::from(values[3 * k])).sum();
            assert!((r - f64::from(g[3])).abs() < 1e-5, "{r} vs {}", g[3]);
        }
    }

    #[test]
    fn the_verdict_gives_each_pixel_its_full_depths_held_out_error() {
        let directions = rig();
        let smooth = |d: [f64; 3]| 0.4 + 0.3 * d[2];
        // 10 % noise, a fixed pattern over the samples.
        let noisy = |d: [f64; 3]| 0.5 * (1.0 + 0.1 * (1e4 * (d[0] + 2.0 * d[1])).sin().signum());
        let input = samples(&directions, &[&smooth, &noisy, &|_| 0.0]);
        let auto = Auto { target: DEFAULT_TARGET, mba: Multilevel::PAPER };
        let verdict = AutoOperator::new(&auto, &directions, &Target::Points(directions.clone())).unwrap().choose(&input, 9);
        let e = &verdict.held_out;
        assert!(e[0] < 0.01 && (0.05..0.5).contains(&e[1]) && e[2] == 0.0, "{e:?}");
        // A relative error: samples scaled to either end of f32's range give the same
        // verdict, and so the same loosened threshold.
        for scale in [1e-20f32, 1e20] {
            let scaled: Vec<f32> = input.iter().map(|v| v * scale).collect();
            let op = AutoOperator::new(&auto, &directions, &Target::Points(directions.clone())).unwrap();
            let at_scale = op.choose(&scaled, 9);
            assert_eq!(at_scale.models, verdict.models, "{scale}");
            for (a, b) in at_scale.held_out.iter().zip(e) {
                assert!((a - b).abs() <= 1e-5 * b, "{scale}: {a} against {b}");
            }
        }
    }

    #[test]
    fn a_full_depth_pixel_drops_what_grows_its_error_by_the_target_and_at_most_the_ceiling() {
        for (target, e) in [(0.02, 0.04), (0.2, 0.01), (1.0, 0.003)] {
            let t = loosened_threshold(target, e);
            assert!(((e * e + t * t).sqrt() - (1.0 + target) * e).abs() < 1e-12, "{target} {e}: {t}");
        }
        assert_eq!(loosened_threshold(DEFAULT_TARGET, 10.0), CEILING);
        for nothing in [0.0, f64::NAN, f64::INFINITY] {
            assert_eq!(loosened_threshold(DEFAULT_TARGET, nothing), 0.0, "{nothing}");
        }
    }

    #[test]
    fn too_few_samples_to_test_give_the_full_depth() {
        let directions = crate::rig::DirectionSet::nominal(3, 4).directions().to_vec();
        let auto = Auto { target: DEFAULT_TARGET, mba: Multilevel::PAPER };
        let op = AutoOperator::new(&auto, &directions, &Target::Points(directions.clone())).unwrap();
        let input = samples(&directions, &[&|d| d[2]]);
        assert_eq!(op.choose(&input, 3), Verdict { models: vec![Model::Full], held_out: vec![0.0] });
    }
}
