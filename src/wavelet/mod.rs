//! The wavelets of the processing by lifting: Haar, LeGall 5/3 and CDF 9/7 (the JPEG2000
//! filters), one level forward and inverse on a 1-D signal of even length, with a periodic
//! or a (whole-sample) symmetric boundary.
//!
//! Conventions: the low band has DC gain 1 (a constant signal has all its energy in the
//! low band, at the same value), as in JPEG2000. `grid` does the 2-D transforms of the
//! lat-long grid on top of these.

pub mod grid;

/// How a signal continues beyond its ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Boundary {
    /// x[n + i] = x[i]: the azimuth of the lat-long grid.
    Periodic,
    /// x[−i] = x[i], x[n − 1 + i] = x[n − 1 − i]: the zenith angle of the lat-long grid.
    Symmetric,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    Haar,
    LeGall53,
    Cdf97,
}

/// One lifting step. Predict: d[i] += here·s[i] + next·s[i+1]. Update: s[i] += prev·d[i−1] + here·d[i].
#[derive(Debug, Clone, Copy)]
enum Step {
    Predict { here: f64, next: f64 },
    Update { prev: f64, here: f64 },
}

// CDF 9/7 lifting constants (Daubechies–Sweldens factorisation, as in JPEG2000).
const ALPHA: f64 = -1.586_134_342_059_924;
const BETA: f64 = -0.052_980_118_572_961;
const GAMMA: f64 = 0.882_911_075_530_934;
const DELTA: f64 = 0.443_506_852_043_971;
const K97: f64 = 1.230_174_104_914_001;

impl std::str::FromStr for Kernel {
    type Err = String;

    /// A kernel by its name (`haar`, `legall53`, `cdf97`).
    fn from_str(s: &str) -> Result<Kernel, String> {
        Kernel::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Kernel::ALL.iter().map(|k| k.name()).collect();
            format!("`{s}`: the bases are {}", names.join(", "))
        })
    }
}

impl std::fmt::Display for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Kernel {
    pub const ALL: [Kernel; 3] = [Kernel::Haar, Kernel::LeGall53, Kernel::Cdf97];

    /// The name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Haar => "haar",
            Kernel::LeGall53 => "legall53",
            Kernel::Cdf97 => "cdf97",
        }
    }

    fn steps(self) -> &'static [Step] {
        match self {
            Kernel::Haar => &[Step::Predict { here: -1.0, next: 0.0 }, Step::Update { prev: 0.0, here: 0.5 }],
            Kernel::LeGall53 => &[Step::Predict { here: -0.5, next: -0.5 }, Step::Update { prev: 0.25, here: 0.25 }],
            Kernel::Cdf97 => &[
                Step::Predict { here: ALPHA, next: ALPHA },
                Step::Update { prev: BETA, here: BETA },
                Step::Predict { here: GAMMA, next: GAMMA },
                Step::Update { prev: DELTA, here: DELTA },
            ],
        }
    }

    /// (low, high) band scale after the steps.
    pub(crate) fn scale(self) -> (f64, f64) {
        match self {
            Kernel::Cdf97 => (1.0 / K97, K97),
            _ => (1.0, 1.0),
        }
    }
}

impl Boundary {
    /// The neighbour after `i` of `n` samples, past the end as the boundary says.
    fn right(self, i: usize, n: usize) -> usize {
        match self {
            _ if i + 1 < n => i + 1,
            Boundary::Periodic => 0,
            Boundary::Symmetric => n - 1,
        }
    }

    /// The neighbour before `i`, before the start as the boundary says.
    fn left(self, i: usize, n: usize) -> usize {
        match self {
            _ if i > 0 => i - 1,
            Boundary::Periodic => n - 1,
            Boundary::Symmetric => 0,
        }
    }
}

