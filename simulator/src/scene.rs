//! What stands on the turntable, and what the camera sees of it.
//!
//! Geometry is a handful of analytic primitives (a disk for the turntable, ellipsoids,
//! boxes), so that camera and shadow rays are exact and cheap. The camera stands on the
//! turntable, so in the object frame its view never changes: [`View`] traces it once and
//! keeps, per pixel, the point, normal and material that every later frame shades.

use rayon::prelude::*;

use crate::brdf::{dot, normalize, Material};
use crate::config::ScenePreset;
use crate::rng::{key, Rng};
use reflectrig_core::sphere::CameraFrame;

const EPS: f64 = 1e-9;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// The turntable: a disk in the plane z = 0, centred on the axis.
    Disk { radius: f64 },
    /// An axis-aligned ellipsoid (a sphere when the radii are equal).
    Ellipsoid { centre: [f64; 3], radii: [f64; 3] },
    /// An axis-aligned box.
    Box { min: [f64; 3], max: [f64; 3] },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
}

/// A ray hit: distance along the ray and the outward unit normal there.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub normal: [f64; 3],
}

impl Shape {
    pub fn intersect(&self, o: [f64; 3], d: [f64; 3]) -> Option<Hit> {
        match *self {
            Shape::Disk { radius } => {
                if d[2].abs() < EPS {
                    return None;
                }
                let t = -o[2] / d[2];
                let (x, y) = (o[0] + t * d[0], o[1] + t * d[1]);
                (t > EPS && x * x + y * y <= radius * radius).then(|| Hit { t, normal: [0.0, 0.0, if d[2] < 0.0 { 1.0 } else { -1.0 }] })
            }
            Shape::Ellipsoid { centre, radii } => {
                // In coordinates scaled by 1/radii the ellipsoid is the unit sphere.
                let oc = [(o[0] - centre[0]) / radii[0], (o[1] - centre[1]) / radii[1], (o[2] - centre[2]) / radii[2]];
                let ds = [d[0] / radii[0], d[1] / radii[1], d[2] / radii[2]];
                let a = dot(ds, ds);
                let b = dot(oc, ds);
                let c = dot(oc, oc) - 1.0;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                // Stable roots: no cancellation when b and sq are close.
                let q = -b - b.signum() * sq;
                let (t0, t1) = if q == 0.0 { (0.0, 0.0) } else { (q / a, c / q) };
                let (near, far) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
                let t = if near > EPS {
                    near
                } else if far > EPS {
                    far
                } else {
                    return None;
                };
                let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                let g = [(p[0] - centre[0]) / (radii[0] * radii[0]), (p[1] - centre[1]) / (radii[1] * radii[1]), (p[2] - centre[2]) / (radii[2] * radii[2])];
                Some(Hit { t, normal: normalize(g) })
            }
            Shape::Box { min, max } => {
                let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
                let (mut axis_near, mut axis_far) = (0, 0);
                for k in 0..3 {
                    if d[k].abs() < EPS {
                        if o[k] < min[k] || o[k] > max[k] {
                            return None;
                        }
                        continue;
                    }
                    let (mut ta, mut tb) = ((min[k] - o[k]) / d[k], (max[k] - o[k]) / d[k]);
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    if ta > t_near {
                        t_near = ta;
                        axis_near = k;
                    }
                    if tb < t_far {
                        t_far = tb;
                        axis_far = k;
                    }
                }
                if t_near > t_far || t_far <= EPS {
                    return None;
                }
                let (t, axis) = if t_near > EPS { (t_near, axis_near) } else { (t_far, axis_far) };
                let mut normal = [0.0; 3];
                normal[axis] = -d[axis].signum();
                if t_near <= EPS {
                    normal[axis] = d[axis].signum();
                }
                Some(Hit { t, normal })
            }
        }
    }
}

/// The objects on the turntable.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub objects: Vec<Object>,
}

/// Radius of the turntable disk.
pub const TABLE_RADIUS: f64 = 1.0;

impl Scene {
    pub fn preset(preset: ScenePreset, seed: u64) -> Scene {
        match preset {
            ScenePreset::Spheres => Scene::spheres(),
            ScenePreset::Stones => Scene::stones(seed),
            ScenePreset::Calibration => Scene::calibration(),
        }
    }

    /// The chrome sphere of [`Scene::calibration`]: centre and radius.
    pub const CHROME_SPHERE: ([f64; 3], f64) = ([0.0, 0.4, 0.36], 0.36);
    /// The grey card of [`Scene::calibration`]: its corners, lowest and highest, and albedo.
    pub const GREY_CARD: ([f64; 3], [f64; 3], f64) = ([-0.25, -0.8, 0.0], [0.25, -0.25, 0.01], 0.5);

