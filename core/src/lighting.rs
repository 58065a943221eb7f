//! Incident lighting in the object frame, and the two rules that integrate it: onto the
//! cells of a lat-long grid (what relighting projects), and into the list of directions
//! that carry light with their radiance × solid angle (what the simulator's ground truth
//! sums). Both sides use these, so a relit frame and its ground truth light the same
//! directions by the same definition.

use std::f64::consts::{FRAC_PI_2, TAU};
use std::path::Path;
use std::sync::Arc;

use crate::image_io::{self, ImageError};
use crate::sphere::{direction_from_theta_phi, LatLong};

/// A lat-long environment map over the whole sphere: column x at azimuth (x + 0.5)/W · 2π,
/// row y at zenith angle (y + 0.5)/H · π, linear RGB radiance.
#[derive(Debug, Clone)]
pub struct EnvMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<[f32; 3]>,
}

/// Why an environment map cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum EnvMapError {
    /// The file cannot be read as an EXR image.
    #[error("cannot read as an EXR environment map: {0}")]
    Read(#[from] ImageError),
    /// The map holds a value that is not a finite number (the first such pixel, x and y).
    #[error("{path}: pixel {x},{y} of the environment map is NaN or infinite: radiance is a finite number", path = .0.display(), x = .1, y = .2)]
    NotFinite(std::path::PathBuf, usize, usize),
    /// The map holds a negative radiance, which no light emits and which would relight
    /// the object darker than unlit (the first such pixel, x and y, its value, and how
    /// many pixels are negative).
    #[error(
        "{path}: pixel {x},{y} of the environment map is negative ({value:e}), {which}: no light is negative; clamp the map's values to 0 or more",
        path = .0.display(), x = .1, y = .2, value = .3,
        which = if *.4 == 1 { "its only negative pixel".to_string() } else { format!("the first of its {} negative pixels", .4) }
    )]
    Negative(std::path::PathBuf, usize, usize, f32, usize),
    /// The map has no pixels.
    #[error("{}: the environment map is empty", .0.display())]
    Empty(std::path::PathBuf),
}

impl EnvMap {
    /// The most pixels an environment map may have (16384 × 8192).
    pub const MAX_PIXELS: usize = 16384 * 8192;

    pub fn read(path: &Path) -> Result<EnvMap, EnvMapError> {
        let (width, height, data) = image_io::read_exr_rgb(path, Self::MAX_PIXELS)?;
        if width == 0 || height == 0 {
            return Err(EnvMapError::Empty(path.to_path_buf()));
        }
        let at = |i: usize| (i % width, i / width);
        if let Some(i) = data.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            let (x, y) = at(i);
            return Err(EnvMapError::NotFinite(path.to_path_buf(), x, y));
        }
        // -0.0 is no light, and is kept.
        let negative = |p: &[f32; 3]| p.iter().any(|&v| v < 0.0);
        if let Some(i) = data.iter().position(negative) {
            let (x, y) = at(i);
            let value = data[i].iter().copied().fold(0.0f32, f32::min);
            return Err(EnvMapError::Negative(path.to_path_buf(), x, y, value, data.iter().filter(|p| negative(p)).count()));
        }
        Ok(EnvMap { width, height, data })
    }

    /// Bilinear lookup, periodic in azimuth, clamped at the poles.
    pub fn sample(&self, theta: f64, phi: f64) -> [f64; 3] {
        let x = phi.rem_euclid(TAU) / TAU * self.width as f64 - 0.5;
        let y = (theta / std::f64::consts::PI * self.height as f64 - 0.5).clamp(0.0, (self.height - 1) as f64);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let xi = |k: f64| (k as i64).rem_euclid(self.width as i64) as usize;
        let yi = |k: f64| (k as usize).min(self.height - 1);
        let at = |xx: usize, yy: usize| self.data[yy * self.width + xx];
        let (a, b, c, d) = (at(xi(x0), yi(y0)), at(xi(x0 + 1.0), yi(y0)), at(xi(x0), yi(y0 + 1.0)), at(xi(x0 + 1.0), yi(y0 + 1.0)));
        std::array::from_fn(|k| {
            let top = f64::from(a[k]) * (1.0 - fx) + f64::from(b[k]) * fx;
            let bottom = f64::from(c[k]) * (1.0 - fx) + f64::from(d[k]) * fx;
            top * (1.0 - fy) + bottom * fy
        })
    }
}

