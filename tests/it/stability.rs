//! Numerical stability at the extremes, over the whole chain: HDR merge, every
//! reconstruction, the wavelet transforms, selection, the field file and relighting, on
//! generated inputs. Every stage must stay finite and bounded, and these bounds hold:
//!
//! - scale: samples × 2^k (k from −66 to 66, past 1e−20 … 1e20) give the same kept
//!   coefficients, their values × 2^k exactly and the relit frames × 2^k to 1e−6;
//!   samples × 10^x (x from −20 to 20) give frames × 10^x to 1e−5
//!   relative in f32 (for methods whose gain is at most 100; beyond, f32's rounding of
//!   the scaled samples times the gain) and to f16's precision in f16 (a pixel's scale
//!   carries the range), plus, at a threshold rule, twice the rule's own error (f32's
//!   rounding may swap coefficients tied at the cutoff);
//! - pathological pixels (zero, constant, one sample 1e6 times the rest, all but three
//!   samples dropped, every sample clipped, alternating read noise) relight finitely, a
//!   zero pixel to zero, a constant one to the constant's irradiance within 2 %, and
//!   none (nor one valid only in a 20° cap) reconstructs beyond 50 times its samples;
//! - pathological directions (three, one small cap, duplicated, at the zenith and the
//!   horizon) either give a clear error or an operator whose gain (the most |R| per unit
//!   sample) is at most 2 × 10^4: the global fits refuse directions that do not determine
//!   their terms (gain over 10^4 on a 5.6° probe grid, `recon::linalg::MAX_GAIN`);
//! - SH at 1 and 25 bands without regularisation, MBA at 1 and 8 levels, and every basis
//!   at every level count a grid up to 256 × 64 allows;
//! - lighting: a delta light, an environment map of one hot texel and one of 1e30; a
//!   sliver down to 1e-20° wide relights in proportion to its width, and a narrower one
//!   (zero too) is refused;
//! - the HDR merge: irradiance from 1e−20 to 1e20, exposures from 1 µs to 1000 s, values
//!   clipped or dark in every exposure or below black give finite samples, inverse to
//!   the irradiance to 1e−6.

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

use proptest::prelude::*;
use reflectrig::field::file::{Header, Precision, Reader, Writer};
use reflectrig::field::{Compressor, Field, Rule};
use reflectrig::recon::linalg::MAX_GAIN;
use reflectrig::recon::mba::Multilevel;
use reflectrig::recon::operator;
use reflectrig::recon::tile::{pixel_channels, SampleStack};
use reflectrig::recon::{Method, Operator, Reconstruction, Target};
use reflectrig::relight::{project, relight, LightSpec};
use reflectrig::rig::DirectionSet;
use reflectrig::wavelet::{grid, Kernel};
use reflectrig_core::lighting::{EnvMap, Lighting};
use reflectrig_core::sphere::{direction_from_az_el, dot, CameraFrame, LatLong};

const GRID: LatLong = LatLong::RIG;

/// The rig's 320-direction regular subset (a lattice, so every method runs on it).
fn directions() -> &'static [[f64; 3]] {
    static DIRS: OnceLock<Vec<[f64; 3]>> = OnceLock::new();
    DIRS.get_or_init(|| {
        let set = DirectionSet::nominal(32, 40);
        set.regular_subset().iter().map(|&i| set.directions()[i]).collect()
    })
}

/// The methods of the chain: every one `--methods all` runs, and the extremes of the
/// models (SH without regularisation at 1 and 25 bands, MBA at 1 and 8 levels).
fn methods() -> Vec<(String, Box<dyn Reconstruction>)> {
    let mut out: Vec<(String, Box<dyn Reconstruction>)> =
        Method::parse_list("all").unwrap().into_iter().map(|m| (m.to_string(), m.reconstruction(&CameraFrame::IDENTITY))).collect();
    for name in ["sh1:0", "sh25:0"] {
        out.push((name.into(), name.parse::<Method>().unwrap().reconstruction(&CameraFrame::IDENTITY)));
    }
    for levels in [1, 8] {
        out.push((format!("mba{levels}"), Box::new(Multilevel { start: 2, levels })));
    }
    out
}

/// Each method's operator to the grid from [`directions`], built once for all cases.
fn shared(name: &str, method: &dyn Reconstruction) -> std::sync::Arc<dyn Operator> {
    static CACHE: OnceLock<Mutex<HashMap<String, std::sync::Arc<dyn Operator>>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(op) = cache.lock().unwrap().get(name) {
        return op.clone();
    }
    let op: std::sync::Arc<dyn Operator> = method.operator(directions(), &Target::Grid(GRID)).unwrap().into();
    cache.lock().unwrap().insert(name.into(), op.clone());
    op
}

