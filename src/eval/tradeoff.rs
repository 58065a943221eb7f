//! The trade-off study's arithmetic: one row per choice of capture subset, method, basis
//! and rule, and the Pareto fronts among them (no other row is at least as good on both
//! axes and better on one).

use serde::Serialize;

/// One setting of the whole chain and what it measured.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// The capture: `all`, `steps:K`, `regular` or `every:K`.
    pub capture: String,
    pub samples: usize,
    /// The captured samples the subset leaves out: what E_avg holds out.
    pub held_out: usize,
    /// The rig's timing model for capturing only these samples (full bracket, every part
    /// one after another);
    /// NaN where the dataset carries no rig config to time.
    pub capture_seconds: f64,
    pub method: String,
    pub basis: String,
    pub rule: String,
    pub value: f64,
    /// Object pixels per second through reconstruction, transform and selection.
    pub pixels_per_second: f64,
    /// Of an f16 field file, per object pixel.
    pub bytes_per_pixel: f64,
    /// Mean time to relight one frame of the sliver, summed over the study's chunks (a
    /// field tile at a time, each reading the frame's lighting afresh).
    pub relight_seconds: f64,
    /// E_avg over every captured direction, reconstructing from the subset's (for `all`
    /// the fit's own residual; a held-out error otherwise).
    pub e_avg: f64,
    /// The relit rotating sliver against the simulator's ground truth (NaN without one).
    pub l2_truth: f64,
    pub h1_truth: f64,
    /// L2 against the truth per pixel class: diffuse, shadowed, specular.
    pub l2_diffuse: f64,
    pub l2_shadowed: f64,
    pub l2_specular: f64,
    /// On the front of error against processing time per pixel.
    pub front_time: bool,
    /// On the front of error against bytes per pixel.
    pub front_bytes: bool,
    /// On the front of error against capture time.
    pub front_capture: bool,
}

impl Row {
    /// The error the fronts are drawn with: H1 against the truth where there is one, else
    /// E_avg where the subset holds samples out (at its own samples an interpolating
    /// method's error is 0, which says nothing), else none (NaN: on no front).
    pub fn error(&self) -> f64 {
        if self.h1_truth.is_finite() {
            self.h1_truth
        } else if self.held_out > 0 {
            self.e_avg
        } else {
            f64::NAN
        }
    }
}

/// Which of `points` (cost, error), both to be small, are on the Pareto front. A point with
/// a NaN is on no front.
pub fn pareto(points: &[(f64, f64)]) -> Vec<bool> {
    points
        .iter()
        .map(|&(x, y)| !x.is_nan() && !y.is_nan() && !points.iter().any(|&(a, b)| !a.is_nan() && !b.is_nan() && a <= x && b <= y && (a < x || b < y)))
        .collect()
}

/// Marks each row's three fronts.
pub fn mark_fronts(rows: &mut [Row]) {
    let time: Vec<(f64, f64)> = rows.iter().map(|r| (1.0 / r.pixels_per_second, r.error())).collect();
    let bytes: Vec<(f64, f64)> = rows.iter().map(|r| (r.bytes_per_pixel, r.error())).collect();
    let capture: Vec<(f64, f64)> = rows.iter().map(|r| (r.capture_seconds, r.error())).collect();
    for (r, ((t, b), c)) in rows.iter_mut().zip(pareto(&time).into_iter().zip(pareto(&bytes)).zip(pareto(&capture))) {
        (r.front_time, r.front_bytes, r.front_capture) = (t, b, c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_front_keeps_exactly_the_points_nothing_beats_on_both_axes() {
        let points = [(1.0, 5.0), (2.0, 3.0), (2.0, 4.0), (3.0, 3.0), (4.0, 1.0), (f64::NAN, 0.0), (5.0, 1.0)];
        assert_eq!(pareto(&points), [true, true, false, false, true, false, false]);
        // Equal points both stay: neither is better on an axis.
        assert_eq!(pareto(&[(1.0, 1.0), (1.0, 1.0)]), [true, true]);
    }

    #[test]
    fn without_truth_a_subset_that_holds_nothing_out_is_on_no_front() {
        let row = |held_out, e_avg| Row {
            capture: "all".into(),
            samples: 8,
            held_out,
            capture_seconds: 1.0,
            method: "linear".into(),
            basis: "cdf97".into(),
            rule: "coeffs".into(),
            value: 4.0,
            pixels_per_second: 10.0,
            bytes_per_pixel: 100.0,
            relight_seconds: 0.1,
            e_avg,
            l2_truth: f64::NAN,
            h1_truth: f64::NAN,
            l2_diffuse: f64::NAN,
            l2_shadowed: f64::NAN,
            l2_specular: f64::NAN,
            front_time: false,
            front_bytes: false,
            front_capture: false,
        };
        // The interpolating fit's 0 at its own samples must not beat a held-out 0.3.
        let mut rows = vec![row(0, 0.0), row(6, 0.3)];
        mark_fronts(&mut rows);
        assert!(!rows[0].front_time && !rows[0].front_bytes && !rows[0].front_capture);
        assert!(rows[1].front_time && rows[1].front_bytes && rows[1].front_capture);
    }
}
