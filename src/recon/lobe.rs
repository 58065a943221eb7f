//! Parametric specular lobes (issue 18): where a pixel's samples show a highlight that the
//! rig's spacing (4.5° to 5.6°) cannot resolve, an analytic lobe with its own centre,
//! width and RGB amplitude, fitted to the samples around the peak, so that relighting
//! moves the highlight continuously with the light instead of from sample to sample. The
//! lobe is subtracted from the samples before the smooth rest is reconstructed
//! (`process --lobes`), and added back analytically when relighting ([`relit`]).
//!
//! The shape is GGX's distribution of microfacet normals, normalised to 1 at the lobe's
//! centre c (the light direction of the highlight's peak): seen from the camera's
//! direction v, a light from ω reflects off the facets of normal h = (ω + v)/|ω + v|, and
//! with θh the angle between h and the lobe's axis a = (c + v)/|c + v|,
//! s(ω) = (α² / (sin²θh + α² cos²θh))². This is the microfacet highlight itself, stretched
//! as it is toward grazing views; what multiplies it in a microfacet BRDF (Fresnel,
//! masking, and the cosine, which cancels against the BRDF's 1/cos θi) varies slowly across
//! a narrow lobe and stays in the smooth part.
//!
//! The fit is separable least squares (variable projection): for a centre and width, the
//! RGB amplitude and a quadratic background over the cap around the peak are linear and
//! solved exactly (the background's SVD once per peak, each trial lobe projected off it);
//! the centre's two tangent offsets and the width are found by Levenberg–Marquardt, each
//! step's damped system solved from one SVD of the scaled Jacobian (never the normal
//! equations). A lobe is kept only when it is a lobe: it explains most of what the
//! background alone leaves, it is narrow ([`ALPHA_MAX`]; a wider highlight is resolved
//! by the samples and left to the wavelets), it sits by the brightest sample, it leaves
//! nothing of its own size behind (a second highlight inside the cap), and no sample in
//! shadow lies where it would be bright (a shadow's edge through the highlight). Otherwise
//! the pixel stays as it was and the reason is counted ([`Outcome`]).

use nalgebra::{DMatrix, DVector};

use super::tile::SampleStack;
use reflectrig_core::sphere::{angle_between, dot, unit, LatLong};

/// The narrowest and widest lobe fitted. Wider than about 0.15, a lobe's half width at
/// half height (about 16° in light directions) spans several sample spacings, so the
/// samples resolve it and the wavelets keep it. Narrower than 0.01 (0.7°), the samples
/// 4.5° to 5.6° apart cannot tell its width from its height: on `sim.toml`'s capture, fits
/// allowed down to 0.004 put lobes there 10 to 30 times too bright. A fit that ends at
/// this bound (within 5 %) is refused: its width is whatever the bound says, not what the samples say
/// (on `sim.toml`'s capture, such lobes sat on one noisy sample of a pixel in shadow).
pub const ALPHA_MIN: f64 = 0.01;
/// The most a lobe's height may exceed the brightest sample of its cap: a taller one is
/// extrapolated between samples further than they determine. Measured on `sim.toml`'s
/// capture (specular pixels, 8 frames of the sliver, against the ground truth): L2 10.8 %
/// at 4, 9.5 % at 10 and 12, 5.0 % at 20, 12.6 % at 30 and 16.9 % at 50, against 17.6 % without
/// lobes. The few brightest highlights decide it, so the figure is sensitive to this.
pub const PEAK_OVER_SAMPLE: f64 = 20.0;
pub const ALPHA_MAX: f64 = 0.15;
/// The most lobes a pixel gets (a double highlight).
pub const MAX_LOBES: usize = 2;
/// A sample of the cap at most this share of the brightest one is in shadow (the
/// simulator's shadowed samples read 0 within noise, 1e-6 of a highlight).
pub const DARK: f64 = 1e-3;
/// A lobe that would be brighter than this share of the brightest sample at a sample in
/// shadow is cut by the shadow's edge ([`Outcome::CutByShadow`]). On `sim.toml`'s
/// capture, the pixels a lobe made worst had such a sample 4.5° to 7° from the centre,
/// where the lobe gave 3.6 % to 6.4 % of the brightest sample and the truth 0.
pub const SHADOW_EDGE: f64 = 0.01;

/// The detection rule: when a pixel's peak is fitted, and when the fit is kept.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rule {
    /// Radius of the cap of samples around the peak that the fit sees, in degrees.
    pub cap_deg: f64,
    /// The peak must be at least this many times the cap's median to be tried.
    pub contrast: f64,
    /// The lobe must leave at most this fraction of the squared residual that the
    /// quadratic background alone leaves.
    pub explained: f64,
    /// The fitted centre must be within this many degrees of the brightest sample.
    pub offset_deg: f64,
    /// After the fit, no sample of the cap may be off by more than this fraction of the
    /// lobe's height (else a second highlight shares the cap).
    pub crowded: f64,
}

impl Rule {
    /// The rule `process --lobes` uses.
    pub const DEFAULT: Rule = Rule { cap_deg: 20.0, contrast: 3.0, explained: 0.2, offset_deg: 6.0, crowded: 0.3 };
}

/// What a field with lobes records of them: the camera's direction they are seen from
/// (unit, object frame) and the rule that detected them.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Model {
    pub view: [f64; 3],
    pub rule: Rule,
}

impl Model {
    /// Whether a field may hold it: a unit view above the horizon.
    pub fn is_valid(&self) -> bool {
        (dot(self.view, self.view) - 1.0).abs() < 1e-6 && self.view[2] > 0.0
    }
}

