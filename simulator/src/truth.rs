//! Ground truth: the scene rendered directly under any incident lighting, without noise.
//!
//! L_out = ∫ R(ω) L_in(ω) dω over the hemisphere, integrated on a 1024 × 256 lat-long grid
//! with exact cell solid angles, or exactly for a directional light. Values are in the
//! units of the controller's samples, so relit images compare without any fitted scale.

use std::f64::consts::{FRAC_PI_2, TAU};
use std::path::Path;

use crate::optics::Optics;

/// Columns (azimuth) and rows (zenith angle) of the integration grid.
pub const COLS: usize = 1024;
pub const ROWS: usize = 256;

/// A lat-long environment map over the whole sphere: column x at azimuth (x + 0.5)/W · 2π,
/// row y at zenith angle (y + 0.5)/H · π, linear RGB radiance.
#[derive(Debug, Clone)]
pub struct EnvMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<[f32; 3]>,
}

impl EnvMap {
    pub fn read(path: &Path) -> Result<EnvMap, String> {
        use exr::prelude::*;
        let image = read_first_rgba_layer_from_file(
            path,
            |resolution, _| {
                let (w, h) = (resolution.width(), resolution.height());
                (w, h, vec![[0f32; 3]; w * h])
            },
            |(w, _, data), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
                data[pos.y() * *w + pos.x()] = [r, g, b];
            },
        )
        .map_err(|e| format!("{}: cannot read as an EXR environment map: {e}", path.display()))?;
        let (width, height, data) = image.layer_data.channel_data.pixels;
        if data.iter().flatten().any(|v| !v.is_finite()) {
            return Err(format!("{}: the environment map holds NaN or infinite values", path.display()));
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

/// Incident lighting for a ground-truth render, in the object frame.
#[derive(Debug, Clone)]
pub enum Lighting {
    /// A distant light of unit irradiance from zenith angle `theta_deg`, azimuth `phi_deg`.
    Directional { theta_deg: f64, phi_deg: f64 },
    /// Radiance 1 from every hemisphere direction with |φ − azimuth| < width / 2.
    Sliver { azimuth_deg: f64, width_deg: f64 },
    /// The upper hemisphere of a lat-long environment map.
    Env(EnvMap),
}

fn cell_direction(row: usize, col: usize) -> ([f64; 3], f64, f64) {
    let theta = (row as f64 + 0.5) / ROWS as f64 * FRAC_PI_2;
    let phi = (col as f64 + 0.5) / COLS as f64 * TAU;
    ([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()], theta, phi)
}

fn cell_solid_angle(row: usize) -> f64 {
    let dt = FRAC_PI_2 / ROWS as f64;
    let (t0, t1) = (row as f64 * dt, (row + 1) as f64 * dt);
    TAU / COLS as f64 * 2.0 * ((t0 + t1) / 2.0).sin() * ((t1 - t0) / 2.0).sin()
}

/// Whether azimuth `phi` (radians) is inside a sliver.
pub fn in_sliver(phi: f64, azimuth_deg: f64, width_deg: f64) -> bool {
    let diff = (phi.to_degrees() - azimuth_deg + 180.0).rem_euclid(360.0) - 180.0;
    diff.abs() < width_deg / 2.0
}

/// The noise-free radiance image of the scene under `lighting`.
pub fn render(optics: &Optics, lighting: &Lighting) -> Vec<[f32; 3]> {
    // The directions that carry light, with radiance × solid angle: shared by every pixel.
    let weights: Vec<([f64; 3], [f64; 3])> = match lighting {
        Lighting::Directional { theta_deg, phi_deg } => {
            let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
            vec![([t.sin() * p.cos(), t.sin() * p.sin(), t.cos()], [1.0; 3])]
        }
        Lighting::Sliver { azimuth_deg, width_deg } => (0..COLS)
            .filter(|&c| in_sliver(cell_direction(0, c).2, *azimuth_deg, *width_deg))
            .flat_map(|c| (0..ROWS).map(move |r| (cell_direction(r, c).0, [cell_solid_angle(r); 3])))
            .collect(),
        Lighting::Env(map) => (0..ROWS)
            .flat_map(|r| (0..COLS).map(move |c| (r, c)))
            .map(|(r, c)| {
                let (d, theta, phi) = cell_direction(r, c);
                (d, map.sample(theta, phi).map(|l| l * cell_solid_angle(r)))
            })
            .filter(|(_, w)| w.iter().any(|&v| v != 0.0))
            .collect(),
    };
    optics.shade(&weights)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brdf::Material;
    use crate::optics::Lights;
    use crate::scene::{Object, Scene, Shape, View};

    fn floor_only(albedo: f64, blocked_deg: f64) -> Optics {
        let scene = Scene {
            objects: vec![Object { shape: Shape::Disk { radius: 1.0 }, material: Material::Lambert { albedo: [albedo; 3] } }],
        };
        let cam = [0.5f64.cos(), 0.0, 0.5f64.sin()];
        let view = View::new(&scene, 8, 6, cam);
        Optics::with(scene, view, Lights { world_direction: vec![], irradiance: vec![] }, blocked_deg)
    }

    fn sky() -> Lighting {
        Lighting::Env(EnvMap { width: 8, height: 4, data: vec![[1.0; 3]; 32] })
    }

    #[test]
    fn a_white_lambertian_floor_under_a_unit_sky_has_radiance_equal_to_its_albedo() {
        for albedo in [1.0, 0.5] {
            let optics = floor_only(albedo, 0.0);
            let image = render(&optics, &sky());
            for (p, px) in image.iter().enumerate() {
                if optics.view.surfaces[p].is_some() {
                    for v in px {
                        assert!((f64::from(*v) - albedo).abs() < 1e-5, "pixel {p}: {px:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn the_sliver_integrates_to_its_share_of_the_sky() {
        // Lambert floor: ∫ (ρ/π) cos θ over a sliver of width w is ρ · w/360.
        let optics = floor_only(1.0, 0.0);
        let image = render(&optics, &Lighting::Sliver { azimuth_deg: 33.0, width_deg: 45.0 });
        let p = optics.view.surfaces.iter().position(|s| s.is_some()).unwrap();
        assert!((f64::from(image[p][0]) - 45.0 / 360.0).abs() < 1e-3, "{:?}", image[p]);
    }

    #[test]
    fn directions_the_camera_blocks_are_dark_in_every_pixel() {
        let optics = floor_only(0.8, 5.0);
        let cam = optics.view.camera;
        let (theta, phi) = (cam[2].acos().to_degrees(), cam[1].atan2(cam[0]).to_degrees());
        let dark = render(&optics, &Lighting::Directional { theta_deg: theta + 2.0, phi_deg: phi });
        let lit = render(&optics, &Lighting::Directional { theta_deg: theta + 8.0, phi_deg: phi });
        for p in 0..optics.pixels() {
            assert_eq!(dark[p], [0.0; 3]);
            if optics.view.surfaces[p].is_some() {
                assert!(lit[p][0] > 0.0);
            }
        }
    }

    #[test]
    fn a_shadowed_point_gets_no_direct_light() {
        let config_scene = Scene::spheres();
        let cam = [35f64.to_radians().cos(), 0.0, 35f64.to_radians().sin()];
        let view = View::new(&config_scene, 64, 48, cam);
        let optics = Optics::with(config_scene, view, Lights { world_direction: vec![], irradiance: vec![] }, 0.0);
        let overhead = render(&optics, &Lighting::Directional { theta_deg: 0.0, phi_deg: 0.0 });
        let mut shadowed = 0;
        for p in 0..optics.pixels() {
            if let Some(s) = &optics.view.surfaces[p] {
                if optics.scene.occluded(s.point, [0.0, 0.0, 1.0]) {
                    assert_eq!(overhead[p], [0.0; 3], "pixel {p} is in shadow but lit");
                    shadowed += 1;
                }
            }
        }
        assert!(shadowed > 10, "the wing should shadow the floor under it");
    }

    #[test]
    fn an_environment_map_reads_back_from_exr_and_lights_as_it_says() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("env.exr");
        // Upper half radiance 2, lower half 0: a floor sees 2 × albedo.
        let (w, h) = (64, 32);
        let data: Vec<[f32; 3]> = (0..w * h).map(|i| if i / w < h / 2 { [2.0; 3] } else { [0.0; 3] }).collect();
        crate::output::write_exr(&path, w, h, &data).unwrap();
        let map = EnvMap::read(&path).unwrap();
        assert_eq!((map.width, map.height), (w, h));
        assert_eq!(map.data, data);
        let optics = floor_only(0.5, 0.0);
        let image = render(&optics, &Lighting::Env(map));
        let p = optics.view.surfaces.iter().position(|s| s.is_some()).unwrap();
        // Bilinear blending at the horizon row darkens the last cells a little.
        assert!((f64::from(image[p][1]) - 1.0).abs() < 2e-3, "{:?}", image[p]);
        assert!(EnvMap::read(&dir.path().join("missing.exr")).is_err());
    }

    #[test]
    fn the_sliver_test_matches_the_definition() {
        assert!(in_sliver(0.0, 0.0, 11.25));
        assert!(in_sliver(359.0f64.to_radians(), 0.0, 11.25));
        assert!(!in_sliver(6.0f64.to_radians(), 0.0, 11.25));
        assert!(in_sliver(185.0f64.to_radians(), 180.0, 11.25));
    }
}
