//! The lat-long grid over the upper hemisphere: `cols` cells in azimuth φ (periodic) ×
//! `rows` cells in zenith angle θ ∈ [0, π/2], sampled at cell centres. Row 0 touches the
//! zenith, the last row the horizon; cells are stored row-major (`row * cols + col`).

use std::f64::consts::{FRAC_PI_2, TAU};

use super::direction_from_theta_phi;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LatLong {
    pub cols: usize,
    pub rows: usize,
}

impl LatLong {
    /// The grid of the processing: 256 azimuths × 64 zenith angles (DESIGN.md).
    pub const RIG: LatLong = LatLong { cols: 256, rows: 64 };

    pub fn len(&self) -> usize {
        self.cols * self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn delta_phi(&self) -> f64 {
        TAU / self.cols as f64
    }

    pub fn delta_theta(&self) -> f64 {
        FRAC_PI_2 / self.rows as f64
    }

    /// Azimuth of the centre of column `col`.
    pub fn phi(&self, col: usize) -> f64 {
        (col as f64 + 0.5) * self.delta_phi()
    }

    /// Zenith angle of the centre of row `row`.
    pub fn theta(&self, row: usize) -> f64 {
        (row as f64 + 0.5) * self.delta_theta()
    }

    pub fn direction(&self, row: usize, col: usize) -> [f64; 3] {
        direction_from_theta_phi(self.theta(row), self.phi(col))
    }

    /// Exact solid angle of a cell of row `row`: Δφ (cos θ₀ − cos θ₁). It equals
    /// 2 sin θ sin(Δθ/2) Δφ, which the midpoint form sin θ Δθ Δφ only approximates (to
    /// about 2.5e-5 relative at 64 rows), so the cells sum to exactly 2π.
    pub fn solid_angle(&self, row: usize) -> f64 {
        let t0 = row as f64 * self.delta_theta();
        let t1 = (row + 1) as f64 * self.delta_theta();
        // cos t0 − cos t1 = 2 sin((t0+t1)/2) sin((t1−t0)/2), free of cancellation near the pole.
        self.delta_phi() * 2.0 * ((t0 + t1) / 2.0).sin() * ((t1 - t0) / 2.0).sin()
    }

    /// The cell holding a direction of the upper hemisphere (below the horizon: the last row).
    pub fn cell_of(&self, d: [f64; 3]) -> (usize, usize) {
        let (theta, phi) = super::theta_phi(d);
        let row = ((theta / self.delta_theta()) as usize).min(self.rows - 1);
        let col = ((phi / self.delta_phi()) as usize).min(self.cols - 1);
        (row, col)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sphere::angle_between;

    #[test]
    fn solid_angles_sum_to_the_hemisphere() {
        for grid in [LatLong::RIG, LatLong { cols: 7, rows: 3 }, LatLong { cols: 1024, rows: 256 }] {
            let sum: f64 = (0..grid.rows).map(|r| grid.solid_angle(r) * grid.cols as f64).sum();
            assert!((sum - TAU).abs() < 1e-9, "{grid:?}: {sum}");
        }
    }

    #[test]
    fn cell_centres_are_unit_vectors_in_their_own_cells() {
        let grid = LatLong::RIG;
        for row in 0..grid.rows {
            for col in 0..grid.cols {
                let d = grid.direction(row, col);
                assert!((crate::sphere::dot(d, d) - 1.0).abs() < 1e-12);
                assert!(d[2] > 0.0);
                assert_eq!(grid.cell_of(d), (row, col));
            }
        }
    }

    #[test]
    fn neighbouring_columns_are_delta_phi_apart_at_the_horizon() {
        let grid = LatLong::RIG;
        let a = grid.direction(grid.rows - 1, grid.cols - 1);
        let b = grid.direction(grid.rows - 1, 0);
        let expected = grid.delta_phi() * grid.theta(grid.rows - 1).sin();
        assert!((angle_between(a, b) - expected).abs() < 1e-5);
    }
}