/// A smooth pixel: a diffuse term and a lobe, from a few generated numbers in [0, 1).
fn pixel(p: [f64; 4], d: [f64; 3]) -> [f32; 3] {
    let n = direction_from_az_el(p[0] * std::f64::consts::TAU, 0.3 + 1.2 * p[1]);
    let lobe = dot(d, n).max(0.0).powf(2.0 + 60.0 * p[2]);
    let v = 0.05 + 0.6 * p[3] * d[2].max(0.0) + lobe;
    [v as f32, (0.7 * v) as f32, (0.4 * v + 0.01) as f32]
}

fn stack_of(dirs: &[[f64; 3]], pixels: &[[f64; 4]], scale: f32) -> SampleStack {
    let mut values = Vec::with_capacity(dirs.len() * pixels.len() * 3);
    for &d in dirs {
        for p in pixels {
            values.extend(pixel(*p, d).map(|v| v * scale));
        }
    }
    SampleStack { directions: dirs.to_vec(), pixels: pixels.len(), values, valid: vec![true; dirs.len() * pixels.len()] }
}

/// R on the grid of every pixel of `stack` (validated as the pipeline does).
fn grids(method: &dyn Reconstruction, op: &dyn Operator, mut stack: SampleStack) -> Vec<[Vec<f32>; 3]> {
    stack.validate();
    let target = Target::Grid(GRID);
    let (tiles, _) = reflectrig::recon::tile::apply_tiles(method, op, &stack, &target, |range, out| pixel_channels(out, range.len(), GRID.len())).unwrap();
    tiles.into_iter().flatten().collect()
}

/// The field of `grids` as a file holds it: compressed, written and read back.
fn field_of(grids: &[[Vec<f32>; 3]], kernel: Kernel, rule: Rule, precision: Precision) -> Field {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.field");
    let (name, value) = rule.describe();
    let header = Header {
        width: grids.len(),
        height: 1,
        grid_cols: GRID.cols,
        grid_rows: GRID.rows,
        basis: kernel.name().into(),
        method: "test".into(),
        rule: name.into(),
        value,
        precision,
        directions: "test".into(),
        source: "stability".into(),
        tile_pixels: 3,
        part: None,
        lattice: None,
        denoise: None,
        lobes: None,
    };
    let compressor = Compressor::new(kernel, GRID, rule);
    let mut w = Writer::create(&path, header).unwrap();
    let sparse: Vec<_> = grids.iter().map(|g| compressor.compress(g.clone())).collect();
    for tile in sparse.chunks(3) {
        w.tile(tile).unwrap();
    }
    w.finish().unwrap();
    Reader::open(&path).unwrap().read_all().unwrap()
}

/// Two slivers and a directional light, projected for `kernel`.
fn lights(kernel: Kernel) -> Vec<[Vec<f32>; 3]> {
    ["sliver:40:30", "sliver:200:11.25", "dir:35:120"]
        .iter()
        .map(|s| project(kernel, &GRID, &s.parse::<LightSpec>().unwrap().frames(&GRID).unwrap()[0]))
        .collect()
}

fn frames(field: &Field, lights: &[[Vec<f32>; 3]]) -> Vec<f64> {
    lights.iter().flat_map(|l| relight(field, l)).flat_map(|rgb| rgb.map(f64::from)).collect()
}

fn relative(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den.max(f64::MIN_POSITIVE)).sqrt()
}

/// What a threshold rule may add to [`relative`] between two fields of almost equal grids:
/// coefficients tied at the cutoff (common where a method interpolates linearly) are kept
/// in one and dropped in the other once f32 rounds the grids apart, which moves a frame by
/// up to the rule's own truncation error, twice over. That error is measured on the plain
/// field against all its coefficients, so a broken scaled field still shows. Zero for
/// rules that keep every coefficient.
fn cutoff_error(grids: &[[Vec<f32>; 3]], kernel: Kernel, rule: Rule, precision: Precision, frames_at_rule: &[f64], lights: &[[Vec<f32>; 3]]) -> f64 {
    if rule == Rule::Coeffs(GRID.len()) {
        return 0.0;
    }
    relative(frames_at_rule, &frames(&field_of(grids, kernel, Rule::Coeffs(GRID.len()), precision), lights))
}