/// `L` signals at once: sample i of every lane is `x[i]`, so that the inner loop runs over
/// lanes (pixels and channels) with the same weights and each lane sees exactly the
/// arithmetic of a lone signal.
#[inline(always)]
fn lift<const L: usize>(step: Step, s: &mut [[f64; L]], d: &mut [[f64; L]], boundary: Boundary, sign: f64) {
    let n = s.len().min(d.len());
    if n == 0 {
        return;
    }
    // `out += σ (w0 · x0 + w1 · x1)` over lanes, with the same rounding as one lane alone.
    let step_lanes = |o: &mut [f64; L], w0: f64, x0: &[f64; L], w1: f64, x1: &[f64; L]| {
        for k in 0..L {
            o[k] += sign * (w0 * x0[k] + w1 * x1[k]);
        }
    };
    match step {
        Step::Predict { here, next } => {
            // The neighbour after i is i + 1 but for the last, where the boundary says.
            for (i, o) in d[..n - 1].iter_mut().enumerate() {
                step_lanes(o, here, &s[i], next, &s[i + 1]);
            }
            step_lanes(&mut d[n - 1], here, &s[n - 1], next, &s[boundary.right(n - 1, n)]);
        }
        Step::Update { prev, here } => {
            step_lanes(&mut s[0], prev, &d[boundary.left(0, n)], here, &d[0]);
            for (i, o) in s[1..n].iter_mut().enumerate() {
                step_lanes(o, prev, &d[i], here, &d[i + 1]);
            }
        }
    }
}

/// `out += w · x` over lanes.
#[inline(always)]
fn add_scaled<const L: usize>(out: &mut [f64; L], w: f64, x: &[f64; L]) {
    for k in 0..L {
        out[k] += w * x[k];
    }
}

/// The transpose of [`lift`]: for a predict (d += σ P s) it adds σ Pᵀ d to s, for an
/// update (s += σ U d) σ Uᵀ s to d. The transposed synthesis projects lighting.
#[inline(always)]
fn lift_transposed<const L: usize>(step: Step, s: &mut [[f64; L]], d: &mut [[f64; L]], boundary: Boundary, sign: f64) {
    let n = s.len();
    match step {
        Step::Predict { here, next } => {
            for i in 0..n {
                let x = d[i];
                add_scaled(&mut s[i], sign * here, &x);
                add_scaled(&mut s[boundary.right(i, n)], sign * next, &x);
            }
        }
        Step::Update { prev, here } => {
            for i in 0..n {
                let x = s[i];
                add_scaled(&mut d[boundary.left(i, n)], sign * prev, &x);
                add_scaled(&mut d[i], sign * here, &x);
            }
        }
    }
}

#[inline(always)]
fn scale<const L: usize>(x: &mut [[f64; L]], by: f64, divide: bool) {
    for v in x.iter_mut() {
        for e in v.iter_mut() {
            if divide {
                *e /= by;
            } else {
                *e *= by;
            }
        }
    }
}

/// Lifting in place on the bands of one level: `s` (even samples) and `d` (odd samples)
/// become the low and high bands, for `L` signals at once.
#[inline(always)]
pub fn forward_bands<const L: usize>(kernel: Kernel, boundary: Boundary, s: &mut [[f64; L]], d: &mut [[f64; L]]) {
    for &step in kernel.steps() {
        lift(step, s, d, boundary, 1.0);
    }
    let (ks, kd) = kernel.scale();
    scale(s, ks, false);
    scale(d, kd, false);
}

/// Cells a periodic signal is extended by at each end for [`forward_swept`]: more than the
/// cells that the clamped ends spoil (one per two steps, at most two for CDF 9/7).
pub(crate) const HALO: usize = 4;

/// [`forward_bands`]' lifting steps (not its scale) in one sweep over the bands, bit for
/// bit the same: step j runs j / 2 cells behind the first, so that every step reads its
/// neighbours after the step before it and before the step after it, and the bands are
/// read from memory once instead of once a step. The ends are clamped, which is the
/// symmetric boundary; a periodic signal is passed extended by [`HALO`] cells of its
/// other end on each side, whose clamped ends then spoil only the extension.
#[inline(always)]
pub(crate) fn forward_swept<const L: usize>(kernel: Kernel, s: &mut [[f64; L]], d: &mut [[f64; L]]) {
    let n = s.len().min(d.len());
    if n == 0 {
        return;
    }
    // `out += w0 · x0 + w1 · x1` over lanes, as [`lift`] adds it.
    let step_lanes = |o: &mut [f64; L], w0: f64, x0: &[f64; L], w1: f64, x1: &[f64; L]| {
        for k in 0..L {
            o[k] += w0 * x0[k] + w1 * x1[k];
        }
    };
    let steps = kernel.steps();
    for t in 0..n + (steps.len() - 1) / 2 {
        for (j, &step) in steps.iter().enumerate() {
            let Some(p) = t.checked_sub(j / 2).filter(|&p| p < n) else { continue };
            match step {
                Step::Predict { here, next } => step_lanes(&mut d[p], here, &s[p], next, &s[(p + 1).min(n - 1)]),
                Step::Update { prev, here } => step_lanes(&mut s[p], prev, &d[p.saturating_sub(1)], here, &d[p]),
            }
        }
    }
}

