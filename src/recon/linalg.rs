//! Least squares for the global methods (PTM, spherical harmonics) by a thin SVD in f64:
//! stable where the normal equations would square the condition number, and able to
//! regularise (Tikhonov) and to leave out directions the samples cannot see (a rank
//! deficiency, such as harmonics above the subset's azimuthal Nyquist limit).

/// Singular values below this fraction of the largest are treated as zero.
const RANK_TOLERANCE: f64 = 1e-10;

/// The regularised pseudo-inverse of `a` (`rows × cols`, row-major) as a `cols × rows`
/// row-major matrix: x = P s minimises ‖A x − s‖² + (λ σ₁)² ‖x‖², σ₁ the largest singular
/// value (so λ does not depend on the scale of A), with singular values under the rank
/// tolerance dropped.
pub fn pseudo_inverse(a: &[f64], rows: usize, cols: usize, lambda: f64) -> Result<Vec<f64>, String> {
    let m = faer::Mat::<f64>::from_fn(rows, cols, |i, j| a[i * cols + j]);
    let svd = m.thin_svd().map_err(|e| format!("SVD: {e:?}"))?;
    let (u, v, s) = (svd.U(), svd.V(), svd.S().column_vector());
    let k = s.nrows();
    let largest = (0..k).map(|i| s[i]).fold(0.0, f64::max);
    let gains: Vec<f64> = (0..k)
        .map(|i| {
            let sigma = s[i];
            if sigma <= RANK_TOLERANCE * largest || largest == 0.0 {
                0.0
            } else {
                sigma / (sigma * sigma + (lambda * largest).powi(2))
            }
        })
        .collect();
    let mut p = vec![0f64; cols * rows];
    for c in 0..cols {
        for (i, &g) in gains.iter().enumerate() {
            if g == 0.0 {
                continue;
            }
            let vg = v[(c, i)] * g;
            let row = &mut p[c * rows..(c + 1) * rows];
            for (r, out) in row.iter_mut().enumerate() {
                *out += vg * u[(r, i)];
            }
        }
    }
    Ok(p)
}

/// The most a global fit may amplify a sample anywhere on the hemisphere: a fit that can
/// turn a sample into 10,000 times its value elsewhere (its samples in one small cap, say)
/// is not determined by them, and is refused rather than relit.
pub const MAX_GAIN: f64 = 1e4;

/// A global fit's gain in the max norm: over probe directions on the upper hemisphere (a
/// 64 × 16 lat-long grid, 5.6° apart, fine for the low orders global bases have), the
/// largest Σₛ |R(probe) per unit sample s|, from the product of the terms at the probes
/// and the fit (`project(k, s)`: term k's weight of sample s; `basis(d)`: the terms at d).
fn fit_gain(terms: usize, samples: usize, project: impl Fn(usize, usize) -> f64, basis: impl Fn([f64; 3]) -> Vec<f64>) -> f64 {
    let probes = reflectrig_core::sphere::LatLong { cols: 64, rows: 16 };
    let at: Vec<Vec<f64>> = (0..probes.len()).map(|i| basis(probes.direction(i / probes.cols, i % probes.cols))).collect();
    let b = faer::Mat::<f64>::from_fn(probes.len(), terms, |i, k| at[i].get(k).copied().unwrap_or(0.0));
    let p = faer::Mat::<f64>::from_fn(terms, samples, project);
    let r = &b * &p;
    (0..r.nrows()).map(|i| (0..r.ncols()).map(|s| r[(i, s)].abs()).sum::<f64>()).fold(0.0, f64::max)
}

/// Refuses a global fit that [`fit_gain`] finds undetermined by its samples.
pub fn check_determined(
    method: &dyn super::Reconstruction,
    terms: usize,
    samples: usize,
    project: impl Fn(usize, usize) -> f64,
    basis: impl Fn([f64; 3]) -> Vec<f64>,
) -> Result<(), super::ReconError> {
    let gain = fit_gain(terms, samples, project, basis);
    if gain > MAX_GAIN {
        return Err(super::ReconError::Undetermined { method: method.name(), samples, gain });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pseudo_inverse_solves_an_overdetermined_system_exactly_when_consistent() {
        let (rows, cols) = (7, 3);
        let a: Vec<f64> = (0..rows * cols).map(|i| ((i * 7 + 3) % 11) as f64 - 5.0).collect();
        let x = [1.5, -2.0, 0.25];
        let s: Vec<f64> = (0..rows).map(|r| (0..cols).map(|c| a[r * cols + c] * x[c]).sum()).collect();
        let p = pseudo_inverse(&a, rows, cols, 0.0).unwrap();
        for c in 0..cols {
            let got: f64 = (0..rows).map(|r| p[c * rows + r] * s[r]).sum();
            assert!((got - x[c]).abs() < 1e-12, "{got} vs {}", x[c]);
        }
    }

    #[test]
    fn a_repeated_column_gets_the_minimum_norm_split() {
        // Two equal columns: the data cannot tell them apart, so each gets half.
        let a = vec![1.0, 1.0, 2.0, 2.0, 3.0, 3.0];
        let p = pseudo_inverse(&a, 3, 2, 0.0).unwrap();
        let s = [2.0, 4.0, 6.0];
        for c in 0..2 {
            let got: f64 = (0..3).map(|r| p[c * 3 + r] * s[r]).sum();
            assert!((got - 1.0).abs() < 1e-12);
        }
    }

    /// What `export` gives a pixel with fewer valid samples than terms: the fit through
    /// every sample, and of those the smallest (a combination of the rows).
    #[test]
    fn fewer_rows_than_columns_get_the_smallest_solution_through_every_row() {
        let (rows, cols) = (2, 5);
        let a: Vec<f64> = (0..rows * cols).map(|i| ((i * 5 + 2) % 7) as f64 - 3.0).collect();
        let s = [0.75, -1.25];
        let p = pseudo_inverse(&a, rows, cols, 0.0).unwrap();
        let x: Vec<f64> = (0..cols).map(|c| (0..rows).map(|r| p[c * rows + r] * s[r]).sum()).collect();
        for r in 0..rows {
            let fitted: f64 = (0..cols).map(|c| a[r * cols + c] * x[c]).sum();
            assert!((fitted - s[r]).abs() < 1e-12, "row {r}: {fitted} vs {}", s[r]);
        }
        // Smallest: in the rows' span, x = Aᵀ (A Aᵀ)⁻¹ s.
        let aat = [0, 1].map(|i| [0, 1].map(|j| (0..cols).map(|c| a[i * cols + c] * a[j * cols + c]).sum::<f64>()));
        let det = aat[0][0] * aat[1][1] - aat[0][1] * aat[1][0];
        let y = [(aat[1][1] * s[0] - aat[0][1] * s[1]) / det, (aat[0][0] * s[1] - aat[1][0] * s[0]) / det];
        for c in 0..cols {
            let smallest = a[c] * y[0] + a[cols + c] * y[1];
            assert!((x[c] - smallest).abs() < 1e-12, "column {c}: {} vs {smallest}", x[c]);
        }
    }
}