    /// A chrome sphere (a near-mirror, whose highlight spans a few pixels as a real light
    /// of finite size makes it) and a flat matte grey card beside it, on a dark floor: a
    /// light's highlight on the sphere gives its direction, the card its irradiance and
    /// colour. From the camera on +x, the sphere is on the image's right, the card on its
    /// left.
    pub fn calibration() -> Scene {
        let (centre, radius) = Scene::CHROME_SPHERE;
        let (min, max, grey) = Scene::GREY_CARD;
        Scene {
            objects: vec![
                Object { shape: Shape::Disk { radius: TABLE_RADIUS }, material: Material::Lambert { albedo: [0.03; 3] } },
                Object {
                    shape: Shape::Ellipsoid { centre, radii: [radius; 3] },
                    material: Material::Microfacet { diffuse: [0.0; 3], f0: [0.9; 3], alpha: 0.08 },
                },
                Object { shape: Shape::Box { min, max }, material: Material::Lambert { albedo: [grey; 3] } },
            ],
        }
    }

    /// A diffuse floor with a diffuse, a glossy and a sharp specular sphere, and a thin
    /// raised wing on two posts whose shadow falls across the floor under it.
    pub fn spheres() -> Scene {
        let floor = Material::Lambert { albedo: [0.55, 0.55, 0.5] };
        let diffuse = Material::Lambert { albedo: [0.75, 0.35, 0.2] };
        let glossy = Material::Microfacet { diffuse: [0.25, 0.4, 0.6], f0: [0.04; 3], alpha: 0.2 };
        let mirror = Material::Microfacet { diffuse: [0.0; 3], f0: [0.95, 0.93, 0.88], alpha: 0.04 };
        let wing = Material::Lambert { albedo: [0.3, 0.6, 0.3] };
        let sphere = |c: [f64; 3], r: f64, m| Object { shape: Shape::Ellipsoid { centre: c, radii: [r; 3] }, material: m };
        let block = |min, max, m| Object { shape: Shape::Box { min, max }, material: m };
        Scene {
            objects: vec![
                Object { shape: Shape::Disk { radius: TABLE_RADIUS }, material: floor },
                sphere([-0.35, -0.45, 0.22], 0.22, diffuse),
                sphere([0.2, -0.45, 0.2], 0.2, glossy),
                sphere([0.35, 0.05, 0.18], 0.18, mirror),
                // The wing: a thin plate 0.3 above the floor, on two posts.
                block([-0.55, 0.15, 0.28], [0.05, 0.6, 0.31], wing),
                block([-0.5, 0.35, 0.0], [-0.46, 0.39, 0.28], wing),
                block([-0.01, 0.35, 0.0], [0.03, 0.39, 0.28], wing),
            ],
        }
    }

    /// A bed of stones, partly sunk into the table: a height field with deep crevices and
    /// strong self-shadowing. Placement comes from `seed`.
    pub fn stones(seed: u64) -> Scene {
        let mut objects = vec![Object { shape: Shape::Disk { radius: TABLE_RADIUS }, material: Material::Lambert { albedo: [0.35, 0.32, 0.3] } }];
        let mut rng = Rng::new(key(&[seed, 0x570_4E5]));
        let mut placed: Vec<([f64; 3], f64)> = Vec::new();
        let mut tries = 0;
        while placed.len() < 70 && tries < 20000 {
            tries += 1;
            let r = 0.07 + 0.09 * rng.uniform();
            let (x, y) = (1.8 * rng.uniform() - 0.9, 1.8 * rng.uniform() - 0.9);
            if x * x + y * y > (TABLE_RADIUS - 0.5 * r).powi(2) {
                continue;
            }
            // Packed tight, overlapping a little: deep crevices between rounded tops.
            if placed.iter().any(|(c, rc)| ((c[0] - x).powi(2) + (c[1] - y).powi(2)).sqrt() < 0.8 * (r + rc)) {
                continue;
            }
            let height = r * (0.45 + 0.4 * rng.uniform());
            // Sunk so that only the top of each stone shows above the bed.
            let centre = [x, y, -height * (0.1 + 0.3 * rng.uniform())];
            let radii = [r * (0.9 + 0.25 * rng.uniform()), r * (0.9 + 0.25 * rng.uniform()), height];
            let grey = 0.3 + 0.45 * rng.uniform();
            let tint = [grey * (0.95 + 0.1 * rng.uniform()), grey, grey * (0.85 + 0.1 * rng.uniform())];
            objects.push(Object { shape: Shape::Ellipsoid { centre, radii }, material: Material::Lambert { albedo: tint } });
            placed.push((centre, r));
        }
        Scene { objects }
    }