fn field_values(f: &Field) -> Vec<f32> {
    let sparse = (0..f.pixels()).map(|p| f.offsets[p + 1] - f.offsets[p]).sum::<usize>();
    assert_eq!(sparse, f.indices.len());
    match &f.values {
        reflectrig::field::Values::F32(v) => v.clone(),
        reflectrig::field::Values::F16 { values, scales } => {
            (0..f.pixels()).flat_map(|p| (3 * f.offsets[p]..3 * f.offsets[p + 1]).map(move |i| values[i].to_f32() * scales[p])).collect()
        }
    }
}

fn unit_pixel() -> impl Strategy<Value = [f64; 4]> {
    [0.0..1.0f64, 0.0..1.0f64, 0.0..1.0f64, 0.0..1.0f64]
}

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
}

proptest! {
    #![proptest_config(config(24))]

    /// Scaling by a power of two is exact in floating point, so every stage must pass it
    /// through: the same kept indices, their values × 2^k exactly, the frames to 1e-6.
    #[test]
    fn samples_scaled_by_a_power_of_two_scale_the_field_exactly_and_the_frames_alike(
        k in -66i32..=66,
        pixels in prop::collection::vec(unit_pixel(), 1..4),
        m in 0usize..16,
        b in 0usize..3,
        f16 in any::<bool>(),
    ) {
        let all = methods();
        let (name, method) = &all[m % all.len()];
        let kernel = Kernel::ALL[b];
        let precision = if f16 { Precision::F16 } else { Precision::F32 };
        let op = shared(name, method.as_ref());
        let scale = 2f32.powi(k);
        let rule = Rule::Threshold(0.002);
        let plain = field_of(&grids(method.as_ref(), op.as_ref(), stack_of(directions(), &pixels, 1.0)), kernel, rule, precision);
        let scaled = field_of(&grids(method.as_ref(), op.as_ref(), stack_of(directions(), &pixels, scale)), kernel, rule, precision);
        prop_assert_eq!(&plain.indices, &scaled.indices, "{} {:?} at 2^{}: the kept coefficients", name, kernel, k);
        let (a, s) = (field_values(&plain), field_values(&scaled));
        for (x, y) in a.iter().zip(&s) {
            prop_assert!(y.is_finite() && *y == x * scale, "{} {:?} at 2^{}: {} became {}", name, kernel, k, x, y);
        }
        let light = lights(kernel);
        let (fa, fs) = (frames(&plain, &light), frames(&scaled, &light));
        for (x, y) in fa.iter().zip(&fs) {
            prop_assert!(y.is_finite() && (y - x * f64::from(scale)).abs() <= 1e-6 * (x * f64::from(scale)).abs(), "{} {:?} at 2^{}: frame {} became {}", name, kernel, k, x, y);
        }
    }

    /// Any factor from 1e−20 to 1e20: the frames follow it, to f32's rounding in f32
    /// fields and to f16's in f16 ones, never overflowing or flushing to zero.
    #[test]
    fn samples_scaled_by_any_factor_in_1e_minus_20_to_1e20_give_frames_scaled_alike(
        x in -20.0f64..=20.0,
        pixels in prop::collection::vec(unit_pixel(), 1..4),
        m in 0usize..16,
        b in 0usize..3,
    ) {
        let all = methods();
        let (name, method) = &all[m % all.len()];
        let kernel = Kernel::ALL[b];
        let op = shared(name, method.as_ref());
        let scale = 10f64.powf(x);
        let light = lights(kernel);
        // The scaled samples are rounded to f32, and a method amplifies that by up to its
        // gain: 1e-5 holds for gains up to 100 (every method here but unregularised SH25).
        let f32_bound = 1e-5 * (operator::gain(op.as_ref()) / 100.0).max(1.0);
        let (f16, q9) = ((Precision::F16, Rule::Threshold(0.002), 2e-3), (Precision::Q9, Rule::Threshold(0.002), 1e-2));
        let (plain_grids, scaled_grids) = (grids(method.as_ref(), op.as_ref(), stack_of(directions(), &pixels, 1.0)), grids(method.as_ref(), op.as_ref(), stack_of(directions(), &pixels, scale as f32)));
        for (precision, rule, bound) in [(Precision::F32, Rule::Coeffs(GRID.len()), f32_bound), f16, q9] {
            let plain = frames(&field_of(&plain_grids, kernel, rule, precision), &light);
            let scaled = frames(&field_of(&scaled_grids, kernel, rule, precision), &light);
            prop_assert!(scaled.iter().all(|v| v.is_finite()));
            let want: Vec<f64> = plain.iter().map(|v| v * scale).collect();
            let e = relative(&scaled, &want);
            let bound = bound + 2.0 * cutoff_error(&plain_grids, kernel, rule, precision, &plain, &light);
            prop_assert!(e <= bound, "{} {:?} {:?} at 1e{:.2}: {:e} relative", name, kernel, precision, x, e);
        }
    }
}

