//! The brace from the measured light directions: each light is fixed in the world and the
//! turntable turns the object under it, so sample (step k, light i) sees the light at
//! R_z(−α_k) w_i in the object frame. Per light, the least-squares world direction of its
//! samples' measurements (their mean, turned back by each step's angle); the sphere's
//! centre and radius refined so that every light's measurements agree (a sphere placed
//! or sized wrong bends each light's track away from a fixed direction); and outliers,
//! samples far from their light's fit, named and left out.

use reflectrig_core::sphere::{angle_between, rotate_z, CameraFrame};

use super::mirror_sphere::Sphere;

/// One sample as the fit sees it.
#[derive(Debug, Clone, Copy)]
pub struct Observation {
    pub sample: usize,
    pub light: usize,
    pub table_deg: f64,
    /// The highlight's place in the image.
    pub at: [f64; 2],
}

/// A light's fit.
#[derive(Debug, Clone, Copy)]
pub struct LightFit {
    /// Unit vector toward the light, world frame (table at 0°).
    pub world_direction: [f64; 3],
    /// RMS angle between its samples and the fit, degrees; and how many it used.
    pub residual_deg: f64,
    pub samples: usize,
}

/// The brace's fit.
#[derive(Debug, Clone)]
pub struct BraceFit {
    /// The sphere as refined.
    pub sphere: Sphere,
    pub lights: Vec<LightFit>,
    /// Samples left out as outliers: (sample, its angle from its light's fit in degrees).
    pub outliers: Vec<(usize, f64)>,
    /// Samples with a highlight that every light fit used.
    pub used: usize,
}

/// A sample's residual beyond this many times the median, and beyond the floor, makes it
/// an outlier.
const OUTLIER_TIMES_MEDIAN: f64 = 5.0;
const OUTLIER_FLOOR_DEG: f64 = 0.5;

/// Why the brace could not be fitted.
#[derive(Debug, thiserror::Error)]
pub enum BraceError {
    /// A light has too few samples with a usable highlight.
    #[error("light {light} has {found} samples with a usable highlight on the sphere; a fit needs at least 3")]
    TooFew { light: usize, found: usize },
}

/// Each sample's measured direction under `sphere` (object frame), `None` off the sphere.
fn measured(sphere: &Sphere, camera: &CameraFrame, obs: &[Observation]) -> Vec<Option<[f64; 3]>> {
    obs.iter().map(|o| sphere.light_at(o.at, camera)).collect()
}

/// Per light, the mean of its samples' world directions, normalised.
fn fit_lights(lights: usize, obs: &[Observation], dirs: &[Option<[f64; 3]>], keep: &[bool]) -> Vec<Option<[f64; 3]>> {
    let mut sums = vec![[0f64; 3]; lights];
    for ((o, d), &k) in obs.iter().zip(dirs).zip(keep) {
        if let (Some(d), true) = (d, k) {
            let w = rotate_z(*d, o.table_deg.to_radians());
            sums[o.light] = std::array::from_fn(|c| sums[o.light][c] + w[c]);
        }
    }
    sums.iter().map(|s| reflectrig_core::sphere::unit(*s)).collect()
}

/// The residuals in the image (pixels, two per sample): each highlight against where its
/// light's fit puts it. In the image, not in directions: a consistency of directions
/// alone is met by a sphere so large that every highlight reflects the same direction.
fn residuals(sphere: &Sphere, camera: &CameraFrame, lights: usize, obs: &[Observation], keep: &[bool]) -> Vec<f64> {
    let dirs = measured(sphere, camera, obs);
    let fits = fit_lights(lights, obs, &dirs, keep);
    let mut out = Vec::with_capacity(2 * obs.len());
    for (o, &k) in obs.iter().zip(keep) {
        let model = fits[o.light].and_then(|w| sphere.highlight_of(camera.camera_from_object(rotate_z(w, -o.table_deg.to_radians()))));
        match (model, k) {
            (Some(m), true) => out.extend([o.at[0] - m[0], o.at[1] - m[1]]),
            // Its light has no fit at these parameters: as far as the sphere is wide.
            (None, true) => out.extend([sphere.r; 2]),
            _ => out.extend([0.0; 2]),
        }
    }
    out
}