    /// The nearest hit along a ray, with the index of the object hit.
    pub fn intersect(&self, o: [f64; 3], d: [f64; 3]) -> Option<(usize, Hit)> {
        let mut best: Option<(usize, Hit)> = None;
        for (i, obj) in self.objects.iter().enumerate() {
            if let Some(hit) = obj.shape.intersect(o, d) {
                if best.is_none_or(|(_, b)| hit.t < b.t) {
                    best = Some((i, hit));
                }
            }
        }
        best
    }

    /// Whether anything blocks the ray from `p` toward direction `d`.
    pub fn occluded(&self, p: [f64; 3], d: [f64; 3]) -> bool {
        self.objects.iter().any(|obj| obj.shape.intersect(p, d).is_some())
    }
}

/// Pixel classes for evaluation, as stored in `classes.png` (grey levels in brackets).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelClass {
    /// No object: the ray misses the turntable and all on it (0).
    Background,
    /// Diffuse and lit from the whole hemisphere above it (85).
    Diffuse,
    /// Diffuse with self-shadowing: part of its hemisphere is blocked by the scene (170).
    Shadowed,
    /// Glossy or specular (255).
    Specular,
}

impl PixelClass {
    pub fn grey(self) -> u8 {
        match self {
            PixelClass::Background => 0,
            PixelClass::Diffuse => 85,
            PixelClass::Shadowed => 170,
            PixelClass::Specular => 255,
        }
    }
}

/// What one pixel sees.
#[derive(Debug, Clone, Copy)]
pub struct Surface {
    /// Offset off the surface along the normal, so that shadow rays do not hit it.
    pub point: [f64; 3],
    pub normal: [f64; 3],
    pub material: Material,
}

/// The camera's fixed view of the scene: an orthographic camera on the turntable.
#[derive(Debug, Clone)]
pub struct View {
    pub width: usize,
    pub height: usize,
    /// Unit vector from the object toward the camera.
    pub camera: [f64; 3],
    /// Row-major, `None` for background.
    pub surfaces: Vec<Option<Surface>>,
}

/// Width of the orthographic view, in scene units (the turntable is 2 across).
const VIEW_WIDTH: f64 = 2.2;

impl View {
    pub fn new(scene: &Scene, width: usize, height: usize, camera: [f64; 3]) -> View {
        let camera = normalize(camera);
        // The frame the controller's exports assume: one definition for both.
        let CameraFrame { right, up, .. } = CameraFrame::looking_from(camera);
        let view_height = VIEW_WIDTH * height as f64 / width as f64;
        let dir = camera.map(|c| -c);
        let mut surfaces = Vec::with_capacity(width * height);
        for py in 0..height {
            for px in 0..width {
                let u = ((px as f64 + 0.5) / width as f64 - 0.5) * VIEW_WIDTH;
                let v = (0.5 - (py as f64 + 0.5) / height as f64) * view_height;
                let o: [f64; 3] = std::array::from_fn(|k| 10.0 * camera[k] + u * right[k] + v * up[k]);
                surfaces.push(scene.intersect(o, dir).map(|(i, hit)| {
                    let p: [f64; 3] = std::array::from_fn(|k| o[k] + hit.t * dir[k]);
                    Surface { point: std::array::from_fn(|k| p[k] + 1e-6 * hit.normal[k]), normal: hit.normal, material: scene.objects[i].material }
                }));
            }
        }
        View { width, height, camera, surfaces }
    }

    /// Each pixel's class, row-major. Some 2,300 shadow rays a diffuse pixel: seconds for
    /// a large view, so the world makes them only when asked ([`crate::optics::Optics::classes`]).
    pub fn classes(&self, scene: &Scene) -> Vec<PixelClass> {
        self.classes_unless(scene, &|| false).unwrap_or_default()
    }

    /// [`View::classes`], or `None` once `stop` says so: it is asked before each row, so
    /// that a capture told to stop does not wait seconds for a mask it will not write.
    pub fn classes_unless(&self, scene: &Scene, stop: &(dyn Fn() -> bool + Sync)) -> Option<Vec<PixelClass>> {
        let rows: Option<Vec<Vec<PixelClass>>> =
            self.surfaces.par_chunks(self.width.max(1)).map(|row| (!stop()).then(|| row.iter().map(|s| classify(scene, s.as_ref())).collect())).collect();
        rows.map(|rows| rows.concat())
    }
}

/// A diffuse pixel counts as shadowed when the scene blocks more than this fraction of
/// its cosine-weighted hemisphere. Open floor on the `spheres` table loses 3–9 % to the
/// spheres low on its horizon; floor under the wing loses over half.
const SHADOWED_FRACTION: f64 = 0.1;