/// Found by the scale property: linear's Haar coefficients tie at the 0.2 % rule's cutoff,
/// and f32's rounding of samples × 10^−14.36 swaps three of them, which moves the
/// directional light's frame by 0.7 %. Kept all, the frames follow the factor to 3e-7.
#[test]
fn coefficients_tied_at_the_cutoff_move_scaled_frames_by_no_more_than_the_rules_own_error() {
    let all = methods();
    let (name, method) = &all[1];
    assert_eq!(name, "linear");
    let op = shared(name, method.as_ref());
    let pixels = [[0.7921489899004238, 0.8671435869552109, 0.8156160727400487, 0.4536827440455975]];
    let scale = 10f64.powf(-14.357605068362817);
    let light = lights(Kernel::Haar);
    let (plain_grids, scaled_grids) = (
        grids(method.as_ref(), op.as_ref(), stack_of(directions(), &pixels, 1.0)),
        grids(method.as_ref(), op.as_ref(), stack_of(directions(), &pixels, scale as f32)),
    );
    for rule in [Rule::Threshold(0.002), Rule::Coeffs(GRID.len())] {
        let (plain, scaled) = (field_of(&plain_grids, Kernel::Haar, rule, Precision::F16), field_of(&scaled_grids, Kernel::Haar, rule, Precision::F16));
        let (fp, fs) = (frames(&plain, &light), frames(&scaled, &light));
        let want: Vec<f64> = fp.iter().map(|v| v * scale).collect();
        let e = relative(&fs, &want);
        let cutoff = cutoff_error(&plain_grids, Kernel::Haar, rule, Precision::F16, &fp, &light);
        assert!(e <= 2e-3 + 2.0 * cutoff, "{rule:?}: {e:e} relative, the rule's own error {cutoff:e}");
        if rule == Rule::Coeffs(GRID.len()) {
            assert!(e <= 1e-6, "all kept: {e:e}");
        } else {
            assert_ne!(plain.indices, scaled.indices, "the tie this test is about is gone; find another");
        }
    }
}