/// The narrowest sliver, in degrees. Its light on the rig's grid is at most 4e-24 per
/// cell (its share of a column times the cell's solid angle), 14 orders above f32's
/// smallest normal, so that its frames keep their precision over samples of any scale
/// the chain is tested at (1e-20 and up); a narrower one would fade to a black frame.
pub const NARROWEST_SLIVER_DEG: f64 = 1e-20;

/// The share of grid column `col`'s azimuths (of `cols` columns from φ = 0) inside a
/// sliver of `width_deg` centred on `azimuth_deg` (|φ − azimuth| < width / 2, wrapping
/// at 360°): the column's mean radiance under the sliver. A sliver narrower than a column,
/// or whose edges cut columns, so lights its exact solid angle. In degrees, in which the
/// rotating sliver's edges (steps of 11.25°) fall exactly on the columns' edges.
pub fn sliver_share(col: usize, cols: usize, azimuth_deg: f64, width_deg: f64) -> f64 {
    if width_deg >= 360.0 {
        return 1.0;
    }
    let step = 360.0 / cols as f64;
    let (start, end) = (col as f64 * step, (col + 1) as f64 * step);
    let centre = azimuth_deg.rem_euclid(360.0);
    let half = width_deg / 2.0;
    // The column's edges as offsets from the sliver's centre, so that a sliver inside the
    // column overlaps it by its exact width: its edges, centre ± half, lost a width below
    // the centre's rounding (1e-15° at 30°) and lit nothing.
    // The sliver lies within [−180°, 540°): the column meets it, a turn before or after.
    let overlap: f64 = [-360.0, 0.0, 360.0]
        .iter()
        .map(|turn| {
            let centre = centre + turn;
            (half.min(end - centre) - (-half).max(start - centre)).max(0.0)
        })
        .sum();
    (overlap / step).min(1.0)
}

/// The (row, column) of the four cell centres around (θ, φ) in radians, each with its
/// bilinear weight (the weights sum to 1). Columns wrap; above the first row's centre and
/// below the last's, the row is clamped, so that only φ is interpolated there.
fn bilinear_cells(grid: &LatLong, theta: f64, phi: f64) -> [((usize, usize), f64); 4] {
    let last = (grid.rows - 1) as f64;
    let u = (theta / grid.delta_theta() - 0.5).clamp(0.0, last);
    let (r0, fr) = (u.floor(), u - u.floor());
    let v = phi / grid.delta_phi() - 0.5;
    let (c0, fc) = (v.floor(), v - v.floor());
    let row = |k: f64| (r0 + k).min(last) as usize;
    let col = |k: f64| (c0 + k).rem_euclid(grid.cols as f64) as usize % grid.cols;
    [
        ((row(0.0), col(0.0)), (1.0 - fr) * (1.0 - fc)),
        ((row(0.0), col(1.0)), (1.0 - fr) * fc),
        ((row(1.0), col(0.0)), fr * (1.0 - fc)),
        ((row(1.0), col(1.0)), fr * fc),
    ]
}

/// An azimuth or a rotation in radians, reduced within one turn first: the reduction is
/// exact (and leaves an angle in [0°, 360°) as it is), where `to_radians` of a huge angle,
/// or its sum with a grid's φ, would lose the angle to rounding.
fn radians_within_one_turn(deg: f64) -> f64 {
    deg.rem_euclid(360.0).to_radians()
}

/// One lighting of the upper hemisphere, angles in degrees; azimuths and rotations of any
/// number of turns.
#[derive(Debug, Clone)]
pub enum Lighting {
    /// A distant light of unit irradiance from zenith angle θ, azimuth φ.
    Directional { theta_deg: f64, phi_deg: f64 },
    /// Radiance 1 from every direction of the hemisphere with |φ − azimuth| < width / 2
    /// (on a grid, each cell's mean: [`sliver_share`]).
    Sliver { azimuth_deg: f64, width_deg: f64 },
    /// The upper hemisphere of a full-sphere environment map, turned about +z.
    Env { map: Arc<EnvMap>, rotation_deg: f64 },
}

/// Sub-samples per cell side when an environment map is resampled onto a grid.
const SUPERSAMPLE: usize = 4;

