//! Light directions from a mirror (chrome) sphere: the highlight a light makes on it, found
//! to a fraction of a pixel, and the light the view ray reflects to there. The camera is
//! taken as orthographic, as RTIBuilder takes it: the view ray is the same for every
//! pixel (the simulator's camera is orthographic; a real lens at a distance many times the
//! sphere's size is nearly so).

use reflectrig_core::sphere::CameraFrame;

/// The sphere in the image: centre and radius in pixels (pixel (i, j) covers
/// [i, i + 1) × [j, j + 1), rows from the top).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub x: f64,
    pub y: f64,
    pub r: f64,
}

impl std::str::FromStr for Sphere {
    type Err = String;

    fn from_str(s: &str) -> Result<Sphere, String> {
        let v: Vec<f64> =
            s.split(',').map(|v| v.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| format!("a sphere is X,Y,R in pixels, got `{s}`"))?;
        match v[..] {
            [x, y, r] if x.is_finite() && y.is_finite() && r.is_finite() && r >= 2.0 => Ok(Sphere { x, y, r }),
            _ => Err(format!("a sphere is X,Y,R in pixels with a radius of at least 2, got `{s}`")),
        }
    }
}

impl std::fmt::Display for Sphere {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.2},{:.2},{:.2}", self.x, self.y, self.r)
    }
}

/// How far in from the limb a highlight is still used: beyond it, the sphere is seen so
/// obliquely that a pixel spans too wide a range of normals.
pub const MIN_NORMAL_Z: f64 = 0.34;

/// A highlight must be this many times brighter than the sphere's median to count: an
/// HDR sample makes the peak unambiguous. (A missing light leaves only noise, which a
/// dark sphere's median does not rule out: the caller also compares peaks across samples,
/// [`FAINT`].)
const PEAK_OVER_MEDIAN: f32 = 20.0;

/// A highlight whose peak is under this fraction of the samples' median peak is noise, not
/// a light (one the camera's body hid, say).
pub const FAINT: f32 = 0.05;

/// No diffuse surface shows more than 1/π radiance per unit irradiance (a white one, lit
/// head on); a mirror's highlight shows far more. A peak under twice that is not one.
pub const DIFFUSE_CEILING: f32 = 2.0 / std::f32::consts::PI;

/// Pixels under this fraction of the peak are left out of the centroid.
const CENTROID_FLOOR: f32 = 0.1;

impl Sphere {
    /// The pixels whose centres lie on the sphere, row-major image indices.
    pub fn pixels(&self, width: usize, height: usize) -> Vec<usize> {
        let (x0, x1) = ((self.x - self.r).floor().max(0.0) as usize, ((self.x + self.r).ceil().max(0.0) as usize).min(width));
        let (y0, y1) = ((self.y - self.r).floor().max(0.0) as usize, ((self.y + self.r).ceil().max(0.0) as usize).min(height));
        (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .filter(|&(x, y)| self.normal([x as f64 + 0.5, y as f64 + 0.5]).is_some())
            .map(|(x, y)| y * width + x)
            .collect()
    }

    /// The sphere's normal under image point `at`, in the camera's frame.
    pub fn normal(&self, at: [f64; 2]) -> Option<[f64; 3]> {
        let (nx, ny) = ((at[0] - self.x) / self.r, (self.y - at[1]) / self.r);
        let q = 1.0 - nx * nx - ny * ny;
        (q > 0.0).then(|| [nx, ny, q.sqrt()])
    }

    /// Where on the image the sphere shows a light from camera-frame direction `l`.
    pub fn highlight_of(&self, l: [f64; 3]) -> Option<[f64; 2]> {
        let h = [l[0], l[1], l[2] + 1.0];
        let n = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt();
        (n > 1e-9).then(|| [self.x + self.r * h[0] / n, self.y - self.r * h[1] / n])
    }

    /// The light direction (object frame) whose highlight is at image point `at`: the view
    /// ray reflected about the normal there, or `None` off the sphere or too near its limb.
    pub fn light_at(&self, at: [f64; 2], camera: &CameraFrame) -> Option<[f64; 3]> {
        let n = self.normal(at).filter(|n| n[2] >= MIN_NORMAL_Z)?;
        // l = 2 (n·v) n − v, with v = +z in the camera's frame.
        let l = [2.0 * n[2] * n[0], 2.0 * n[2] * n[1], 2.0 * n[2] * n[2] - 1.0];
        Some(camera.object_from_camera(l))
    }
}

/// The luminance the highlight search ranks pixels by.
pub fn luminance(rgb: &[f32]) -> f32 {
    0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2]
}