fn classify(scene: &Scene, surface: Option<&Surface>) -> PixelClass {
    let Some(s) = surface else { return PixelClass::Background };
    if s.material.is_glossy() {
        return PixelClass::Specular;
    }
    let (rows, cols) = (24, 96);
    let (mut blocked, mut total) = (0.0, 0.0);
    for r in 0..rows {
        let theta = (r as f64 + 0.5) / rows as f64 * std::f64::consts::FRAC_PI_2;
        for c in 0..cols {
            let phi = (c as f64 + 0.5) / cols as f64 * std::f64::consts::TAU;
            let d = [theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()];
            let cos = dot(d, s.normal);
            if cos <= 0.0 {
                continue;
            }
            let w = cos * theta.sin();
            total += w;
            if scene.occluded(s.point, d) {
                blocked += w;
            }
        }
    }
    if total > 0.0 && blocked / total > SHADOWED_FRACTION {
        PixelClass::Shadowed
    } else {
        PixelClass::Diffuse
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_each_shape_where_geometry_says() {
        let down = [0.0, 0.0, -1.0];
        let disk = Shape::Disk { radius: 1.0 };
        let hit = disk.intersect([0.5, 0.0, 2.0], down).unwrap();
        assert!((hit.t - 2.0).abs() < 1e-12 && hit.normal == [0.0, 0.0, 1.0]);
        assert!(disk.intersect([1.5, 0.0, 2.0], down).is_none());

        let ball = Shape::Ellipsoid { centre: [0.0, 0.0, 1.0], radii: [0.5; 3] };
        let hit = ball.intersect([0.0, 0.0, 3.0], down).unwrap();
        assert!((hit.t - 1.5).abs() < 1e-12);
        assert!((hit.normal[2] - 1.0).abs() < 1e-12);
        let squashed = Shape::Ellipsoid { centre: [0.0; 3], radii: [1.0, 1.0, 0.25] };
        assert!((squashed.intersect([0.0, 0.0, 3.0], down).unwrap().t - 2.75).abs() < 1e-12);

        let block = Shape::Box { min: [-1.0, -1.0, 0.0], max: [1.0, 1.0, 0.5] };
        let hit = block.intersect([0.0, 0.0, 3.0], down).unwrap();
        assert!((hit.t - 2.5).abs() < 1e-12 && hit.normal == [0.0, 0.0, 1.0]);
        let side = block.intersect([5.0, 0.0, 0.25], [-1.0, 0.0, 0.0]).unwrap();
        assert!((side.t - 4.0).abs() < 1e-12 && side.normal == [1.0, 0.0, 0.0]);
        assert!(block.intersect([5.0, 0.0, 0.75], [-1.0, 0.0, 0.0]).is_none());
    }

    #[test]
    fn classifying_stops_when_told_and_otherwise_gives_the_same_classes() {
        let scene = Scene::spheres();
        let cam = [35f64.to_radians().cos(), 0.0, 35f64.to_radians().sin()];
        let view = View::new(&scene, 37, 23, cam);
        assert_eq!(view.classes_unless(&scene, &|| false), Some(view.classes(&scene)));
        assert_eq!(view.classes_unless(&scene, &|| true), None);
        // Told to stop part-way: no partial mask.
        let rows = std::sync::atomic::AtomicUsize::new(0);
        let stop = || rows.fetch_add(1, std::sync::atomic::Ordering::SeqCst) >= 5;
        assert_eq!(view.classes_unless(&scene, &stop), None);
    }

    #[test]
    fn the_spheres_scene_has_every_pixel_class() {
        let scene = Scene::spheres();
        let cam = [35f64.to_radians().cos(), 0.0, 35f64.to_radians().sin()];
        let view = View::new(&scene, 96, 72, cam);
        for class in [PixelClass::Background, PixelClass::Diffuse, PixelClass::Shadowed, PixelClass::Specular] {
            let n = view.classes(&scene).iter().filter(|&&c| c == class).count();
            assert!(n > 20, "{class:?}: only {n} pixels");
        }
    }

    #[test]
    fn the_floor_under_the_wing_is_shadowed() {
        let scene = Scene::spheres();
        let p = [-0.25, 0.3, 1e-6];
        assert!(scene.occluded(p, [0.0, 0.0, 1.0]));
        assert!(!scene.occluded([0.8, -0.2, 1e-6], [0.0, 0.0, 1.0]));
    }

    #[test]
    fn stones_are_placed_the_same_for_the_same_seed() {
        assert_eq!(Scene::stones(3), Scene::stones(3));
        assert_ne!(Scene::stones(3), Scene::stones(4));
        assert!(Scene::stones(3).objects.len() > 20);
    }
}