impl Lighting {
    /// The radiance of each cell of `grid`, per channel. A directional light is shared
    /// among the four cell centres around its direction, bilinearly in (θ, φ), with the
    /// radiances that give unit irradiance, so that relighting reads R interpolated at the
    /// direction; an environment map is averaged over each cell with solid-angle weights.
    pub fn on_grid(&self, grid: &LatLong) -> [Vec<f64>; 3] {
        match self {
            Lighting::Directional { theta_deg, phi_deg } => {
                let mut l = vec![0f64; grid.len()];
                // Unit irradiance: the cells' radiances times their solid angles sum to 1.
                for ((row, col), w) in bilinear_cells(grid, theta_deg.to_radians(), radians_within_one_turn(*phi_deg)) {
                    l[row * grid.cols + col] += w / grid.solid_angle(row);
                }
                [l.clone(), l.clone(), l]
            }
            Lighting::Sliver { azimuth_deg, width_deg } => {
                let share: Vec<f64> = (0..grid.cols).map(|c| sliver_share(c, grid.cols, *azimuth_deg, *width_deg)).collect();
                let l: Vec<f64> = (0..grid.len()).map(|i| share[i % grid.cols]).collect();
                [l.clone(), l.clone(), l]
            }
            Lighting::Env { map, rotation_deg } => environment_on_grid(map, grid, *rotation_deg),
        }
    }

    /// The directions that carry light, each with its radiance × solid angle per channel:
    /// the exact direction for a directional light, else the lit cells of `grid`.
    pub fn weighted_directions(&self, grid: &LatLong) -> Vec<([f64; 3], [f64; 3])> {
        match self {
            Lighting::Directional { theta_deg, phi_deg } => {
                vec![(direction_from_theta_phi(theta_deg.to_radians(), radians_within_one_turn(*phi_deg)), [1.0; 3])]
            }
            Lighting::Sliver { azimuth_deg, width_deg } => (0..grid.cols)
                .map(|c| (c, sliver_share(c, grid.cols, *azimuth_deg, *width_deg)))
                .filter(|&(_, share)| share > 0.0)
                .flat_map(|(c, share)| (0..grid.rows).map(move |r| (grid.direction(r, c), [share * grid.solid_angle(r); 3])))
                .collect(),
            Lighting::Env { map, rotation_deg } => {
                let rot = radians_within_one_turn(*rotation_deg);
                (0..grid.rows)
                    .flat_map(|r| (0..grid.cols).map(move |c| (r, c)))
                    .map(|(r, c)| (grid.direction(r, c), map.sample(grid.theta(r), grid.phi(c) - rot).map(|l| l * grid.solid_angle(r))))
                    .filter(|(_, w)| w.iter().any(|&v| v != 0.0))
                    .collect()
            }
        }
    }
}