/// A fitted lobe: `rgb` × s(ω) (see the module's comment), in the samples' units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lobe {
    /// The light direction of the peak: unit vector, object frame.
    pub centre: [f64; 3],
    /// The camera's direction (unit, object frame): the field's, the same for every lobe.
    pub view: [f64; 3],
    pub alpha: f64,
    /// The lobe's value at its centre, per channel.
    pub rgb: [f64; 3],
}

/// s(ω) of a lobe of `centre` and `alpha` seen from `view` (1 at the centre).
pub fn shape(centre: [f64; 3], view: [f64; 3], alpha: f64, d: [f64; 3]) -> f64 {
    match (half(centre, view), half(d, view)) {
        (Some(axis), Some(h)) => shape_of_half(axis, alpha, h),
        _ => 0.0,
    }
}

/// The half vector (u + v)/|u + v| of a light direction `u` seen from `view`; `None`
/// opposite the view. A lobe's axis is its centre's.
pub fn half(u: [f64; 3], view: [f64; 3]) -> Option<[f64; 3]> {
    unit([u[0] + view[0], u[1] + view[1], u[2] + view[2]])
}

/// [`shape`] from the lobe's axis and a direction's half vector `h` ([`half`]): for
/// evaluating many lobes seen from one view at the same directions, each direction's
/// half vector computed once.
pub fn shape_of_half(axis: [f64; 3], alpha: f64, h: [f64; 3]) -> f64 {
    let x = dot(axis, h);
    if x <= 0.0 {
        return 0.0;
    }
    let cos2 = (x * x).min(1.0);
    let sin2 = 1.0 - cos2;
    let a2 = alpha * alpha;
    let q = a2 / (sin2 + a2 * cos2);
    q * q
}

impl Lobe {
    pub fn value(&self, d: [f64; 3]) -> [f64; 3] {
        let s = shape(self.centre, self.view, self.alpha, d);
        self.rgb.map(|a| a * s)
    }

    /// The centre's zenith and azimuth angles in degrees (object frame), as reports give
    /// them.
    pub fn centre_deg(&self) -> (f64, f64) {
        let (theta, phi) = reflectrig_core::sphere::theta_phi(self.centre);
        (theta.to_degrees(), phi.to_degrees())
    }

    /// Whether every parameter is finite and in range: what a field may store.
    pub fn is_valid(&self) -> bool {
        let unit_length = |v: [f64; 3]| (dot(v, v) - 1.0).abs() < 1e-3;
        let axis = unit([self.centre[0] + self.view[0], self.centre[1] + self.view[1], self.centre[2] + self.view[2]]);
        unit_length(self.centre)
            && unit_length(self.view)
            && axis.is_some()
            && (ALPHA_MIN * 0.999..=ALPHA_MAX * 1.001).contains(&self.alpha)
            && self.rgb.iter().all(|v| v.is_finite() && *v >= 0.0)
    }
}

/// How a pixel's fit ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Outcome {
    /// No peak stands out of its cap (diffuse, shadowed, or too few samples): no lobe.
    Smooth,
    /// One or two lobes kept.
    Lobes(usize),
    /// A peak was tried and refused: the fit did not converge or was not a lobe (too
    /// wide, too narrow for the samples to tell its width, too little explained, taller
    /// than the samples allow, negative, centred below the horizon); the pixel
    /// stays as it was.
    NotALobe,
    /// The fitted centre left the brightest sample (pulled between two highlights, or
    /// onto something that is not one): the pixel stays as it was.
    OffPeak,
    /// A second highlight shares the cap, so one lobe cannot hold it: the pixel stays as
    /// it was.
    Crowded,
    /// A shadow's edge crosses the highlight: a sample in shadow where the lobe would be
    /// bright. The lobe cannot follow the edge, and fitted to the lit side alone it is
    /// taller and wider than the highlight; the pixel stays as it was.
    CutByShadow,
}

impl Outcome {
    /// Its name in reports.
    pub fn name(self) -> String {
        match self {
            Outcome::Smooth => "smooth".into(),
            Outcome::Lobes(1) => "1 lobe".into(),
            Outcome::Lobes(n) => format!("{n} lobes"),
            Outcome::NotALobe => "not a lobe".into(),
            Outcome::OffPeak => "off peak".into(),
            Outcome::Crowded => "crowded".into(),
            Outcome::CutByShadow => "cut by shadow".into(),
        }
    }
}

/// How many pixels had each outcome, by name, and how many lobes they kept: what
/// `process --lobes` and `study lobes` report.
#[derive(Debug, Default)]
pub struct Tally {
    outcomes: std::sync::Mutex<std::collections::BTreeMap<String, usize>>,
    lobes: std::sync::atomic::AtomicUsize,
}

impl Tally {
    pub fn count(&self, fits: &[Fit]) {
        let mut outcomes = self.outcomes.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        for f in fits {
            *outcomes.entry(f.outcome.name()).or_default() += 1;
        }
        self.lobes.fetch_add(fits.iter().map(|f| f.lobes.len()).sum(), std::sync::atomic::Ordering::Relaxed);
    }

    /// Pixels per outcome, by name, and the lobes kept.
    pub fn shares(&self) -> (Vec<(String, usize)>, usize) {
        let outcomes = self.outcomes.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        (outcomes.iter().map(|(k, v)| (k.clone(), *v)).collect(), self.lobes.load(std::sync::atomic::Ordering::Relaxed))
    }
}

/// A pixel's lobes and how the fit ended. A pixel whose second peak is refused keeps
/// its first lobe; its outcome is still `Lobes(1)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub lobes: Vec<Lobe>,
    pub outcome: Outcome,
}