/// Refines `sphere` by Gauss–Newton on the residuals (numerical Jacobian, SVD steps).
fn refine(mut sphere: Sphere, camera: &CameraFrame, lights: usize, obs: &[Observation], keep: &[bool]) -> Sphere {
    let cost = |s: &Sphere| residuals(s, camera, lights, obs, keep).iter().map(|v| v * v).sum::<f64>();
    for _ in 0..30 {
        let r0 = residuals(&sphere, camera, lights, obs, keep);
        let h = 1e-4;
        let columns: Vec<Vec<f64>> = (0..3)
            .map(|j| {
                let mut s = sphere;
                match j {
                    0 => s.x += h,
                    1 => s.y += h,
                    _ => s.r += h,
                }
                residuals(&s, camera, lights, obs, keep).iter().zip(&r0).map(|(a, b)| (a - b) / h).collect()
            })
            .collect();
        let jac = nalgebra::DMatrix::from_fn(r0.len(), 3, |i, j| columns[j][i]);
        let rhs = nalgebra::DVector::from_fn(r0.len(), |i, _| -r0[i]);
        let Ok(step) = jac.svd(true, true).solve(&rhs, 1e-12) else { break };
        let before: f64 = r0.iter().map(|v| v * v).sum();
        // Halve the step until it helps: the residuals are not linear far from the fit.
        let mut t = 1.0;
        let mut moved = false;
        while t > 1e-3 {
            let s = Sphere { x: sphere.x + t * step[0], y: sphere.y + t * step[1], r: sphere.r + t * step[2] };
            if s.r > 1.0 && cost(&s) < before {
                sphere = s;
                moved = true;
                break;
            }
            t *= 0.5;
        }
        if !moved || (t * step.norm()) < 1e-7 {
            break;
        }
    }
    sphere
}

/// Fits the brace's `lights` lights to the highlights `obs`, from `sphere` as a start.
pub fn fit(sphere: Sphere, camera: &CameraFrame, lights: usize, obs: &[Observation]) -> Result<BraceFit, BraceError> {
    let mut keep: Vec<bool> = measured(&sphere, camera, obs).iter().map(Option::is_some).collect();
    let mut sphere = sphere;
    let mut outliers = Vec::new();
    for _ in 0..3 {
        sphere = refine(sphere, camera, lights, obs, &keep);
        let dirs = measured(&sphere, camera, obs);
        let fits = fit_lights(lights, obs, &dirs, &keep);
        let angles: Vec<Option<f64>> =
            obs.iter().zip(&dirs).map(|(o, d)| Some(angle_between((*d)?, rotate_z(fits[o.light]?, -o.table_deg.to_radians())).to_degrees())).collect();
        let mut sorted: Vec<f64> = angles.iter().zip(&keep).filter_map(|(a, &k)| a.filter(|_| k)).collect();
        sorted.sort_by(f64::total_cmp);
        let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
        let limit = (OUTLIER_TIMES_MEDIAN * median).max(OUTLIER_FLOOR_DEG);
        outliers = obs.iter().zip(&angles).filter_map(|(o, a)| a.filter(|&a| a > limit).map(|a| (o.sample, a))).collect();
        let next: Vec<bool> = angles.iter().map(|a| a.is_some_and(|a| a <= limit)).collect();
        if next == keep {
            break;
        }
        keep = next;
    }
    let dirs = measured(&sphere, camera, obs);
    let fits = fit_lights(lights, obs, &dirs, &keep);
    let mut out = Vec::with_capacity(lights);
    for (light, w) in fits.iter().enumerate() {
        let mine: Vec<f64> = obs
            .iter()
            .zip(&dirs)
            .zip(&keep)
            .filter(|((o, _), &k)| k && o.light == light)
            .filter_map(|((o, d), _)| Some(angle_between((*d)?, rotate_z((*w)?, -o.table_deg.to_radians())).to_degrees()))
            .collect();
        let Some(w) = w.filter(|_| mine.len() >= 3) else { return Err(BraceError::TooFew { light, found: mine.len() }) };
        let rms = (mine.iter().map(|a| a * a).sum::<f64>() / mine.len() as f64).sqrt();
        out.push(LightFit { world_direction: w, residual_deg: rms, samples: mine.len() });
    }
    Ok(BraceFit { sphere, lights: out, outliers, used: keep.iter().filter(|&&k| k).count() })
}