/// The map's mean radiance over each cell, weighted by solid angle (sin θ), from
/// SUPERSAMPLE² bilinear samples; any map resolution.
fn environment_on_grid(map: &EnvMap, grid: &LatLong, rotation_deg: f64) -> [Vec<f64>; 3] {
    let mut out = [vec![0f64; grid.len()], vec![0f64; grid.len()], vec![0f64; grid.len()]];
    let rot = radians_within_one_turn(rotation_deg);
    for r in 0..grid.rows {
        for c in 0..grid.cols {
            let (mut sum, mut wsum) = ([0f64; 3], 0f64);
            for i in 0..SUPERSAMPLE {
                for j in 0..SUPERSAMPLE {
                    let theta = (r as f64 + (i as f64 + 0.5) / SUPERSAMPLE as f64) * FRAC_PI_2 / grid.rows as f64;
                    let phi = (c as f64 + (j as f64 + 0.5) / SUPERSAMPLE as f64) * TAU / grid.cols as f64;
                    let w = theta.sin();
                    let v = map.sample(theta, phi - rot);
                    for k in 0..3 {
                        sum[k] += w * v[k];
                    }
                    wsum += w;
                }
            }
            for k in 0..3 {
                out[k][r * grid.cols + c] = sum[k] / wsum;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_column_gets_the_share_of_its_azimuths_inside_the_sliver() {
        // Columns of 45°: the sliver 0° ± 30° covers [0°, 30°) of the first, [330°, 360°) of the last.
        let shares: Vec<f64> = (0..8).map(|c| sliver_share(c, 8, 0.0, 60.0)).collect();
        assert_eq!(shares, [2.0 / 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0 / 3.0]);
        assert_eq!(sliver_share(4, 8, 202.5, 45.0), 1.0);
        assert_eq!(sliver_share(3, 8, 202.5, 45.0), 0.0);
        assert_eq!(sliver_share(2, 8, 100.0, 360.0), 1.0);
    }

    /// A directional light lit the one cell that held its direction, so that relighting read
    /// R up to half a cell away (0.7° on the rig's grid) and a moving light jumped from cell
    /// to cell; now it reads R interpolated at the direction.
    #[test]
    fn a_directional_light_reads_the_grid_interpolated_at_its_direction() {
        let grid = LatLong::RIG;
        // R linear in θ and φ away from φ's seam: bilinear interpolation gives it exactly.
        let r = |row: usize, col: usize| 0.3 + 2.0 * grid.theta(row) + 0.1 * grid.phi(col);
        for (theta_deg, phi_deg) in [(0.0, 0.0), (0.3, 17.0), (12.34, 56.78), (45.0, 100.0), (89.99, 200.5), (90.0, 300.0), (33.3, 359.99), (20.0, -0.3)] {
            let l = &Lighting::Directional { theta_deg, phi_deg }.on_grid(&grid)[0];
            let irradiance: f64 = (0..grid.len()).map(|i| l[i] * grid.solid_angle(i / grid.cols)).sum();
            assert!((irradiance - 1.0).abs() < 1e-12, "dir:{theta_deg}:{phi_deg}: irradiance {irradiance}");
            assert!(l.iter().filter(|&&v| v != 0.0).count() <= 4, "dir:{theta_deg}:{phi_deg}");
            let (theta, phi) = (theta_deg.to_radians(), phi_deg.rem_euclid(360.0).to_radians());
            let inside = (grid.theta(0)..=grid.theta(grid.rows - 1)).contains(&theta) && (grid.phi(0)..=grid.phi(grid.cols - 1)).contains(&phi);
            if inside {
                let relit: f64 = (0..grid.len()).map(|i| l[i] * grid.solid_angle(i / grid.cols) * r(i / grid.cols, i % grid.cols)).sum();
                let expected = 0.3 + 2.0 * theta + 0.1 * phi;
                assert!((relit - expected).abs() < 1e-12, "dir:{theta_deg}:{phi_deg}: {relit} against {expected}");
            }
        }
        // At a cell's centre, that cell alone.
        let l = &Lighting::Directional { theta_deg: grid.theta(10).to_degrees(), phi_deg: grid.phi(20).to_degrees() }.on_grid(&grid)[0];
        let lit: Vec<usize> = (0..grid.len()).filter(|&i| l[i] > 1e-12 * l[10 * grid.cols + 20]).collect();
        assert_eq!(lit, [10 * grid.cols + 20]);
    }

    /// A sliver lit the cells whose centres it held: one narrower than a column lit nothing
    /// or a whole column, and one whose edges cut columns lit up to a column too much or too
    /// little at each edge.
    #[test]
    fn a_sliver_lights_its_exact_solid_angle_whatever_its_width_and_azimuth() {
        let grid = LatLong::RIG;
        for (azimuth_deg, width_deg) in [(0.0, 1.0), (0.7, 0.3), (359.9, 0.5), (33.0, 45.0), (100.3, 7.0), (-725.0, 11.25), (5.0, 359.0), (5.0, 360.0)] {
            let sliver = Lighting::Sliver { azimuth_deg, width_deg };
            let weighted = sliver.weighted_directions(&grid);
            let lit = sliver.on_grid(&grid)[0].iter().filter(|&&v| v > 0.0).count();
            assert_eq!(lit, weighted.len(), "{azimuth_deg}° ± {width_deg}°");
            // Radiance 1 over the sliver: the weights sum to its solid angle, w/360 of 2π.
            let omega: f64 = weighted.iter().map(|(_, w)| w[0]).sum();
            let exact = TAU * width_deg.min(360.0) / 360.0;
            assert!((omega - exact).abs() < 1e-12 * TAU, "{azimuth_deg}° ± {width_deg}°: {omega} against {exact}");
        }
    }

    /// A sliver narrower than its centre's rounding (1e-15° at 30°) lit nothing: its edges,
    /// the centre ± half its width, were the centre.
    #[test]
    fn a_sliver_of_any_width_down_to_1e_minus_20_degrees_lights_its_exact_solid_angle() {
        let grid = LatLong::RIG;
        let edge = 360.0 / grid.cols as f64;
        for width_deg in [1e-20, 1e-15, 1e-9, 1e-3] {
            for azimuth_deg in [30.0, 0.0, 359.999, 7.0 * edge, 1e300] {
                let weighted = Lighting::Sliver { azimuth_deg, width_deg }.weighted_directions(&grid);
                let omega: f64 = weighted.iter().map(|(_, w)| w[0]).sum();
                let exact = TAU * width_deg / 360.0;
                assert!((omega - exact).abs() < 1e-9 * exact, "{azimuth_deg}° ± {width_deg}°: {omega} against {exact}");
            }
        }
    }

    /// A sliver at 1e300° lit the whole hemisphere or nothing, since the grid's φ was lost
    /// in the sum with the azimuth; a directional light's φ lost its angle in `to_radians`.
    #[test]
    fn an_angle_of_many_turns_lights_what_the_same_angle_within_one_turn_lights() {
        let grid = LatLong::RIG;
        let data: Vec<[f32; 3]> = (0..32).map(|i| [i as f32, 0.0, 1.0]).collect();
        let map = Arc::new(EnvMap { width: 8, height: 4, data });
        let env = |rotation_deg: f64| Lighting::Env { map: map.clone(), rotation_deg };
        let cases = [
            (Lighting::Sliver { azimuth_deg: 1e300, width_deg: 20.0 }, Lighting::Sliver { azimuth_deg: 1e300f64.rem_euclid(360.0), width_deg: 20.0 }),
            (Lighting::Sliver { azimuth_deg: -3570.0, width_deg: 20.0 }, Lighting::Sliver { azimuth_deg: 30.0, width_deg: 20.0 }),
            (Lighting::Directional { theta_deg: 40.0, phi_deg: -1e20 }, Lighting::Directional { theta_deg: 40.0, phi_deg: (-1e20f64).rem_euclid(360.0) }),
            (env(-7190.0), env(10.0)),
        ];
        for (many, one) in &cases {
            assert_eq!(many.on_grid(&grid), one.on_grid(&grid), "{many:?}");
            assert_eq!(many.weighted_directions(&grid), one.weighted_directions(&grid), "{many:?}");
            let lit = many.on_grid(&grid)[0].iter().filter(|&&v| v > 0.0).count();
            assert!(lit > 0, "{many:?}: nothing lit");
        }
        let sliver = Lighting::Sliver { azimuth_deg: 1e300, width_deg: 20.0 }.on_grid(&grid);
        assert!(sliver[0].iter().filter(|&&v| v > 0.0).count() < grid.len(), "a sliver lights part of the hemisphere");
    }

    /// A map with a negative texel was relit as a light that darkens; one with a NaN was
    /// refused without saying where.
    #[test]
    fn an_environment_map_with_a_negative_or_non_finite_pixel_is_refused_naming_the_first() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.exr");
        let mut data = vec![[1.0f32, 2.0, 0.5]; 8 * 4];
        data[0] = [-0.0; 3];
        image_io::write_exr(&path, 8, 4, &data).unwrap();
        assert_eq!(EnvMap::read(&path).unwrap().data, data, "-0.0 is no light, not a negative one");
        data[8 * 3 + 1] = [-1.0, 1.0, 1.0];
        image_io::write_exr(&path, 8, 4, &data).unwrap();
        let said = EnvMap::read(&path).unwrap_err().to_string();
        assert!(said.contains("pixel 1,3") && said.contains("its only negative pixel"), "{said}");
        data[8 * 2 + 5] = [1.0, -0.25, 0.5];
        image_io::write_exr(&path, 8, 4, &data).unwrap();
        let said = EnvMap::read(&path).unwrap_err().to_string();
        assert!(said.contains("pixel 5,2") && said.contains("-2.5e-1") && said.contains("the first of its 2 negative pixels"), "{said}");
        data[8 * 3 + 7] = [1.0, 1.0, f32::NAN];
        image_io::write_exr(&path, 8, 4, &data).unwrap();
        let said = EnvMap::read(&path).unwrap_err().to_string();
        assert!(said.contains("pixel 7,3") && said.contains("NaN or infinite"), "{said}");
    }

    #[test]
    fn a_directional_light_has_unit_irradiance_on_any_grid() {
        for grid in [LatLong::RIG, LatLong { cols: 7, rows: 3 }] {
            let l = Lighting::Directional { theta_deg: 40.0, phi_deg: 100.0 }.on_grid(&grid);
            let e: f64 = (0..grid.len()).map(|i| l[0][i] * grid.solid_angle(i / grid.cols)).sum();
            assert!((e - 1.0).abs() < 1e-12, "{grid:?}: {e}");
        }
    }

    #[test]
    fn an_environment_map_turned_by_a_whole_turn_is_unchanged() {
        let data: Vec<[f32; 3]> = (0..32).map(|i| [i as f32, 0.0, 1.0]).collect();
        let map = Arc::new(EnvMap { width: 8, height: 4, data });
        let grid = LatLong { cols: 16, rows: 4 };
        let a = Lighting::Env { map: map.clone(), rotation_deg: 0.0 }.on_grid(&grid);
        let b = Lighting::Env { map, rotation_deg: 360.0 }.on_grid(&grid);
        for (x, y) in a[0].iter().zip(&b[0]) {
            assert!((x - y).abs() < 1e-9);
        }
    }
}
