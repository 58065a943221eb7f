//! The lighting cut (Ng, Ramamoorthi and Hanrahan 2003): of a frame's projected lighting,
//! keep only the coefficients that carry the relit image, weighed against the field.
//! Over the field, coefficient i of the relit sum Σᵢ rᵢ lᵢ carries about Eᵢ |lᵢ|² (Eᵢ:
//! Σ over pixels and channels of rᵢ², which a mapped field sums on opening), and costs
//! the values of the pixels that hold it. So the coefficients that cost the most per unit
//! of that weight are dropped first, as long as the dropped carry at most ε² of the
//! total, ε being the relative L2 error the cut may add: the same bound for fewer bytes
//! read than dropping the smallest first. The estimate treats the dropped terms as
//! uncorrelated; `cargo bench --bench relight` measures the true error per lighting.

/// A frame's lighting after the cut.
#[derive(Debug, Clone, PartialEq)]
pub struct Kept {
    /// (index, the lighting's RGB coefficient), ascending by index.
    pub coefficients: Vec<(u16, [f32; 3])>,
    /// The estimated relative L2 error that dropping the others adds.
    pub estimate: f64,
    /// The lighting's non-zero coefficients that the field holds too: what a cut of 0
    /// keeps, and all that relighting ever needs.
    pub candidates: usize,
}

/// The cut of `light` (per channel, as [`super::project_field`] makes it) against the
/// field's per-coefficient `energy` and count of pixels that hold it (`held`), adding at
/// most about `error` (relative L2; 0 keeps every candidate).
pub fn cut(light: &[Vec<f32>; 3], energy: &[f64], held: &[u64], error: f64) -> Kept {
    let n = energy.len().min(light[0].len());
    // Each weight once: the sort below compares them many times.
    let weights: Vec<f64> = (0..n).map(|i| energy[i] * light.iter().map(|l| f64::from(l[i]).powi(2)).sum::<f64>()).collect();
    let weight = |i: usize| weights[i];
    let mut order: Vec<usize> = (0..n).filter(|&i| weight(i) > 0.0 || (energy[i] > 0.0 && light.iter().any(|l| !l[i].is_finite()))).collect();
    let candidates = order.len();
    let total: f64 = order.iter().map(|&i| weight(i)).sum();
    let mut estimate = 0.0;
    // A lighting the weights cannot measure (beyond f64) is not cut.
    if error > 0.0 && total.is_finite() && total > 0.0 {
        // Dropped first: the most values read per unit of weight (each cost once, as the
        // weights).
        let costs: Vec<f64> = (0..n).map(|i| held.get(i).map_or(1.0, |&h| h as f64) / weights[i]).collect();
        order.sort_unstable_by(|&a, &b| costs[b].total_cmp(&costs[a]).then(a.cmp(&b)));
        let allowed = error * error * total;
        let mut dropped = 0.0;
        order.retain(|&i| {
            if dropped + weight(i) > allowed {
                return true;
            }
            dropped += weight(i);
            false
        });
        estimate = (dropped / total).sqrt();
        order.sort_unstable();
    }
    Kept { coefficients: order.iter().map(|&i| (i as u16, [light[0][i], light[1][i], light[2][i]])).collect(), estimate, candidates }
}

impl crate::field::mapped::MappedField {
    /// The cut of a frame's `light` against this field's energies and holders.
    pub fn cut(&self, light: &[Vec<f32>; 3], error: f64) -> Kept {
        cut(light, &self.energy, &self.held, error)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cut_keeps_the_largest_until_the_rest_fit_the_allowance() {
        // Weights 100, 10, 1, 0.1 (energy 1, |l|² as given), and one the field lacks.
        let energy = [1.0, 1.0, 1.0, 1.0, 0.0];
        let light = [vec![10.0f32, 10f32.sqrt(), 1.0, 0.1_f32.sqrt(), 5.0], vec![0.0; 5], vec![0.0; 5]];
        let all = cut(&light, &energy, &[], 0.0);
        assert_eq!(all.candidates, 4);
        assert_eq!(all.coefficients.len(), 4);
        assert_eq!(all.estimate, 0.0);
        // √(1.1 / 111.1) ≈ 9.95 %: a 10 % cut drops the two smallest, 1 % only the last.
        let ten = cut(&light, &energy, &[], 0.1);
        assert_eq!(ten.coefficients.iter().map(|c| c.0).collect::<Vec<_>>(), [0, 1]);
        assert!((ten.estimate - (1.1f64 / 111.1).sqrt()).abs() < 1e-6);
        let one = cut(&light, &energy, &[], 0.04);
        assert_eq!(one.coefficients.iter().map(|c| c.0).collect::<Vec<_>>(), [0, 1, 2]);
    }

    #[test]
    fn of_two_equal_weights_the_one_more_pixels_hold_is_dropped() {
        // Weights 10, 1, 1; the second is held by 1000 pixels, the third by one. The
        // allowance (1.5 of 12) drops one of them: the dearer.
        let light = [vec![10f32.sqrt(), 1.0, 1.0], vec![0.0; 3], vec![0.0; 3]];
        let kept = cut(&light, &[1.0; 3], &[1, 1000, 1], (1.5f64 / 12.0).sqrt());
        assert_eq!(kept.coefficients.iter().map(|c| c.0).collect::<Vec<_>>(), [0, 2]);
        let kept = cut(&light, &[1.0; 3], &[1, 1, 1000], (1.5f64 / 12.0).sqrt());
        assert_eq!(kept.coefficients.iter().map(|c| c.0).collect::<Vec<_>>(), [0, 1]);
    }

    #[test]
    fn a_lighting_beyond_measure_is_not_cut() {
        let light = [vec![f32::MAX, 1.0, f32::INFINITY], vec![f32::MAX; 3], vec![0.0; 3]];
        let kept = cut(&light, &[1e300, 1e300, 1.0], &[], 0.01);
        assert_eq!(kept.coefficients.len(), 3);
        assert_eq!(kept.estimate, 0.0);
    }
}