/// The highlight in one sample, to a fraction of a pixel: `lum[i]` is the luminance of
/// `pixels[i]`. The brightest pixel, then the centroid around it of what stands above a
/// tenth of its value, each pixel weighted by the area of normals it covers (1 / n_z), so
/// that a lobe symmetric about its normal centres on it; and the peak's value. `None`
/// when there is no clear peak.
pub fn highlight(sphere: &Sphere, width: usize, pixels: &[usize], lum: &[f32]) -> Option<([f64; 2], f32)> {
    let (peak_at, &peak) = lum.iter().enumerate().filter(|(_, v)| v.is_finite()).max_by(|a, b| a.1.total_cmp(b.1))?;
    let mut sorted: Vec<f32> = lum.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let median = sorted[sorted.len() / 2].max(0.0);
    if !(peak > DIFFUSE_CEILING && peak > PEAK_OVER_MEDIAN * median) {
        return None;
    }
    let centre = |p: usize| [(p % width) as f64 + 0.5, (p / width) as f64 + 0.5];
    let at = centre(pixels[peak_at]);
    let reach = (0.25 * sphere.r).max(3.0);
    let floor = CENTROID_FLOOR * peak;
    let (mut sum, mut weight) = ([0f64; 2], 0f64);
    for (&p, &v) in pixels.iter().zip(lum) {
        let c = centre(p);
        if v > floor && (c[0] - at[0]).hypot(c[1] - at[1]) <= reach {
            let Some(n) = sphere.normal(c) else { continue };
            let w = f64::from(v - floor) / n[2].max(0.05);
            sum = [sum[0] + w * c[0], sum[1] + w * c[1]];
            weight += w;
        }
    }
    (weight > 0.0).then(|| ([sum[0] / weight, sum[1] / weight], peak))
}

/// The sphere from the brightest pixel of each sample and the lights' nominal directions
/// (camera frame): the centre and radius that put each highlight where its light would,
/// by least squares over the samples whose brightest pixel agrees, refitted without the
/// rest. For `--mirror-sphere auto`, on a scene where the sphere's highlight is the
/// brightest thing in each sample.
pub fn locate(brightest: &[Option<[f64; 2]>], nominal: &[[f64; 3]]) -> Option<Sphere> {
    // h = c + r (n_x, −n_y) for n the half vector of the light and the view.
    let rows: Vec<([f64; 2], [f64; 2])> = brightest
        .iter()
        .zip(nominal)
        .filter_map(|(b, &l)| {
            let h = [l[0], l[1], l[2] + 1.0];
            let n = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt();
            let half = h.map(|v| v / n);
            (half[2] >= 0.5).then_some(((*b)?, [half[0], -half[1]]))
        })
        .collect();
    let mut keep: Vec<bool> = vec![true; rows.len()];
    let mut sphere = None;
    for _ in 0..4 {
        let used: Vec<&([f64; 2], [f64; 2])> = rows.iter().zip(&keep).filter(|(_, k)| **k).map(|(r, _)| r).collect();
        if used.len() < 8 {
            return None;
        }
        let a = nalgebra::DMatrix::from_fn(2 * used.len(), 3, |i, j| {
            let (_, m) = used[i / 2];
            match (i % 2, j) {
                (0, 0) | (1, 1) => 1.0,
                (axis, 2) => m[axis],
                _ => 0.0,
            }
        });
        let b = nalgebra::DVector::from_fn(2 * used.len(), |i, _| used[i / 2].0[i % 2]);
        let x = a.svd(true, true).solve(&b, 1e-12).ok()?;
        let s = Sphere { x: x[0], y: x[1], r: x[2] };
        if !(s.r.is_finite() && s.r >= 2.0) {
            return None;
        }
        let residuals: Vec<f64> = rows.iter().map(|(p, m)| (p[0] - s.x - s.r * m[0]).hypot(p[1] - s.y - s.r * m[1])).collect();
        let mut sorted = residuals.clone();
        sorted.sort_by(f64::total_cmp);
        let limit = (3.0 * sorted[sorted.len() / 2]).max(1.5);
        keep = residuals.iter().map(|&r| r <= limit).collect();
        sphere = Some(s);
    }
    sphere
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_light_reflects_back_to_its_own_highlight() {
        let sphere = Sphere { x: 40.3, y: 31.7, r: 25.0 };
        let camera = CameraFrame::looking_from(reflectrig_core::sphere::direction_from_az_el(0.0, 35f64.to_radians()));
        for l in [[0.3, 0.2, 0.933], [-0.6, 0.1, 0.794], [0.0, -0.8, 0.6]] {
            let l = reflectrig_core::sphere::unit(l).unwrap();
            let at = sphere.highlight_of(l).unwrap();
            let back = camera.camera_from_object(sphere.light_at(at, &camera).unwrap());
            assert!((0..3).all(|k| (back[k] - l[k]).abs() < 1e-9), "{l:?} → {back:?}");
        }
    }

    #[test]
    fn highlights_at_known_places_locate_the_sphere() {
        let sphere = Sphere { x: 60.25, y: 44.5, r: 30.0 };
        let lights: Vec<[f64; 3]> = (0..200)
            .map(|i| {
                let z = 0.1 + 0.9 * (i as f64 + 0.5) / 200.0;
                let phi = i as f64 * 2.4;
                [(1.0 - z * z).sqrt() * phi.cos(), (1.0 - z * z).sqrt() * phi.sin(), z]
            })
            .collect();
        let mut at: Vec<Option<[f64; 2]>> = lights.iter().map(|&l| sphere.highlight_of(l)).collect();
        // A few brightest pixels elsewhere (something else lit up) are left out.
        at[3] = Some([5.0, 5.0]);
        at[50] = Some([100.0, 2.0]);
        let found = locate(&at, &lights).unwrap();
        assert!((found.x - sphere.x).abs() < 1e-6 && (found.y - sphere.y).abs() < 1e-6 && (found.r - sphere.r).abs() < 1e-6, "{found:?}");
    }
}
