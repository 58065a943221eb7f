//! Light transport of the world: what each pixel's reflectance function is, and the
//! radiance images that the rig's lights and any other lighting produce.
//!
//! A pixel's reflectance function is R(ω) = f_r(ω, ω_cam) · max(0, n·ω) · V(ω), with V
//! zero where the scene or the camera's body hides direction ω. A light of irradiance E
//! from ω makes radiance R(ω) E: the units in which the controller's samples are stated.

use rayon::prelude::*;
use std::sync::OnceLock;

use crate::brdf::{dot, Rgb};
use crate::config::SimConfig;
use crate::rng::{key, Rng};
use crate::scene::{PixelClass, Scene, View};

/// The brace as it really is: each light's true direction and colour-irradiance.
#[derive(Debug, Clone, PartialEq)]
pub struct Lights {
    /// Unit vectors toward each light, world frame (turntable at 0°).
    pub world_direction: Vec<[f64; 3]>,
    /// Irradiance at full level, per channel.
    pub irradiance: Vec<Rgb>,
}

impl Lights {
    /// Nominal places (DESIGN.md), moved by up to `light_jitter_deg` and with intensities
    /// and colours spread by `intensity_spread`, all from the world's seed.
    pub fn new(config: &SimConfig) -> Lights {
        let n = config.lights;
        let mut world_direction = Vec::new();
        let mut irradiance = Vec::new();
        for i in 0..n {
            let mut rng = Rng::new(key(&[config.seed, 0x0001_1947, u64::from(i)]));
            let beta = ((f64::from(i) + 0.5) * 180.0 / f64::from(n) + config.light_jitter_deg * (2.0 * rng.uniform() - 1.0)).to_radians();
            let side = (config.light_jitter_deg * (2.0 * rng.uniform() - 1.0)).to_radians();
            world_direction.push([beta.cos() * side.cos(), side.sin(), beta.sin() * side.cos()]);
            let gain = 1.0 + config.intensity_spread * (2.0 * rng.uniform() - 1.0);
            let tint: Rgb = std::array::from_fn(|_| 1.0 + 0.5 * config.intensity_spread * (2.0 * rng.uniform() - 1.0));
            irradiance.push(tint.map(|t| config.irradiance * gain * t));
        }
        Lights { world_direction, irradiance }
    }
}

/// Everything that shapes a radiance image, fixed for the life of the world.
#[derive(Debug, Clone)]
pub struct Optics {
    pub scene: Scene,
    pub view: View,
    pub lights: Lights,
    /// cos of the camera body's angular radius.
    cos_blocked: f64,
    /// The view's pixel classes, made on first use: a capture writes them, the ground
    /// truth of a study needs none (it reads the dataset's).
    classes: OnceLock<Vec<PixelClass>>,
}

/// `d` turned by `deg` degrees about +z.
pub fn rotate_z(d: [f64; 3], deg: f64) -> [f64; 3] {
    let (s, c) = deg.to_radians().sin_cos();
    [c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]]
}

impl Optics {
    pub fn new(config: &SimConfig) -> Optics {
        let scene = Scene::preset(config.scene, config.seed);
        let (az, el) = (config.camera_azimuth_deg.to_radians(), config.camera_elevation_deg.to_radians());
        let camera = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
        let view = View::new(&scene, config.width as usize, config.height as usize, camera);
        Optics::with(scene, view, Lights::new(config), config.camera_blocked_radius_deg)
    }

    pub fn with(scene: Scene, view: View, lights: Lights, blocked_radius_deg: f64) -> Optics {
        Optics { scene, view, lights, cos_blocked: blocked_radius_deg.to_radians().cos(), classes: OnceLock::new() }
    }

    /// Each pixel's class, row-major.
    pub fn classes(&self) -> &[PixelClass] {
        self.classes.get_or_init(|| self.view.classes(&self.scene))
    }

    /// [`Optics::classes`], or `None` if `stop` said so before they were made.
    pub fn classes_unless(&self, stop: &(dyn Fn() -> bool + Sync)) -> Option<&[PixelClass]> {
        if let Some(made) = self.classes.get() {
            return Some(made);
        }
        let made = self.view.classes_unless(&self.scene, stop)?;
        Some(self.classes.get_or_init(|| made))
    }

    pub fn pixels(&self) -> usize {
        self.view.surfaces.len()
    }

    /// Whether the camera's body hides direction `d` (object frame) from the object.
    pub fn camera_blocks(&self, d: [f64; 3]) -> bool {
        dot(d, self.view.camera) > self.cos_blocked
    }

    /// R(ω) of pixel `p` for the object-frame direction `d`.
    pub fn reflectance(&self, p: usize, d: [f64; 3]) -> Rgb {
        let Some(s) = &self.view.surfaces[p] else { return [0.0; 3] };
        let cos = dot(s.normal, d);
        if cos <= 0.0 || d[2] <= 0.0 || self.camera_blocks(d) || self.scene.occluded(s.point, d) {
            return [0.0; 3];
        }
        s.material.eval(s.normal, d, self.view.camera).map(|f| f * cos)
    }

    /// The radiance image with the table at `table_deg` and the brace at `levels` (0–255).
    pub fn radiance(&self, table_deg: f64, levels: &[u8]) -> Vec<[f32; 3]> {
        let lit: Vec<([f64; 3], Rgb)> = levels
            .iter()
            .enumerate()
            .filter(|(_, &l)| l > 0)
            .map(|(i, &l)| {
                let scale = f64::from(l) / 255.0;
                // The object turned by table_deg sees the world turned back by it.
                (rotate_z(self.lights.world_direction[i], -table_deg), self.lights.irradiance[i].map(|e| e * scale))
            })
            .collect();
        self.shade(&lit)
    }

    /// The image made by light arriving from each direction `d` with weight `w` (per
    /// channel: irradiance for a light, radiance × solid angle for a cell of the sky):
    /// Σ R(d) w for every pixel.
    pub fn shade(&self, weights: &[([f64; 3], Rgb)]) -> Vec<[f32; 3]> {
        (0..self.pixels())
            .into_par_iter()
            .map(|p| {
                let mut out = [0.0f64; 3];
                for (d, w) in weights {
                    let r = self.reflectance(p, *d);
                    for c in 0..3 {
                        out[c] += r[c] * w[c];
                    }
                }
                out.map(|v| v as f32)
            })
            .collect()
    }
}