/// A named pixel: its value and validity at each direction.
type Pixel = (&'static str, Vec<[f32; 3]>, Vec<bool>);

/// The pathological pixels, each over the [`directions`]: values and validity.
fn pathological(dirs: &[[f64; 3]]) -> Vec<Pixel> {
    let n = dirs.len();
    let ok = vec![true; n];
    let smooth: Vec<[f32; 3]> = dirs.iter().map(|&d| pixel([0.3, 0.5, 0.5, 0.8], d)).collect();
    let mut spike = smooth.clone();
    spike[n / 3] = spike[n / 3].map(|v| v * 1e6);
    let three: Vec<bool> = (0..n).map(|s| s % (n / 3) == 1).collect();
    // Valid only within 20° of one direction (19 of the 320).
    let centre = direction_from_az_el(1.0, 0.8);
    let cap: Vec<bool> = dirs.iter().map(|&d| dot(d, centre) > 20f64.to_radians().cos()).collect();
    // Read noise (σ of 3 DN at a gain of 1e4 DN per unit radiance) alternating in sign.
    let noise: Vec<[f32; 3]> = (0..n).map(|s| [3e-4 * if s % 2 == 0 { 1.0 } else { -1.0 }; 3]).collect();
    vec![
        ("zero", vec![[0.0; 3]; n], ok.clone()),
        ("constant", vec![[0.25, 0.5, 1.0]; n], ok.clone()),
        ("one sample 1e6 times the rest", spike, ok.clone()),
        ("all but three samples dropped", smooth.clone(), three),
        ("every sample clipped", smooth.clone(), vec![false; n]),
        ("valid only in one 20° cap", smooth, cap),
        ("alternating read noise", noise, ok),
    ]
}

fn stack_of_pixels(dirs: &[[f64; 3]], pixels: &[Pixel]) -> SampleStack {
    let mut values = Vec::new();
    let mut valid = Vec::new();
    for s in 0..dirs.len() {
        for (_, v, ok) in pixels {
            values.extend(v[s]);
            valid.push(ok[s]);
        }
    }
    SampleStack { directions: dirs.to_vec(), pixels: pixels.len(), values, valid }
}

/// The irradiance a constant R gets from the projected sliver `sliver:40:30`: R times
/// the sliver's solid angle on the grid.
fn sliver_solid_angle() -> f64 {
    let l = "sliver:40:30".parse::<LightSpec>().unwrap().frames(&GRID).unwrap().remove(0);
    (0..GRID.len()).map(|i| l[0][i] * GRID.solid_angle(i / GRID.cols)).sum()
}

#[test]
fn pathological_pixels_relight_finitely_through_every_method_and_basis() {
    let dirs = directions();
    let pixels = pathological(dirs);
    let stack = stack_of_pixels(dirs, &pixels);
    let omega = sliver_solid_angle();
    for (name, method) in methods() {
        let op = shared(&name, method.as_ref());
        let g = grids(method.as_ref(), op.as_ref(), stack.clone());
        for ((what, values, _), r) in pixels.iter().zip(&g) {
            let largest = values.iter().flatten().fold(0f32, |m, v| m.max(v.abs()));
            let worst = r.iter().flatten().fold(0f32, |m, v| if v.is_finite() { m.max(v.abs()) } else { f32::INFINITY });
            assert!(worst <= 50.0 * largest.max(1e-30), "{name}, {what}: R reaches {worst} for samples up to {largest}");
        }
        for kernel in Kernel::ALL {
            for precision in Precision::ALL {
                let field = field_of(&g, kernel, Rule::Threshold(0.002), precision);
                let relit = relight(&field, &lights(kernel)[0]);
                assert!(relit.iter().flatten().all(|v| v.is_finite()), "{name} {kernel:?} {precision}: {relit:?}");
                assert_eq!(relit[0], [0.0; 3], "{name} {kernel:?}: the zero pixel relights to zero");
                assert_eq!(relit[4], [0.0; 3], "{name} {kernel:?}: a pixel without a valid sample relights to zero");
                for (c, want) in [0.25, 0.5, 1.0].into_iter().enumerate() {
                    let got = f64::from(relit[1][c]) / (want * omega);
                    assert!((got - 1.0).abs() < 0.02, "{name} {kernel:?} {precision}: the constant pixel's channel {c} relights to {got} of its irradiance");
                }
            }
        }
    }
}

/// Direction sets no rig plans but a user's import or a broken calibration can give.
fn pathological_directions() -> Vec<(&'static str, Vec<[f64; 3]>)> {
    let cap: Vec<[f64; 3]> = (0..40).map(|i| direction_from_az_el(0.8 + 0.04 * f64::from(i % 7), 0.9 + 0.012 * f64::from(i / 7))).collect();
    let twice: Vec<[f64; 3]> = directions().iter().flat_map(|&d| [d, d]).collect();
    let mut poles = directions().to_vec();
    poles.extend([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [-0.6, 0.8, 0.0]]);
    vec![
        ("three directions", vec![direction_from_az_el(0.1, 0.5), direction_from_az_el(2.0, 0.9), direction_from_az_el(4.0, 0.3)]),
        ("all in one 5° cap", cap),
        ("every direction twice", twice),
        ("at the zenith and on the horizon", poles),
    ]
}

#[test]
fn pathological_direction_sets_give_a_clear_error_or_a_bounded_function() {
    let mut failures = Vec::new();
    for (what, dirs) in pathological_directions() {
        // Duplicated directions carry different values (two exposures disagreeing).
        let pixels: Vec<[f32; 3]> = dirs.iter().enumerate().map(|(s, &d)| pixel([0.2, 0.4, 0.3, 0.7], d).map(|v| v * (1.0 + 0.01 * (s % 2) as f32))).collect();
        let largest = pixels.iter().flatten().fold(0f32, |m, v| m.max(*v));
        let stack = SampleStack { directions: dirs.clone(), pixels: 1, values: pixels.into_iter().flatten().collect(), valid: vec![true; dirs.len()] };
        for (name, method) in methods() {
            let op = match method.operator(&dirs, &Target::Grid(GRID)) {
                Ok(op) => op,
                Err(e) => {
                    let e = e.to_string();
                    let says = ["needs at least", "regular lattice", "do not determine its terms"];
                    assert!(e.contains(&method.name()) && says.iter().any(|s| e.contains(s)), "{name}, {what}: unclear error `{e}`");
                    continue;
                }
            };
            // The global fits probe their gain on a coarser grid than this one: within 2×.
            let gain = operator::gain(op.as_ref());
            let r = grids(method.as_ref(), op.as_ref(), stack.clone()).remove(0);
            let worst = r.iter().flatten().fold(0f32, |m, v| if v.is_finite() { m.max(v.abs()) } else { f32::INFINITY });
            if gain > 2.0 * MAX_GAIN || f64::from(worst) > gain * f64::from(largest) * (1.0 + 1e-5) {
                failures.push(format!("{name}, {what}: gain {gain:.3e}, R reaches {worst} for samples up to {largest}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

proptest! {
    #![proptest_config(config(48))]

    /// Every basis on every power-of-two grid up to the rig's (so every level count from
    /// none to eight), at magnitudes from 1e-30 to 1e30: synthesis inverts analysis, and
    /// the transposed synthesis that relighting projects with is its adjoint.
    #[test]
    fn every_basis_at_every_level_count_inverts_and_projects_exactly_at_any_magnitude(
        log_rows in 0u32..=6,
        log_cols in 0u32..=8,
        b in 0usize..3,
        magnitude in -30i32..=30,
        seed in any::<u64>(),
    ) {
        let g = LatLong { rows: 1 << log_rows, cols: 1 << log_cols };
        let kernel = Kernel::ALL[b];
        let scale = 10f32.powi(magnitude);
        let noise = |i: usize, k: u64| (((i as u64 ^ seed).wrapping_mul(6364136223846793005).wrapping_add(k)) >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
        let x: Vec<f32> = (0..g.len()).map(|i| noise(i, 1) * scale).collect();
        let mut c = x.clone();
        grid::forward_2d(kernel, &g, &mut c);
        prop_assert!(c.iter().all(|v| v.is_finite()), "{:?} on {}×{}: analysis not finite", kernel, g.rows, g.cols);
        let mut back = c.clone();
        grid::inverse_2d(kernel, &g, &mut back);
        let err = x.iter().zip(&back).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>().sqrt();
        let norm = x.iter().map(|a| f64::from(*a).powi(2)).sum::<f64>().sqrt();
        prop_assert!(err <= 1e-5 * norm, "{:?} on {}×{} at 1e{}: round trip off by {:e} of {:e}", kernel, g.rows, g.cols, magnitude, err, norm);
        // ⟨Sᵀ l, c⟩ = ⟨l, S c⟩ for a lighting l.
        let l: Vec<f32> = (0..g.len()).map(|i| noise(i, 2)).collect();
        let mut projected = l.clone();
        grid::synthesis_transposed_2d(kernel, &g, &mut projected);
        let lhs: f64 = projected.iter().zip(&c).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
        let rhs: f64 = l.iter().zip(&back).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
        let size = l.iter().zip(&back).map(|(a, b)| (f64::from(*a) * f64::from(*b)).abs()).sum::<f64>();
        prop_assert!((lhs - rhs).abs() <= 1e-5 * size.max(f64::MIN_POSITIVE), "{:?} on {}×{}: {} vs {}", kernel, g.rows, g.cols, lhs, rhs);
        let norms = grid::synthesis_norms(kernel, &g);
        prop_assert!(norms.iter().all(|n| n.is_finite() && *n > 0.0), "{:?} on {}×{}: a synthesis norm is {:?}", kernel, g.rows, g.cols, norms.iter().find(|n| !(n.is_finite() && **n > 0.0)));
    }
}

/// R of a smooth pixel on the grid, every coefficient kept in f32 (so relighting is the
/// grid's inner product), and the field of it.
fn exact_field(kernel: Kernel) -> ([Vec<f32>; 3], Field) {
    let r: [Vec<f32>; 3] =
        std::array::from_fn(|c| (0..GRID.len()).map(|i| pixel([0.6, 0.3, 0.4, 0.5], GRID.direction(i / GRID.cols, i % GRID.cols))[c]).collect());
    let field = field_of(std::slice::from_ref(&r), kernel, Rule::Coeffs(GRID.len()), Precision::F32);
    (r, field)
}

/// ∫ R L dω on the grid, per channel.
fn inner(r: &[Vec<f32>; 3], l: &[Vec<f64>; 3]) -> [f64; 3] {
    std::array::from_fn(|c| (0..GRID.len()).map(|i| f64::from(r[c][i]) * l[c][i] * GRID.solid_angle(i / GRID.cols)).sum())
}

fn env(data: Vec<[f32; 3]>, width: usize, height: usize) -> Lighting {
    Lighting::Env { map: std::sync::Arc::new(EnvMap { width, height, data }), rotation_deg: 0.0 }
}

#[test]
fn a_delta_light_a_hot_texel_and_a_map_of_1e30_relight_as_the_grids_inner_product() {
    let (w, h) = (64, 32);
    let mut hot = vec![[0f32; 3]; w * h];
    hot[5 * w + 17] = [1e4, 2e4, 3e4];
    let lightings = [
        ("a delta light", Lighting::Directional { theta_deg: 41.0, phi_deg: 300.0 }),
        ("a delta light at the zenith", Lighting::Directional { theta_deg: 0.0, phi_deg: 0.0 }),
        ("a delta light on the horizon", Lighting::Directional { theta_deg: 90.0, phi_deg: 45.0 }),
        ("one hot texel", env(hot, w, h)),
        ("a map of 1e30", env(vec![[1e30, 2e30, 5e29]; w * h], w, h)),
    ];
    for kernel in Kernel::ALL {
        let (r, field) = exact_field(kernel);
        for (what, lighting) in &lightings {
            let l = lighting.on_grid(&GRID);
            let want = inner(&r, &l);
            let got = relight(&field, &project(kernel, &GRID, &l))[0];
            for c in 0..3 {
                let g = f64::from(got[c]);
                assert!(
                    g.is_finite() && (g - want[c]).abs() <= 1e-4 * want[c].abs(),
                    "{kernel:?}, {what}: channel {c} relit to {g}, the grid gives {}",
                    want[c]
                );
            }
        }
    }
}

#[test]
fn a_sliver_of_no_width_narrower_than_1e_minus_20_degrees_or_wider_than_the_ring_is_refused_with_the_forms() {
    for spec in
        ["sliver:30:0", "sliver:30:-5", "sliver:30:9e-21", "sliver-anim:16:0", "sliver:30:nan", "sliver:30:inf", "sliver:30:360.5", "sliver-anim:16:400"]
    {
        let e = spec.parse::<LightSpec>().err().unwrap_or_else(|| panic!("{spec} was accepted")).to_string();
        assert!(e.contains(spec) && e.contains("sliver:AZIMUTH:WIDTH"), "{spec}: {e}");
    }
    assert!("sliver:30:360".parse::<LightSpec>().is_ok(), "the whole ring is a sliver");
    assert!("sliver:30:1e-20".parse::<LightSpec>().is_ok(), "the narrowest sliver");
}

/// A sliver narrower than its centre's rounding (1e-15° at 30°) relit to a black frame:
/// its edges were its centre, and it lit no cell.
#[test]
fn a_sliver_down_to_1e_minus_20_degrees_relights_in_proportion_to_its_width() {
    let relit_per_degree = |field: &Field, kernel: Kernel, spec: &str, width_deg: f64| -> [f64; 3] {
        let l = spec.parse::<LightSpec>().unwrap().frames(&GRID).unwrap().remove(0);
        relight(field, &project(kernel, &GRID, &l))[0].map(|v| f64::from(v) / width_deg)
    };
    // On a column's edge too, where the sliver is split between two columns.
    let edge = 21.0 * 360.0 / GRID.cols as f64;
    for kernel in Kernel::ALL {
        let (_, field) = exact_field(kernel);
        for azimuth in [30.0, edge] {
            let want = relit_per_degree(&field, kernel, &format!("sliver:{azimuth}:1e-3"), 1e-3);
            for width_deg in [1e-15, 1e-20] {
                let got = relit_per_degree(&field, kernel, &format!("sliver:{azimuth}:{width_deg}"), width_deg);
                for c in 0..3 {
                    assert!(
                        (got[c] - want[c]).abs() <= 1e-4 * want[c].abs(),
                        "{kernel:?}, a sliver of {width_deg}° at {azimuth}°: channel {c} relit to {} per degree, 1e-3° to {}",
                        got[c],
                        want[c]
                    );
                }
            }
        }
    }
}

/// A sensor like the simulated camera's: 12 bits, black at 256, a 10-DN noise floor.
fn sensor() -> reflectrig::capture::hdr::Sensor {
    reflectrig::capture::hdr::Sensor {
        black_level: 256.0,
        saturation_level: 4095.0,
        noise_floor_dn: 10.0,
        gain: 1e4,
        develop: reflectrig::capture::develop::Develop::default(),
    }
}

/// An RGB bracket of one 4-pixel frame per exposure: values `dn(exposure index, value)`.
fn bracket(exposures: &[f64], dn: impl Fn(usize, usize) -> u16) -> Vec<reflectrig::devices::camera::Frame> {
    exposures.iter().enumerate().map(|(j, &t)| reflectrig::devices::camera::Frame::rgb(4, 1, t, (0..12).map(|k| dn(j, k)).collect())).collect()
}

proptest! {
    #![proptest_config(config(64))]

    /// The HDR merge: samples are radiance per unit irradiance, so scaling the light's
    /// irradiance over 1e-20 … 1e20 scales them inversely to f32's rounding; exposures
    /// from 1 µs to 1000 s, values clipped in every exposure or under the noise floor in
    /// every one, and signals below black all give finite samples.
    #[test]
    fn the_hdr_merge_gives_finite_samples_inverse_to_the_irradiance(
        log_irradiance in -20.0f64..=20.0,
        log_shortest in -6.0f64..=1.0,
        stops in 1usize..=7,
        values in prop::collection::vec(0u16..=4095, 12),
    ) {
        let shortest = 10f64.powf(log_shortest);
        let exposures: Vec<f64> = (0..stops).map(|j| shortest * 4f64.powi(j as i32)).collect();
        // Value k in exposure j: its level times 4^j, clipped as a sensor clips it;
        // value 0 is clipped in every exposure, value 1 dark in every one, value 2 below black.
        let dn = |j: usize, k: usize| match k {
            0 => 4095,
            1 => 260,
            2 => 200,
            _ => (f64::from(values[k]) * 4f64.powi(j as i32)).min(4095.0) as u16,
        };
        let frames = bracket(&exposures, dn);
        let irradiance = 10f64.powf(log_irradiance);
        let unit = reflectrig::capture::hdr::merge(&frames, &sensor(), [1.0; 3]).unwrap();
        let lit = reflectrig::capture::hdr::merge(&frames, &sensor(), [irradiance; 3]).unwrap();
        prop_assert_eq!(&unit.clipped, &lit.clipped);
        prop_assert!(unit.clipped[0] == 0b001, "the value clipped in every exposure is flagged: {:?}", unit.clipped);
        for (k, (a, b)) in unit.rgb.iter().zip(&lit.rgb).enumerate() {
            prop_assert!(a.is_finite() && b.is_finite(), "value {}: {} and {}", k, a, b);
            let want = f64::from(*a) / irradiance;
            prop_assert!((f64::from(*b) - want).abs() <= 1e-6 * want.abs(), "value {} at irradiance {:e}: {} for {}", k, irradiance, b, want);
        }
    }
}

/// The gains the README quotes, printed; on the rig's own directions no method but
/// unregularised SH25 amplifies a sample more than 10 times.
#[test]
fn every_methods_gain_on_the_rigs_directions_is_small_and_a_cap_is_refused_by_the_global_fits() {
    let rig = DirectionSet::nominal(32, 40).directions().to_vec();
    let cap = pathological_directions().swap_remove(1).1;
    for (what, dirs) in [("the rig's 1280", rig), ("the 320 subset", directions().to_vec()), ("one 5° cap", cap)] {
        for (name, method) in methods() {
            match method.operator(&dirs, &Target::Grid(GRID)) {
                Ok(op) => {
                    let gain = operator::gain(op.as_ref());
                    println!("{what:>16} {name:>10}  gain {gain:.3e}");
                    if what != "one 5° cap" && name != "sh25:0" {
                        assert!(gain <= 10.0, "{name} on {what}: gain {gain}");
                    }
                }
                Err(e) => {
                    println!("{what:>16} {name:>10}  {e}");
                    let global = ["ptm", "hsh9", "sh25:0"].contains(&name.as_str());
                    assert!(what == "one 5° cap" && (global || name.starts_with("wavelet")), "{name} on {what}: {e}");
                }
            }
        }
    }
}
#[test]
fn a_pixel_whose_valid_samples_leave_a_global_fit_undetermined_is_filled_from_them() {
    // The 320 subset and a tight cluster of 40 more; the pixel is valid only in the cluster.
    let cap = pathological_directions().swap_remove(1).1;
    let dirs: Vec<[f64; 3]> = directions().iter().chain(&cap).copied().collect();
    let values: Vec<f32> = dirs.iter().flat_map(|&d| pixel([0.2, 0.6, 0.5, 0.5], d)).collect();
    let largest = values.iter().fold(0f32, |m, v| m.max(*v));
    let valid: Vec<bool> = (0..dirs.len()).map(|s| s >= directions().len()).collect();
    let stack = SampleStack { directions: dirs.clone(), pixels: 1, values, valid };
    for name in ["ptm", "hsh9"] {
        let method = name.parse::<Method>().unwrap().reconstruction(&CameraFrame::IDENTITY);
        let e = method.operator(&cap, &Target::Grid(GRID)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("do not determine its terms"), "{name} on the cluster alone: `{e}`");
        let op = method.operator(&dirs, &Target::Grid(GRID)).unwrap();
        let (tiles, fallbacks) =
            reflectrig::recon::tile::apply_tiles(method.as_ref(), op.as_ref(), &stack, &Target::Grid(GRID), |_, out| out.to_vec()).unwrap();
        assert_eq!(fallbacks, 1);
        let worst = tiles[0].iter().fold(0f32, |m, v| if v.is_finite() { m.max(v.abs()) } else { f32::INFINITY });
        assert!(worst <= 50.0 * largest, "{name}: R reaches {worst} for samples up to {largest}");
    }
}