/// The inverse of [`forward_bands`] in place: the low and high bands become the even and
/// odd samples.
#[inline(always)]
pub fn inverse_bands<const L: usize>(kernel: Kernel, boundary: Boundary, s: &mut [[f64; L]], d: &mut [[f64; L]]) {
    let (ks, kd) = kernel.scale();
    scale(s, ks, true);
    scale(d, kd, true);
    for &step in kernel.steps().iter().rev() {
        lift(step, s, d, boundary, -1.0);
    }
}

/// The transpose of [`inverse_bands`] in place: even and odd samples of x become the
/// coefficients (l, h) with ⟨inverse(l, h), x⟩ = ⟨(l, h), inverse_transposed(x)⟩.
#[inline(always)]
pub fn inverse_transposed_bands<const L: usize>(kernel: Kernel, boundary: Boundary, s: &mut [[f64; L]], d: &mut [[f64; L]]) {
    for &step in kernel.steps() {
        lift_transposed(step, s, d, boundary, -1.0);
    }
    let (ks, kd) = kernel.scale();
    scale(s, ks, true);
    scale(d, kd, true);
}

fn split(x: &[f64]) -> (Vec<[f64; 1]>, Vec<[f64; 1]>) {
    assert!(x.len().is_multiple_of(2) && !x.is_empty(), "lifting needs an even, non-empty length");
    (x.iter().step_by(2).map(|&v| [v]).collect(), x.iter().skip(1).step_by(2).map(|&v| [v]).collect())
}

fn flat(x: Vec<[f64; 1]>) -> Vec<f64> {
    x.into_iter().map(|[v]| v).collect()
}

/// The transpose of [`inverse`]: `x` (even length) → (low, high).
pub fn inverse_transposed(kernel: Kernel, boundary: Boundary, x: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let (mut s, mut d) = split(x);
    inverse_transposed_bands(kernel, boundary, &mut s, &mut d);
    (flat(s), flat(d))
}

/// One level forward: `x` (even length) → (low band, high band), each half as long.
pub fn forward(kernel: Kernel, boundary: Boundary, x: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let (mut s, mut d) = split(x);
    forward_bands(kernel, boundary, &mut s, &mut d);
    (flat(s), flat(d))
}

