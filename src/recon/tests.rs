//! Ground-truth tests shared by every method: constants, interpolation, extremes.

use super::tile::{for_each_tile, SampleStack};
use super::*;
use crate::rig::DirectionSet;

fn rig() -> DirectionSet {
    DirectionSet::nominal(32, 40)
}

/// A stack of one channel-equal pixel per function, from `f` at every direction.
fn stack(dirs: &[[f64; 3]], functions: &[&dyn Fn([f64; 3]) -> f64]) -> SampleStack {
    let p = functions.len();
    let mut values = Vec::new();
    for &d in dirs {
        for f in functions {
            let v = f(d) as f32;
            values.extend_from_slice(&[v, v, v]);
        }
    }
    SampleStack { directions: dirs.to_vec(), pixels: p, values, valid: vec![true; dirs.len() * p] }
}

/// Reconstructs every pixel of `stack` at `target`: `[pixel][target][channel]`.
fn reconstruct(method: &dyn Reconstruction, stack: &SampleStack, target: &Target) -> Vec<Vec<[f32; 3]>> {
    let (tiles, _) = for_each_tile(method, stack, target, |range, out| {
        let lanes = range.len() * 3;
        range
            .clone()
            .enumerate()
            .map(|(i, _)| (0..target.len()).map(|m| [out[m * lanes + 3 * i], out[m * lanes + 3 * i + 1], out[m * lanes + 3 * i + 2]]).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    })
    .unwrap();
    tiles.into_iter().flatten().collect()
}

fn every_method() -> Vec<Box<dyn Reconstruction>> {
    parse_list("all").unwrap()
}

#[test]
fn every_method_reproduces_a_constant_on_the_grid_and_at_the_samples() {
    let set = rig();
    let sub: Vec<[f64; 3]> = set.regular_subset().iter().map(|&n| set.directions()[n]).collect();
    let s = stack(&sub, &[&|_| 0.75]);
    for method in every_method() {
        for target in [Target::Grid(reflectrig_core::sphere::LatLong::RIG), Target::Points(set.directions().to_vec())] {
            let out = reconstruct(method.as_ref(), &s, &target);
            let tolerance = 1e-4;
            for (m, v) in out[0].iter().enumerate() {
                assert!((v[0] / 0.75 - 1.0).abs() < tolerance, "{}: output {m} is {}", method.name(), v[0]);
            }
        }
    }
}

#[test]
fn the_interpolating_methods_pass_through_their_samples() {
    let set = rig();
    let sub: Vec<[f64; 3]> = set.regular_subset().iter().map(|&n| set.directions()[n]).collect();
    let bumpy = |d: [f64; 3]| 0.2 + d[2] * d[2] + 0.3 * (5.0 * d[0]).sin() * d[1];
    let s = stack(&sub, &[&bumpy]);
    let target = Target::Points(sub.clone());
    for name in ["zoh", "linear", "idw", "idw-all", "wavelet53", "wavelet97"] {
        let method = parse(name).unwrap();
        let out = reconstruct(method.as_ref(), &s, &target);
        for (k, d) in sub.iter().enumerate() {
            let want = bumpy(*d) as f32;
            assert!((out[0][k][0] - want).abs() < 1e-4, "{name}: sample {k}: {} vs {want}", out[0][k][0]);
        }
    }
}

#[test]
fn mba_fits_its_samples_within_what_its_finest_level_resolves() {
    let set = rig();
    let dirs = set.directions().to_vec();
    let bumpy = |d: [f64; 3]| 0.2 + d[2] * d[2] + 0.3 * (5.0 * d[0]).sin() * d[1];
    let s = stack(&dirs, &[&bumpy]);
    let out = reconstruct(&mba::Multilevel::PAPER, &s, &Target::Points(dirs.clone()));
    let worst = dirs.iter().enumerate().map(|(k, &d)| (out[0][k][0] as f64 - bumpy(d)).abs()).fold(0.0, f64::max);
    assert!(worst < 5e-3, "worst residual {worst}");
    // Fewer levels fit worse: the levels are what buys the fit.
    let coarse = mba::Multilevel { start: 2, levels: 3 };
    let out = reconstruct(&coarse, &s, &Target::Points(dirs.clone()));
    let coarse_worst = dirs.iter().enumerate().map(|(k, &d)| (out[0][k][0] as f64 - bumpy(d)).abs()).fold(0.0, f64::max);
    assert!(coarse_worst > 2.0 * worst, "3 levels {coarse_worst} vs 6 levels {worst}");
}

#[test]
fn the_wavelet_methods_refuse_an_irregular_direction_set() {
    let set = rig();
    let mut dirs = set.directions().to_vec();
    dirs[17] = reflectrig_core::sphere::direction_from_az_el(0.123, 0.456);
    for name in ["wavelet53", "wavelet97"] {
        let err = parse(name).unwrap().operator(&dirs, &Target::Grid(reflectrig_core::sphere::LatLong::RIG)).err().unwrap();
        let text = err.to_string();
        assert!(text.contains("regular lattice") && text.contains("linear or mba"), "{text}");
    }
}

#[test]
fn method_names_parse_and_unknown_ones_are_refused_with_the_list() {
    for name in ALL {
        assert_eq!(&parse(name).unwrap().name(), name);
    }
    assert_eq!(parse("idw8").unwrap().name(), "idw8");
    assert_eq!(parse("sh25:0").unwrap().name(), "sh25:0");
    for bad in ["spline", "wavelet", "shadow", "idwx", "sh", "hsh5", "autox"] {
        let err = parse(bad).err().unwrap().to_string();
        assert!(err.contains("zoh") && err.contains("mba"), "{bad}: {err}");
    }
}

#[test]
fn a_known_method_with_its_parameter_out_of_range_is_refused_saying_the_range() {
    for (bad, says) in [
        ("sh0", "BANDS is a whole number from 1 to 25"),
        ("sh26", "from 1 to 25"),
        ("sh5:-1", "TIKHONOV is a weight of 0 or more"),
        ("sh5:nan", "TIKHONOV"),
        ("idw0", "K, the nearest samples"),
        ("idw99999999999999999999999", "K, the nearest samples"),
        ("auto:-1", "TARGET"),
        ("auto:nan", "from 0 to 10"),
        ("auto:1e300", "from 0 to 10"),
    ] {
        let err = parse(bad).err().unwrap();
        assert!(matches!(err, ReconError::Parameter { .. }) && err.to_string().contains(says) && err.to_string().contains(bad), "{bad}: {err}");
    }
}

/// E_avg of one function over `dirs` (reconstructed from `sub`).
fn e_avg_of(method: &dyn Reconstruction, sub: &[[f64; 3]], dirs: &[[f64; 3]], f: &dyn Fn([f64; 3]) -> f64) -> f64 {
    let s = stack(sub, &[f]);
    let out = reconstruct(method, &s, &Target::Points(dirs.to_vec()));
    let (mut num, mut den) = (0.0, 0.0);
    for (k, &d) in dirs.iter().enumerate() {
        let e = out[0][k][0] as f64 - f(d);
        num += e * e;
        den += f(d) * f(d);
    }
    (num / den).sqrt()
}

#[test]
fn spherical_harmonics_reproduce_a_function_in_their_span() {
    let set = rig();
    let dirs = set.directions().to_vec();
    // Even in z (l + m even): survives the mirroring. Y_2^0 ∝ 3z² − 1, Y_4^2 ∝ (7z² − 1)(x² − y²).
    let f = |d: [f64; 3]| 0.3 + (3.0 * d[2] * d[2] - 1.0) + 0.5 * (7.0 * d[2] * d[2] - 1.0) * (d[0] * d[0] - d[1] * d[1]) + 0.7 * d[0];
    for bands in [5, 8, 15] {
        let e = e_avg_of(&sh::SphericalHarmonics { bands, tikhonov: 0.0 }, &dirs, &dirs, &f);
        // x alone is odd in z only with l+m odd? No: x = Y_1^1 (l + m = 2), in the span.
        assert!(e < 1e-5, "sh{bands}: {e}");
    }
}

#[test]
fn spherical_harmonics_of_a_cosine_lobe_improve_with_bands_and_stay_bounded_at_25() {
    let set = rig();
    let dirs = set.directions().to_vec();
    let sub: Vec<[f64; 3]> = set.regular_subset().iter().map(|&n| dirs[n]).collect();
    let normal = reflectrig_core::sphere::direction_from_az_el(0.4, 1.1);
    let lobe = move |d: [f64; 3]| reflectrig_core::sphere::dot(d, normal).max(0.0);
    let errors: Vec<f64> = ["sh3", "sh5", "sh8", "sh15"].iter().map(|b| e_avg_of(parse(b).unwrap().as_ref(), &sub, &dirs, &lobe)).collect();
    for w in errors.windows(2) {
        assert!(w[1] < w[0], "E_avg by bands 3, 5, 8, 15: {errors:?}");
    }
    let sh25 = parse("sh25").unwrap();
    let e25 = e_avg_of(sh25.as_ref(), &sub, &dirs, &lobe);
    assert!(e25.is_finite() && e25 < 1.0, "sh25: {e25} ({errors:?})");
    let s = stack(&sub, &[&lobe]);
    let grid = reconstruct(sh25.as_ref(), &s, &Target::Grid(reflectrig_core::sphere::LatLong::RIG));
    let peak = grid[0].iter().map(|v| v[0].abs()).fold(0.0, f32::max);
    assert!(peak.is_finite() && peak < 10.0, "sh25 on the grid peaks at {peak}");
}

#[test]
fn the_normalised_legendre_recurrence_is_orthonormal_up_to_band_25() {
    let bands = sh::MAX_BANDS;
    let harmonics: Vec<(usize, i64)> = (0..bands).flat_map(|l| (-(l as i64)..=l as i64).map(move |m| (l, m))).collect();
    // Gauss-free check: a fine lat-long grid over the whole sphere, midpoint rule.
    let (rows, cols) = (400, 128);
    let mut gram = [0f64; 8];
    let picks = [(0, 0), (24, 24), (24, -7), (13, 5)];
    for r in 0..rows {
        let theta = (r as f64 + 0.5) * std::f64::consts::PI / rows as f64;
        for c in 0..cols {
            let phi = (c as f64 + 0.5) * std::f64::consts::TAU / cols as f64;
            let d = reflectrig_core::sphere::direction_from_theta_phi(theta, phi);
            let y = sh::evaluate(bands, &harmonics, d);
            let w = theta.sin() * (std::f64::consts::PI / rows as f64) * (std::f64::consts::TAU / cols as f64);
            for (k, &(l, m)) in picks.iter().enumerate() {
                let i = harmonics.iter().position(|&h| h == (l, m)).unwrap();
                gram[k] += y[i] * y[i] * w;
            }
            let a = harmonics.iter().position(|&h| h == (24, 24)).unwrap();
            let b = harmonics.iter().position(|&h| h == (22, 24 - 2)).unwrap();
            gram[4] += y[a] * y[b] * w;
            assert!(y.iter().all(|v| v.is_finite()));
        }
    }
    for (k, g) in gram[..4].iter().enumerate() {
        assert!((g - 1.0).abs() < 1e-3, "‖Y{:?}‖² = {g}", picks[k]);
    }
    assert!(gram[4].abs() < 1e-3, "⟨Y24,24, Y22,22⟩ = {}", gram[4]);
}

#[test]
fn scaling_the_samples_by_1e8_or_1e_minus_8_changes_no_relative_error() {
    let set = rig();
    let dirs = set.directions().to_vec();
    let sub: Vec<[f64; 3]> = set.regular_subset().iter().map(|&n| dirs[n]).collect();
    let f = |d: [f64; 3]| 0.05 + (8.0 * (d[0] - 0.3).powi(2) + 8.0 * d[1] * d[1]).exp().recip();
    for method in every_method() {
        let base = e_avg_of(method.as_ref(), &sub, &dirs, &f);
        for scale in [1e-8, 1e8] {
            let g = move |d: [f64; 3]| scale * f(d);
            let e = e_avg_of(method.as_ref(), &sub, &dirs, &g);
            // f32 rounding of the scaled samples moves an error by ~1e-7 in absolute terms.
            assert!((e - base).abs() <= 1e-4 * base + 1e-6, "{}: {base} at 1, {e} at {scale}", method.name());
        }
    }
}

#[test]
fn an_all_zero_pixel_reconstructs_to_zero_and_bad_samples_never_reach_the_output() {
    let set = rig();
    let sub: Vec<[f64; 3]> = set.regular_subset().iter().map(|&n| set.directions()[n]).collect();
    let mut s = stack(&sub, &[&|_| 0.0, &|d| d[2], &|d| d[2]]);
    // Pixel 1: a NaN, an infinity and a large negative; pixel 2: marked clipped.
    let p = s.pixels;
    s.values[(3 * p + 1) * 3] = f32::NAN;
    s.values[(40 * p + 1) * 3 + 1] = f32::INFINITY;
    s.values[(41 * p + 1) * 3 + 2] = -5.0;
    s.valid[77 * p + 2] = false;
    s.values[(77 * p + 2) * 3] = 1e30;
    s.validate();
    for method in every_method() {
        let out = reconstruct(method.as_ref(), &s, &Target::Grid(reflectrig_core::sphere::LatLong::RIG));
        assert!(out[0].iter().all(|v| v == &[0.0; 3]), "{}: zero pixel", method.name());
        for px in [1, 2] {
            assert!(out[px].iter().flatten().all(|v| v.is_finite() && v.abs() < 10.0), "{}: pixel {px}", method.name());
        }
    }
}
