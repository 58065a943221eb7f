//! Ground truth: the scene rendered directly under any incident lighting, without noise.
//!
//! L_out = ∫ R(ω) L_in(ω) dω over the hemisphere, integrated on a 1024 × 256 lat-long grid
//! with exact cell solid angles, or exactly for a directional light (the rules are the
//! core's `Lighting::weighted_directions`, which relighting shares). Values are in the
//! units of the controller's samples, so relit images compare without any fitted scale.

use reflectrig_core::lighting::Lighting;
use reflectrig_core::sphere::LatLong;

use crate::optics::Optics;

/// The integration grid of the ground truth: 1024 azimuths × 256 zenith angles, four
/// times finer each way than the processing's grid.
pub const GRID: LatLong = LatLong { cols: 1024, rows: 256 };

/// The noise-free radiance image of the scene under `lighting`.
pub fn render(optics: &Optics, lighting: &Lighting) -> Vec<[f32; 3]> {
    // The directions that carry light, with radiance × solid angle: shared by every pixel.
    let weights = lighting.weighted_directions(&GRID);
    optics.shade(&weights)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brdf::Material;
    use crate::optics::Lights;
    use crate::scene::{Object, Scene, Shape, View};
    use reflectrig_core::lighting::EnvMap;

    fn floor_only(albedo: f64, blocked_deg: f64) -> Optics {
        let scene = Scene { objects: vec![Object { shape: Shape::Disk { radius: 1.0 }, material: Material::Lambert { albedo: [albedo; 3] } }] };
        let cam = [0.5f64.cos(), 0.0, 0.5f64.sin()];
        let view = View::new(&scene, 8, 6, cam);
        Optics::with(scene, view, Lights { world_direction: vec![], irradiance: vec![] }, blocked_deg)
    }

    fn sky() -> Lighting {
        Lighting::Env { map: std::sync::Arc::new(EnvMap { width: 8, height: 4, data: vec![[1.0; 3]; 32] }), rotation_deg: 0.0 }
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

    /// Relighting under a directional light from the world's exact R on the rig's grid read
    /// R at the nearest cell's centre: over sim-small's object pixels and these 200
    /// directions, 7.0 % off R at the direction on average (relative L2, the highlights
    /// most). The grid interpolated at the direction (`Lighting::on_grid`) is 3.6 % off.
    #[test]
    fn a_directional_light_on_the_grid_reads_the_exact_reflectance_closer_than_its_nearest_cell() {
        let sim = crate::config::SimConfig::parse(include_str!("../../rig-configs/sim-small.toml")).unwrap().unwrap();
        let optics = Optics::new(&sim);
        let grid = LatLong::RIG;
        let pixels: Vec<usize> = (0..optics.pixels()).filter(|&p| optics.view.surfaces[p].is_some()).collect();
        let mut rng = crate::rng::Rng::new(12345);
        let (mut nearest, mut on_grid) = (0.0, 0.0);
        let directions = 200;
        for _ in 0..directions {
            let (theta_deg, phi_deg) = (5.0 + 75.0 * rng.uniform(), 360.0 * rng.uniform());
            let d = reflectrig_core::sphere::direction_from_theta_phi(theta_deg.to_radians(), phi_deg.to_radians());
            let l = Lighting::Directional { theta_deg, phi_deg }.on_grid(&grid);
            let lit: Vec<usize> = (0..grid.len()).filter(|&i| l[0][i] != 0.0).collect();
            let (row, col) = grid.cell_of(d);
            let (mut off_nearest, mut off_grid, mut norm) = (0.0, 0.0, 0.0);
            for &p in &pixels {
                let exact = optics.reflectance(p, d);
                let at_nearest = optics.reflectance(p, grid.direction(row, col));
                let mut relit = [0.0; 3];
                for &i in &lit {
                    let (r, c) = (i / grid.cols, i % grid.cols);
                    let reflectance = optics.reflectance(p, grid.direction(r, c));
                    for k in 0..3 {
                        relit[k] += l[k][i] * grid.solid_angle(r) * reflectance[k];
                    }
                }
                for k in 0..3 {
                    off_nearest += (at_nearest[k] - exact[k]).powi(2);
                    off_grid += (relit[k] - exact[k]).powi(2);
                    norm += exact[k].powi(2);
                }
            }
            nearest += (off_nearest / norm).sqrt() / f64::from(directions);
            on_grid += (off_grid / norm).sqrt() / f64::from(directions);
        }
        println!("relative L2 from R at the direction, mean of {directions}: nearest cell {:.2} %, on the grid {:.2} %", 100.0 * nearest, 100.0 * on_grid);
        assert!(on_grid < 0.04 && on_grid < 0.65 * nearest, "nearest cell {nearest}, on the grid {on_grid}");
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
        for (p, surface) in optics.view.surfaces.iter().enumerate() {
            if let Some(s) = surface {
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
        reflectrig_core::image_io::write_exr(&path, w, h, &data).unwrap();
        let map = EnvMap::read(&path).unwrap();
        assert_eq!((map.width, map.height), (w, h));
        assert_eq!(map.data, data);
        let optics = floor_only(0.5, 0.0);
        let image = render(&optics, &Lighting::Env { map: std::sync::Arc::new(map), rotation_deg: 0.0 });
        let p = optics.view.surfaces.iter().position(|s| s.is_some()).unwrap();
        // Bilinear blending at the horizon row darkens the last cells a little.
        assert!((f64::from(image[p][1]) - 1.0).abs() < 2e-3, "{:?}", image[p]);
        assert!(EnvMap::read(&dir.path().join("missing.exr")).is_err());
    }
}