/// An orthonormal tangent frame at unit `p`.
fn tangent_frame(p: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let helper = if p[2].abs() < 0.9 { [0.0, 0.0, 1.0] } else { [1.0, 0.0, 0.0] };
    let cross = |a: [f64; 3], b: [f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let e1 = unit(cross(p, helper)).unwrap_or([1.0, 0.0, 0.0]);
    (e1, cross(p, e1))
}

/// The samples one peak's fit sees: directions, tangent coordinates about the peak and
/// RGB, scaled by the pixel's scale.
struct Cap {
    directions: Vec<[f64; 3]>,
    basis: DMatrix<f64>,
    values: DMatrix<f64>,
    /// An orthonormal basis of `basis`'s columns (its SVD's left singular vectors), and
    /// what of `values` it leaves: with them, the least squares of the background and a
    /// lobe is the lobe's column projected off the background (see [`residuals`]).
    orthonormal: DMatrix<f64>,
    background: DMatrix<f64>,
    /// Each direction's half vector with the view.
    halves: Vec<Option<[f64; 3]>>,
    peak: [f64; 3],
    view: [f64; 3],
    frame: ([f64; 3], [f64; 3]),
}

/// Singular values at or below this are taken as zero in the caps' least squares.
const RANK_EPS: f64 = 1e-12;

impl Cap {
    /// The cap of samples `directions` with their `values` (rows × 3) over the background
    /// `basis`; `None` if its SVD fails.
    fn new(directions: Vec<[f64; 3]>, basis: DMatrix<f64>, values: DMatrix<f64>, peak: [f64; 3], view: [f64; 3], frame: ([f64; 3], [f64; 3])) -> Option<Cap> {
        let svd = basis.clone().svd(true, false);
        let u = svd.u.as_ref()?;
        let kept: Vec<usize> = (0..svd.singular_values.len()).filter(|&k| svd.singular_values[k] > RANK_EPS).collect();
        let orthonormal = DMatrix::from_fn(basis.nrows(), kept.len(), |i, k| u[(i, kept[k])]);
        let background = &values - &orthonormal * (orthonormal.transpose() * &values);
        let halves = directions.iter().map(|&d| half(d, view)).collect();
        Some(Cap { directions, basis, values, orthonormal, background, halves, peak, view, frame })
    }
}

/// The lobe's nonlinear parameters: the centre's tangent offsets from the peak, and the
/// width through a logistic so that it stays inside [ALPHA_MIN, ALPHA_MAX].
fn lobe_of(cap: &Cap, p: &[f64; 3]) -> ([f64; 3], f64) {
    let (e1, e2) = cap.frame;
    let c = std::array::from_fn(|k| cap.peak[k] + p[0] * e1[k] + p[1] * e2[k]);
    let alpha = ALPHA_MIN + (ALPHA_MAX - ALPHA_MIN) / (1.0 + (-p[2]).exp());
    (unit(c).unwrap_or(cap.peak), alpha)
}

/// Least squares of `values` (rows × 3) on `basis`'s columns, by SVD; the coefficients and
/// the residual matrix. `None` if the SVD fails.
fn solve(basis: &DMatrix<f64>, values: &DMatrix<f64>) -> Option<(DMatrix<f64>, DMatrix<f64>)> {
    let x = basis.clone().svd(true, true).solve(values, RANK_EPS).ok()?;
    let r = values - basis * &x;
    Some((x, r))
}

/// The background's columns and the lobe's, for a centre and width.
fn with_lobe(cap: &Cap, centre: [f64; 3], alpha: f64) -> DMatrix<f64> {
    let m = cap.directions.len();
    let mut b = cap.basis.clone().insert_column(cap.basis.ncols(), 0.0);
    for (j, &d) in cap.directions.iter().enumerate().take(m) {
        b[(j, cap.basis.ncols())] = shape(centre, cap.view, alpha, d);
    }
    b
}

/// The residuals (all channels) of the best background and lobe at parameters `p`: the
/// lobe's column with the background projected off (twice, which keeps it orthogonal to
/// working precision), and what of the values that background leaves with the lobe's
/// share taken off. The same least squares as an SVD of the background and lobe together,
/// without a factorisation per evaluation.
fn residuals(cap: &Cap, p: &[f64; 3]) -> Option<DVector<f64>> {
    let (c, a) = lobe_of(cap, p);
    let axis = half(c, cap.view);
    let mut column = DVector::from_iterator(
        cap.halves.len(),
        cap.halves.iter().map(|&h| match (axis, h) {
            (Some(axis), Some(h)) => shape_of_half(axis, a, h),
            _ => 0.0,
        }),
    );
    for _ in 0..2 {
        column -= &cap.orthonormal * (cap.orthonormal.transpose() * &column);
    }
    let norm2 = column.norm_squared();
    let m = cap.directions.len();
    let mut r = DVector::from_iterator(m * 3, cap.background.iter().copied());
    if norm2.sqrt() > RANK_EPS {
        for ch in 0..3 {
            let rest = cap.background.column(ch);
            let height = column.dot(&rest) / norm2;
            for i in 0..m {
                r[ch * m + i] -= height * column[i];
            }
        }
    }
    r.iter().all(|v| v.is_finite()).then_some(r)
}

/// Levenberg–Marquardt from `p`: the parameters and their squared residual.
fn minimise(cap: &Cap, mut p: [f64; 3]) -> Option<([f64; 3], f64)> {
    let mut r = residuals(cap, &p)?;
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3f64;
    for _ in 0..40 {
        let h = 1e-6;
        let mut jac = DMatrix::<f64>::zeros(r.len(), 3);
        for k in 0..3 {
            let mut q = p;
            q[k] += h;
            let rq = residuals(cap, &q)?;
            for i in 0..r.len() {
                jac[(i, k)] = (rq[i] - r[i]) / h;
            }
        }
        // Marquardt's scaling D (the columns' norms): in δ̃ = D δ, each step minimises
        // |J D⁻¹ δ̃ + r|² + λ |δ̃|², that is [J D⁻¹; √λ I] δ̃ = [−r; 0], solved for every λ
        // from one SVD of J D⁻¹ = U Σ Vᵀ: δ̃ = V diag(σ / (σ² + λ)) Uᵀ (−r).
        let scale: Vec<f64> = (0..3).map(|k| jac.column(k).norm().max(1e-12)).collect();
        for (k, &norm) in scale.iter().enumerate() {
            jac.column_mut(k).unscale_mut(norm);
        }
        let svd = jac.svd(true, true);
        let (Some(u), Some(v_t)) = (&svd.u, &svd.v_t) else { return None };
        let projected = u.transpose() * &r;
        let mut improved = false;
        for _ in 0..8 {
            let mut scaled = DVector::<f64>::zeros(3);
            for (i, &sigma) in svd.singular_values.iter().enumerate() {
                let denominator = sigma * sigma + lambda;
                if denominator > 0.0 {
                    scaled -= v_t.row(i).transpose() * (sigma / denominator * projected[i]);
                }
            }
            let step = [scaled[0] / scale[0], scaled[1] / scale[1], scaled[2] / scale[2]];
            let step_norm = (step[0] * step[0] + step[1] * step[1] + step[2] * step[2]).sqrt();
            let q = [p[0] + step[0], p[1] + step[1], p[2] + step[2]];
            if let Some(rq) = residuals(cap, &q) {
                let c = rq.norm_squared();
                if c.is_finite() && c < cost {
                    let small = step_norm < 1e-9 || cost - c < 1e-12 * cost;
                    (p, r, cost) = (q, rq, c);
                    lambda = (lambda / 3.0).max(1e-12);
                    improved = true;
                    if small {
                        return Some((p, cost));
                    }
                    break;
                }
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    cost.is_finite().then_some((p, cost))
}

/// Luminance (the channels' mean) of an RGB sample.
fn luminance(v: [f64; 3]) -> f64 {
    (v[0] + v[1] + v[2]) / 3.0
}

/// Fits one peak of `work` (the pixel's samples, scaled, with earlier lobes taken off):
/// a lobe, or why not; `None` when no peak stands out.
fn fit_peak(directions: &[[f64; 3]], work: &[Option<[f64; 3]>], view: [f64; 3], rule: &Rule) -> Option<Result<Lobe, Outcome>> {
    let (j, top) = work.iter().enumerate().filter_map(|(j, v)| v.map(|v| (j, luminance(v)))).max_by(|a, b| a.1.total_cmp(&b.1))?;
    if top.is_nan() || top <= 0.0 {
        return None;
    }
    let peak = directions[j];
    // Within the cap's radius of the peak: cos of the angle at least cos of the radius.
    let cos_radius = rule.cap_deg.to_radians().cos();
    let inside: Vec<usize> = (0..directions.len()).filter(|&k| work[k].is_some() && dot(directions[k], peak) >= cos_radius).collect();
    // A quadratic background and a lobe: seven unknowns per channel, with room to spare.
    if inside.len() < 15 {
        return None;
    }
    let mut lum: Vec<f64> = inside.iter().filter_map(|&k| work[k].map(luminance)).collect();
    let middle = lum.len() / 2;
    let median = *lum.select_nth_unstable_by(middle, f64::total_cmp).1;
    if top < rule.contrast * median.max(0.0) {
        return None;
    }
    let frame = tangent_frame(peak);
    let coords = |d: [f64; 3]| (dot(d, frame.0), dot(d, frame.1));
    let m = inside.len();
    let basis = DMatrix::from_fn(m, 6, |i, c| {
        let (u, v) = coords(directions[inside[i]]);
        [1.0, u, v, u * u, u * v, v * v][c]
    });
    let values = DMatrix::from_fn(m, 3, |i, c| work[inside[i]].map_or(0.0, |v| v[c]));
    let Some(cap) = Cap::new(inside.iter().map(|&k| directions[k]).collect(), basis, values, peak, view, frame) else { return Some(Err(Outcome::NotALobe)) };
    let alone = cap.background.norm_squared();
    // Starts: sharp and moderate, centred on the peak (logit of the width's place).
    let logit = |a: f64| {
        let t = (a - ALPHA_MIN) / (ALPHA_MAX - ALPHA_MIN);
        (t / (1.0 - t)).ln()
    };
    let best = [0.02, 0.06].iter().filter_map(|&a| minimise(&cap, [0.0, 0.0, logit(a)])).min_by(|a, b| a.1.total_cmp(&b.1));
    let Some((p, cost)) = best else { return Some(Err(Outcome::NotALobe)) };
    let (centre, alpha) = lobe_of(&cap, &p);
    let Some((x, r)) = solve(&with_lobe(&cap, centre, alpha), &cap.values) else { return Some(Err(Outcome::NotALobe)) };
    let rgb: [f64; 3] = std::array::from_fn(|c| x[(6, c)]);
    let tall = luminance(rgb) > PEAK_OVER_SAMPLE * top;
    // Written so that a NaN anywhere refuses the lobe.
    let explained = cost <= rule.explained * alone;
    let positive = rgb.iter().all(|v| v.is_finite() && *v >= 0.0) && luminance(rgb) > 0.0;
    // At either bound of the width, the bound and not the samples set it. No light comes
    // from below the horizon: a centre there is extrapolated from the tail.
    let inside_bounds = (1.05 * ALPHA_MIN..=0.95 * ALPHA_MAX).contains(&alpha);
    if !explained || !inside_bounds || tall || !positive || centre[2] <= 0.0 {
        return Some(Err(Outcome::NotALobe));
    }
    if angle_between(centre, peak) > rule.offset_deg.to_radians() {
        return Some(Err(Outcome::OffPeak));
    }
    let worst = (0..m).map(|i| luminance([r[(i, 0)], r[(i, 1)], r[(i, 2)]]).abs()).fold(0.0, f64::max);
    if worst > rule.crowded * luminance(rgb) {
        return Some(Err(Outcome::Crowded));
    }
    let in_shadow = |i: usize| luminance([cap.values[(i, 0)], cap.values[(i, 1)], cap.values[(i, 2)]]) <= DARK * top;
    if (0..m).any(|i| in_shadow(i) && luminance(rgb) * shape(centre, view, alpha, cap.directions[i]) > SHADOW_EDGE * top) {
        return Some(Err(Outcome::CutByShadow));
    }
    Some(Ok(Lobe { centre, view, alpha, rgb }))
}

/// Fits a pixel's lobes to its samples: `directions` (unit, object frame) and `samples`
/// (RGB; `None` for one that is not valid), seen from `view` (the camera's direction,
/// unit, object frame). Scale-free: the samples are fitted divided by their largest
/// luminance and the amplitudes multiplied back.
pub fn fit(directions: &[[f64; 3]], samples: &[Option<[f32; 3]>], view: [f64; 3], rule: &Rule) -> Fit {
    let scale = samples.iter().flatten().map(|v| luminance(v.map(f64::from))).filter(|v| v.is_finite()).fold(0.0, f64::max);
    let smooth = Fit { lobes: Vec::new(), outcome: Outcome::Smooth };
    if !(scale > 0.0 && scale.is_finite()) {
        return smooth;
    }
    let mut work: Vec<Option<[f64; 3]>> =
        samples.iter().map(|v| v.map(|v| v.map(|c| f64::from(c) / scale)).filter(|v| v.iter().all(|c| c.is_finite()))).collect();
    let mut lobes = Vec::new();
    let mut outcome = Outcome::Smooth;
    while lobes.len() < MAX_LOBES {
        match fit_peak(directions, &work, view, rule) {
            None => break,
            Some(Ok(lobe)) => {
                for (w, &d) in work.iter_mut().zip(directions) {
                    if let Some(w) = w {
                        let v = lobe.value(d);
                        *w = std::array::from_fn(|c| w[c] - v[c]);
                    }
                }
                lobes.push(lobe);
                outcome = Outcome::Lobes(lobes.len());
            }
            Some(Err(why)) => {
                if lobes.is_empty() {
                    outcome = why;
                }
                break;
            }
        }
    }
    let lobes: Vec<Lobe> = lobes.into_iter().map(|l| Lobe { rgb: l.rgb.map(|a| a * scale), ..l }).filter(Lobe::is_valid).collect();
    if lobes.is_empty() && matches!(outcome, Outcome::Lobes(_)) {
        return Fit { lobes, outcome: Outcome::NotALobe };
    }
    Fit { lobes, outcome }
}

/// The pixels `range` of `stack`, each with its lobes fitted ([`fit`]) and taken off its
/// samples: each pixel's fit, and a stack of those pixels without their lobes (what the
/// smooth part is reconstructed from). One thread: `process` runs blocks in parallel, and
/// times each block's fit; [`take_off_all`] fits a whole stack in parallel.
pub fn take_off(stack: &SampleStack, range: std::ops::Range<usize>, directions: &[[f64; 3]], view: [f64; 3], rule: &Rule) -> (Vec<Fit>, SampleStack) {
    let rest = stack.gather(&range.collect::<Vec<_>>());
    let fits: Vec<Fit> = (0..rest.pixels).map(|k| fit(directions, &samples_of(&rest, k), view, rule)).collect();
    subtract(fits, rest, directions)
}

/// [`take_off`] of every pixel of `stack`, fitted in parallel.
pub fn take_off_all(stack: &SampleStack, directions: &[[f64; 3]], view: [f64; 3], rule: &Rule) -> (Vec<Fit>, SampleStack) {
    use rayon::prelude::*;
    let rest = stack.gather(&(0..stack.pixels).collect::<Vec<_>>());
    let fits: Vec<Fit> = (0..rest.pixels).into_par_iter().map(|k| fit(directions, &samples_of(&rest, k), view, rule)).collect();
    subtract(fits, rest, directions)
}

/// Pixel `k`'s samples, `None` where not valid.
fn samples_of(stack: &SampleStack, k: usize) -> Vec<Option<[f32; 3]>> {
    (0..stack.samples()).map(|s| stack.valid[s * stack.pixels + k].then(|| stack.rgb(s, k))).collect()
}

/// `rest` with each pixel's fitted lobes taken off its samples.
fn subtract(fits: Vec<Fit>, mut rest: SampleStack, directions: &[[f64; 3]]) -> (Vec<Fit>, SampleStack) {
    let p = rest.pixels;
    for (k, f) in fits.iter().enumerate() {
        for lobe in &f.lobes {
            for (s, &d) in directions.iter().enumerate() {
                let v = lobe.value(d);
                let i = (s * p + k) * 3;
                for (c, vc) in v.iter().enumerate() {
                    rest.values[i + c] = (f64::from(rest.values[i + c]) - vc) as f32;
                }
            }
        }
    }
    (fits, rest)
}

/// Each cell of `grid` as the lobes' energy on it needs it ([`energy_added`]): its
/// direction's half vector with `view` ([`half`]) and its solid angle.
pub fn grid_cells(grid: &LatLong, view: [f64; 3]) -> Vec<(Option<[f64; 3]>, f64)> {
    (0..grid.len()).map(|i| (half(grid.direction(i / grid.cols, i % grid.cols), view), grid.solid_angle(i / grid.cols))).collect()
}

/// The energy `lobes` add to a pixel's function on a grid, in the solid-angle-weighted L2
/// norm that a field's selection measures: Σ ω |smooth + lobes|² − Σ ω |smooth|² over the
/// cells ([`grid_cells`], seen from the lobes' view) and channels, `smooth(cell, channel)`
/// the rest of the function. A threshold rule counts it in its allowance
/// ([`crate::field::Compressor::compress_beyond`]).
pub fn energy_added(lobes: &[Lobe], smooth: impl Fn(usize, usize) -> f32, cells: &[(Option<[f64; 3]>, f64)]) -> f64 {
    if lobes.is_empty() {
        return 0.0;
    }
    let axes: Vec<Option<[f64; 3]>> = lobes.iter().map(|l| half(l.centre, l.view)).collect();
    let mut added = 0.0;
    for (i, &(h, omega)) in cells.iter().enumerate() {
        let Some(h) = h else { continue };
        let mut l = [0.0; 3];
        for (lobe, axis) in lobes.iter().zip(&axes) {
            let s = axis.map_or(0.0, |axis| shape_of_half(axis, lobe.alpha, h));
            for (c, lc) in l.iter_mut().enumerate() {
                *lc += lobe.rgb[c] * s;
            }
        }
        for (c, &lc) in l.iter().enumerate() {
            added += omega * lc * (2.0 * f64::from(smooth(i, c)) + lc);
        }
    }
    added
}

/// A lighting's weighted directions with their half vectors seen from one view, computed
/// once for every lobe seen from it (a field's lobes all are): each lobe then costs a dot
/// product per direction instead of two normalisations, with the same bits as [`relit`].
pub struct HalfVectors<'a> {
    view: [f64; 3],
    weighted: &'a [([f64; 3], [f64; 3])],
    halves: Vec<Option<[f64; 3]>>,
}

impl<'a> HalfVectors<'a> {
    pub fn new(view: [f64; 3], weighted: &'a [([f64; 3], [f64; 3])]) -> HalfVectors<'a> {
        HalfVectors { view, weighted, halves: weighted.iter().map(|&(d, _)| half(d, view)).collect() }
    }

    /// [`relit`] of one lobe, to the bit: the same terms in the same order (a lobe seen
    /// from another view takes [`relit`] itself).
    pub fn relit(&self, lobe: &Lobe) -> [f32; 3] {
        if lobe.view != self.view {
            return relit(std::slice::from_ref(lobe), self.weighted);
        }
        let axis = half(lobe.centre, lobe.view);
        let mut acc = [0f64; 3];
        for (&(_, w), h) in self.weighted.iter().zip(&self.halves) {
            let s = match (axis, h) {
                (Some(axis), Some(h)) => shape_of_half(axis, lobe.alpha, *h),
                _ => 0.0,
            };
            let v = lobe.rgb.map(|a| a * s);
            for c in 0..3 {
                acc[c] += v[c] * w[c];
            }
        }
        acc.map(|v| v as f32)
    }
}

/// The lobes' share of a relit pixel: Σ over the lighting's directions of the lobe's
/// value × the direction's radiance × solid angle ([`Lighting::weighted_directions`]:
/// exact for a directional light, the grid's lit cells otherwise, as the simulator's
/// ground truth integrates).
///
/// [`Lighting::weighted_directions`]: reflectrig_core::lighting::Lighting::weighted_directions
pub fn relit(lobes: &[Lobe], weighted: &[([f64; 3], [f64; 3])]) -> [f32; 3] {
    let mut acc = [0f64; 3];
    for lobe in lobes {
        for &(d, w) in weighted {
            let v = lobe.value(d);
            for c in 0..3 {
                acc[c] += v[c] * w[c];
            }
        }
    }
    acc.map(|v| v as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::geometry::DirectionSet;
    use reflectrig_core::sphere::direction_from_theta_phi;

    fn rig() -> Vec<[f64; 3]> {
        DirectionSet::nominal(32, 40).directions().to_vec()
    }

    /// A camera 35° off the zenith, as the simulated rig's: lobes away from it stretch.
    const VIEW: [f64; 3] = [0.573_576_436_351_046, 0.0, 0.819_152_044_288_992];

    fn lobe(centre: [f64; 3], alpha: f64, rgb: [f64; 3]) -> Lobe {
        Lobe { centre, view: VIEW, alpha, rgb }
    }

    fn fit_at(dirs: &[[f64; 3]], samples: &[Option<[f32; 3]>], rule: &Rule) -> Fit {
        fit(dirs, samples, VIEW, rule)
    }

    /// A splitmix-based normal deviate, for noise.
    fn normal(k: u64) -> f64 {
        let u = |s: u64| {
            let mut x = s.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(0x1234_5678);
            x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((x ^ (x >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        (-2.0 * u(2 * k).max(1e-300).ln()).sqrt() * (std::f64::consts::TAU * u(2 * k + 1)).cos()
    }

    /// Samples of a diffuse term (cosine) plus the given lobes, with relative noise σ.
    fn samples(dirs: &[[f64; 3]], lobes: &[Lobe], diffuse: f64, sigma: f64, seed: u64) -> Vec<Option<[f32; 3]>> {
        dirs.iter()
            .enumerate()
            .map(|(j, &d)| {
                let mut v = [diffuse * d[2].max(0.0) * 0.9, diffuse * d[2].max(0.0), diffuse * d[2].max(0.0) * 1.1];
                for l in lobes {
                    let s = l.value(d);
                    v = std::array::from_fn(|c| v[c] + s[c]);
                }
                Some(std::array::from_fn(|c| (v[c] * (1.0 + sigma * normal(seed * 100_000 + 3 * j as u64 + c as u64))) as f32))
            })
            .collect()
    }

    /// Centres placed between the rig's samples: half a spacing off the nearest.
    fn centres_between_samples(dirs: &[[f64; 3]]) -> Vec<[f64; 3]> {
        [(20.0f64, 7.0f64), (35.0, 50.3), (48.0, 131.0), (27.0, 222.2), (55.0, 300.1)]
            .iter()
            .map(|&(t, p)| direction_from_theta_phi(t.to_radians(), p.to_radians()))
            .inspect(|c| {
                let nearest = dirs.iter().map(|&d| angle_between(d, *c).to_degrees()).fold(f64::INFINITY, f64::min);
                assert!(nearest > 0.5, "centre {c:?} on a sample ({nearest}°)");
            })
            .collect()
    }

    #[test]
    fn a_ggx_lobe_between_samples_is_recovered_to_half_a_degree_and_a_tenth_of_its_width() {
        let dirs = rig();
        for (i, centre) in centres_between_samples(&dirs).into_iter().enumerate() {
            for alpha in [0.04, 0.08] {
                let truth = lobe(centre, alpha, [6.0, 5.0, 4.0]);
                let fit = fit_at(&dirs, &samples(&dirs, &[truth], 0.3, 0.0, i as u64), &Rule::DEFAULT);
                assert_eq!(fit.outcome, Outcome::Lobes(1), "centre {i}, α {alpha}");
                let lobe = fit.lobes[0];
                let off = angle_between(lobe.centre, centre).to_degrees();
                assert!(off < 0.5, "centre {i}, α {alpha}: {off}° off");
                assert!((lobe.alpha / alpha - 1.0).abs() < 0.1, "centre {i}: α {} for {alpha}", lobe.alpha);
            }
        }
    }

    #[test]
    fn with_the_simulators_sensor_noise_the_centre_is_within_a_degree() {
        let dirs = rig();
        for (i, centre) in centres_between_samples(&dirs).into_iter().enumerate() {
            let truth = lobe(centre, 0.05, [6.0, 5.0, 4.0]);
            // About the simulator's noise at a mid-grey sample: 1 % relative.
            let fit = fit_at(&dirs, &samples(&dirs, &[truth], 0.3, 0.01, 7 + i as u64), &Rule::DEFAULT);
            assert_eq!(fit.outcome, Outcome::Lobes(1), "centre {i}");
            let off = angle_between(fit.lobes[0].centre, centre).to_degrees();
            assert!(off < 1.0, "centre {i}: {off}° off");
        }
    }

    #[test]
    fn a_diffuse_pixel_gets_no_lobe() {
        let dirs = rig();
        for sigma in [0.0, 0.02] {
            let fit = fit_at(&dirs, &samples(&dirs, &[], 0.5, sigma, 3), &Rule::DEFAULT);
            assert!(fit.lobes.is_empty(), "σ {sigma}: {fit:?}");
        }
    }

    #[test]
    fn a_pixel_in_shadow_gets_no_lobe() {
        let dirs = rig();
        // Lit only from one side of a vertical wall, and dark under a hard edge.
        let s: Vec<Option<[f32; 3]>> = dirs.iter().map(|d| Some([if d[0] > 0.1 { d[2] as f32 * 0.4 } else { 0.002 }; 3])).collect();
        assert!(fit_at(&dirs, &s, &Rule::DEFAULT).lobes.is_empty());
        // Entirely dark.
        assert_eq!(fit_at(&dirs, &vec![Some([0.0; 3]); dirs.len()], &Rule::DEFAULT).outcome, Outcome::Smooth);
    }

    #[test]
    fn a_highlight_cut_by_a_shadows_edge_gets_no_lobe() {
        let dirs = rig();
        let mut cut = 0;
        for (i, centre) in centres_between_samples(&dirs).into_iter().enumerate() {
            let (e1, _) = tangent_frame(centre);
            let whole = samples(&dirs, &[lobe(centre, 0.04, [6.0, 5.0, 4.0])], 0.3, 0.0, i as u64);
            // Dark beyond an edge 3° past the centre: what shadow leaves of the highlight.
            let lit: Vec<Option<[f32; 3]>> = whole.iter().zip(&dirs).map(|(v, &d)| if dot(d, e1) > -0.05 { *v } else { Some([0.0; 3]) }).collect();
            let fit = fit_at(&dirs, &lit, &Rule::DEFAULT);
            assert!(fit.lobes.is_empty(), "centre {i}: {fit:?}");
            cut += usize::from(fit.outcome == Outcome::CutByShadow);
        }
        assert!(cut >= 3, "{cut} of 5 refused as cut by shadow");
    }

    #[test]
    fn one_bright_sample_on_a_dark_pixel_gets_no_lobe() {
        let dirs = rig();
        // A pixel in shadow, its samples at the noise floor, and one sample 50 times them in
        // one channel (what sim.toml's capture showed at 129,118): no width to fit.
        let spike = dirs.iter().position(|d| d[2] > 0.2 && d[2] < 0.25).unwrap_or(0);
        let s: Vec<Option<[f32; 3]>> =
            (0..dirs.len()).map(|j| Some(if j == spike { [0.0008, 0.022, 0.003] } else { [4e-4 * (1.0 + 0.3 * normal(j as u64)) as f32; 3] })).collect();
        let fit = fit_at(&dirs, &s, &Rule::DEFAULT);
        assert!(fit.lobes.is_empty(), "{fit:?}");
    }

    #[test]
    fn two_highlights_get_two_lobes_or_a_fallback_never_one_between_them() {
        let dirs = rig();
        let at = |t: f64, p: f64| direction_from_theta_phi(t.to_radians(), p.to_radians());
        // Far apart: two lobes, each on its own highlight.
        let (a, b) = (at(30.0, 40.0), at(45.0, 200.0));
        let two = [lobe(a, 0.05, [5.0; 3]), lobe(b, 0.05, [3.0; 3])];
        let fit2 = fit_at(&dirs, &samples(&dirs, &two, 0.3, 0.0, 1), &Rule::DEFAULT);
        assert_eq!(fit2.outcome, Outcome::Lobes(2));
        for l in &fit2.lobes {
            let near = angle_between(l.centre, a).min(angle_between(l.centre, b)).to_degrees();
            assert!(near < 1.0, "a lobe {near}° from either highlight");
        }
        // Close together (9° apart, inside one cap): never one lobe between them.
        for gap in [7.0, 9.0, 12.0] {
            let (a, b) = (at(35.0, 100.0), at(35.0 + gap, 100.0));
            let close = [lobe(a, 0.04, [5.0; 3]), lobe(b, 0.04, [4.0; 3])];
            let f = fit_at(&dirs, &samples(&dirs, &close, 0.3, 0.0, 2), &Rule::DEFAULT);
            for l in &f.lobes {
                let near = angle_between(l.centre, a).min(angle_between(l.centre, b)).to_degrees();
                assert!(near < 1.5, "gap {gap}°: a lobe {near}° from either highlight ({f:?})");
            }
            assert!(f.outcome != Outcome::Smooth, "gap {gap}°: {f:?}");
        }
    }

    #[test]
    fn the_fit_scales_with_the_samples_and_never_yields_nan() {
        let dirs = rig();
        let truth = lobe(direction_from_theta_phi(0.5, 1.0), 0.05, [6.0, 5.0, 4.0]);
        let base = samples(&dirs, &[truth], 0.3, 0.0, 5);
        let reference = fit_at(&dirs, &base, &Rule::DEFAULT);
        for k in [1e-20, 1e-5, 1e5, 1e20] {
            let scaled: Vec<Option<[f32; 3]>> = base.iter().map(|v| v.map(|v| v.map(|c| (f64::from(c) * k) as f32))).collect();
            let f = fit_at(&dirs, &scaled, &Rule::DEFAULT);
            assert_eq!(f.outcome, reference.outcome, "×{k}");
            for (a, b) in f.lobes.iter().zip(&reference.lobes) {
                assert!(angle_between(a.centre, b.centre) < 1e-4);
                for c in 0..3 {
                    assert!((a.rgb[c] / (b.rgb[c] * k) - 1.0).abs() < 1e-4, "×{k}: {a:?} vs {b:?}");
                }
            }
        }
        // Extremes: one sample 1e6 times the rest, all but three dropped, NaN, infinity.
        let mut spike: Vec<Option<[f32; 3]>> = samples(&dirs, &[], 0.3, 0.0, 6);
        spike[400] = Some([3e5; 3]);
        let few: Vec<Option<[f32; 3]>> = base.iter().enumerate().map(|(j, v)| if j < 3 { *v } else { None }).collect();
        let mut bad = base.clone();
        bad[10] = Some([f32::NAN; 3]);
        bad[11] = Some([f32::INFINITY, 0.0, 0.0]);
        for s in [spike, few, bad, vec![None; dirs.len()], vec![Some([f32::MAX; 3]); dirs.len()]] {
            let f = fit_at(&dirs, &s, &Rule::DEFAULT);
            assert!(f.lobes.iter().all(Lobe::is_valid), "{f:?}");
        }
    }

    #[test]
    fn a_directional_light_relights_a_lobe_at_its_value_and_a_sweep_glides() {
        let lobe = lobe(direction_from_theta_phi(0.4, 0.0), 0.04, [2.0, 1.0, 0.5]);
        let at = |t: f64| relit(&[lobe], &[(direction_from_theta_phi(t, 0.0), [1.0; 3])]);
        assert!((at(0.4)[0] - 2.0).abs() < 1e-6);
        // Swept through the centre in 0.1° steps, the relit value changes smoothly: no
        // step between neighbours is more than a small share of the peak.
        let values: Vec<f32> = (0..100).map(|k| at(0.4 - 0.05 + k as f64 * 0.001)[0]).collect();
        let largest_step = values.windows(2).map(|w| (w[1] - w[0]).abs()).fold(0.0, f32::max);
        assert!(largest_step < 0.1, "{largest_step}");
    }

    #[test]
    fn half_vectors_computed_once_relight_every_lobe_to_the_bit() {
        use reflectrig_core::lighting::Lighting;
        use reflectrig_core::sphere::LatLong;
        let grid = LatLong::RIG;
        // A whole sphere of directions, some opposite the view (no half vector), weighted
        // unevenly; a sliver's lit cells; and a lone light.
        let mut sphere: Vec<([f64; 3], [f64; 3])> = (0..2000)
            .map(|k| {
                (direction_from_theta_phi(std::f64::consts::PI * (k as f64 + 0.5) / 2000.0, k as f64 * 2.399), [1.0 + (k % 7) as f64, 0.5, 1e-3 * k as f64])
            })
            .collect();
        sphere.push((VIEW.map(|v| -v), [1.0; 3]));
        let lightings = [
            sphere,
            Lighting::Sliver { azimuth_deg: 30.0, width_deg: 11.25 }.weighted_directions(&grid),
            Lighting::Directional { theta_deg: 35.0, phi_deg: 0.0 }.weighted_directions(&grid),
        ];
        let lobes = [
            lobe(direction_from_theta_phi(0.3, 1.0), 0.02, [2.0, 1.0, 0.5]),
            lobe(direction_from_theta_phi(0.61, 0.0), 0.15, [1e6, 0.0, 1e-6]),
            lobe(direction_from_theta_phi(1.5, 4.0), 0.05, [0.3, 0.3, 0.3]),
            // Seen from elsewhere: the lighting's half vectors are not its own.
            Lobe { view: [0.0, 0.0, 1.0], ..lobe(direction_from_theta_phi(0.2, 2.0), 0.08, [1.0, 2.0, 3.0]) },
        ];
        for weighted in &lightings {
            let halves = HalfVectors::new(VIEW, weighted);
            for l in &lobes {
                let (got, want) = (halves.relit(l), relit(std::slice::from_ref(l), weighted));
                assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits), "{l:?}: {got:?} vs {want:?}");
            }
        }
    }
}