/// One level inverse: (low band, high band) → the signal, twice as long.
pub fn inverse(kernel: Kernel, boundary: Boundary, low: &[f64], high: &[f64]) -> Vec<f64> {
    assert_eq!(low.len(), high.len());
    let (mut s, mut d): (Vec<[f64; 1]>, Vec<[f64; 1]>) = (low.iter().map(|&v| [v]).collect(), high.iter().map(|&v| [v]).collect());
    inverse_bands(kernel, boundary, &mut s, &mut d);
    s.iter().zip(&d).flat_map(|(&[a], &[b])| [a, b]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn patterns(n: usize) -> Vec<Vec<f64>> {
        let mut out = vec![vec![1.0; n], (0..n).map(|i| if i == n / 3 { 1.0 } else { 0.0 }).collect()];
        out.push((0..n).map(|i| if i < n / 2 { -2.0 } else { 3.0 }).collect());
        out.push((0..n).map(|i| ((i * 7919) % 101) as f64 / 50.0 - 1.0).collect());
        out
    }

    #[test]
    fn every_kernel_reconstructs_perfectly_with_either_boundary() {
        for kernel in Kernel::ALL {
            for boundary in [Boundary::Periodic, Boundary::Symmetric] {
                for n in [2, 4, 6, 10, 64, 256] {
                    for x in patterns(n) {
                        let (s, d) = forward(kernel, boundary, &x);
                        let y = inverse(kernel, boundary, &s, &d);
                        for (a, b) in x.iter().zip(&y) {
                            assert!((a - b).abs() < 1e-12, "{kernel:?} {boundary:?} n={n}: {a} vs {b}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_transposed_synthesis_is_the_adjoint_of_the_synthesis() {
        for kernel in Kernel::ALL {
            for boundary in [Boundary::Periodic, Boundary::Symmetric] {
                for n in [2, 8, 34] {
                    let l: Vec<f64> = (0..n / 2).map(|i| ((i * 31 + 7) % 13) as f64 - 6.0).collect();
                    let h: Vec<f64> = (0..n / 2).map(|i| ((i * 17 + 3) % 11) as f64 * 0.3).collect();
                    let x: Vec<f64> = (0..n).map(|i| ((i * 7919) % 23) as f64 / 7.0 - 1.0).collect();
                    let sx: f64 = inverse(kernel, boundary, &l, &h).iter().zip(&x).map(|(a, b)| a * b).sum();
                    let (tl, th) = inverse_transposed(kernel, boundary, &x);
                    let tx: f64 = l.iter().zip(&tl).chain(h.iter().zip(&th)).map(|(a, b)| a * b).sum();
                    assert!((sx - tx).abs() < 1e-9 * sx.abs().max(1.0), "{kernel:?} {boundary:?} n={n}: {sx} vs {tx}");
                }
            }
        }
    }

    #[test]
    fn the_swept_lifting_gives_the_bits_of_the_lifting_step_by_step() {
        for kernel in Kernel::ALL {
            for boundary in [Boundary::Periodic, Boundary::Symmetric] {
                for n in [2, 4, 6, 10, 18, 64, 256] {
                    for x in patterns(n) {
                        let (s, d) = forward(kernel, boundary, &x);
                        let (ks, kd) = kernel.scale();
                        let (mut s2, mut d2) = split(&x);
                        let h = n / 2;
                        let halo = if boundary == Boundary::Periodic { HALO } else { 0 };
                        let extend = |b: &[[f64; 1]]| -> Vec<[f64; 1]> { (0..h + 2 * halo).map(|k| b[(k + h * HALO - halo) % h]).collect() };
                        (s2, d2) = (extend(&s2), extend(&d2));
                        forward_swept(kernel, &mut s2, &mut d2);
                        for (k, (a, b)) in s.iter().zip(&s2[halo..halo + h]).chain(d.iter().zip(&d2[halo..halo + h])).enumerate() {
                            let scaled = b[0] * if k < h { ks } else { kd };
                            assert_eq!(a.to_bits(), scaled.to_bits(), "{kernel:?} {boundary:?} n={n} at {k}: {a} vs {scaled}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_constant_lands_in_the_low_band_unchanged() {
        for kernel in Kernel::ALL {
            let (s, d) = forward(kernel, Boundary::Periodic, &[2.5; 16]);
            assert!(s.iter().all(|v| (v - 2.5).abs() < 1e-12), "{kernel:?}: {s:?}");
            assert!(d.iter().all(|v| v.abs() < 1e-12), "{kernel:?}: {d:?}");
        }
    }

    /// The analysis filters, read off the transform of an impulse, against the taps
    /// published for JPEG2000 (ISO/IEC 15444-1, tables F.4 and F.5, low band DC gain 1).
    #[test]
    fn analysis_filters_match_the_published_taps() {
        let cases: [(Kernel, &[f64], &[f64]); 2] = [
            (Kernel::LeGall53, &[0.75, 0.25, -0.125], &[1.0, -0.5]),
            (
                Kernel::Cdf97,
                &[0.602_949_018_236_357_9, 0.266_864_118_442_872_3, -0.078_223_266_528_987_8, -0.016_864_118_442_874_95, 0.026_748_757_410_809_76],
                &[1.115_087_052_456_994, -0.591_271_763_114_247, -0.057_543_526_228_499_6, 0.091_271_763_114_249_48],
            ),
        ];
        let n = 32;
        for (kernel, low, high) in cases {
            // Low taps: response of s[8] (sample 16) to an impulse at 16 + k.
            for (k, &tap) in low.iter().enumerate() {
                let mut x = vec![0.0; n];
                x[16 + k] = 1.0;
                let (s, _) = forward(kernel, Boundary::Periodic, &x);
                assert!((s[8] - tap).abs() < 1e-9, "{kernel:?} low tap {k}: {} vs {tap}", s[8]);
            }
            // High taps: response of d[8] (sample 17) to an impulse at 17 + k.
            for (k, &tap) in high.iter().enumerate() {
                let mut x = vec![0.0; n];
                x[17 + k] = 1.0;
                let (_, d) = forward(kernel, Boundary::Periodic, &x);
                assert!((d[8] - tap).abs() < 1e-9, "{kernel:?} high tap {k}: {} vs {tap}", d[8]);
            }
        }
    }
}
