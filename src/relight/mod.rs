//! Relighting a compressed field (paper §5.1): the lighting L on the lat-long grid,
//! weighted by each cell's solid angle and projected with the transpose of the wavelet
//! synthesis, gives coefficients lᵢ such that a pixel's Σ rᵢ lᵢ over all coefficients is the
//! grid's inner product ∫ R L dω exactly; with only the kept rᵢ it is a short sparse dot
//! product. The lighting is projected once per frame and shared by every pixel.

pub mod cut;
pub mod mapped;

use std::path::PathBuf;
use std::sync::Arc;

use rayon::prelude::*;
use reflectrig_core::lighting::{EnvMap, EnvMapError, Lighting, NARROWEST_SLIVER_DEG};

use crate::field::{Field, Values};
use crate::recon::mba::Lattices;
use crate::wavelet::{grid, Kernel};
use reflectrig_core::sphere::LatLong;

#[derive(Debug, thiserror::Error)]
pub enum RelightError {
    /// The `--light` text is none of the forms.
    #[error("`{spec}`: {why}; the forms are dir:THETA:PHI, sliver:AZIMUTH:WIDTH, sliver-anim:FRAMES:WIDTH and env:FILE.exr[:ROTATION] (degrees)")]
    Spec { spec: String, why: String },
    /// The environment map cannot be read.
    #[error(transparent)]
    Env(#[from] EnvMapError),
}

/// What to relight under, as asked for (`--light`), angles in degrees: one lighting or an
/// animation of them. [`LightSpec::frames`] turns it into the core's [`Lighting`]s.
#[derive(Debug, Clone, PartialEq)]
pub enum LightSpec {
    /// A distant light of unit irradiance from zenith angle θ, azimuth φ.
    Directional { theta_deg: f64, phi_deg: f64 },
    /// Radiance 1 from every direction of the hemisphere with |φ − azimuth| < width/2.
    Sliver { azimuth_deg: f64, width_deg: f64 },
    /// `frames` slivers, frame f at azimuth f · 360° / frames (the simulator's
    /// `render --azimuths N`).
    SliverAnimation { frames: usize, width_deg: f64 },
    /// The upper hemisphere of a full-sphere lat-long EXR map, turned about +z.
    Env { path: PathBuf, rotation_deg: f64 },
}

/// The most frames an animation may have.
pub const MAX_FRAMES: usize = 1_000_000;

impl std::str::FromStr for LightSpec {
    type Err = RelightError;

    fn from_str(spec: &str) -> Result<LightSpec, RelightError> {
        let bad = |why: &str| RelightError::Spec { spec: spec.to_string(), why: why.to_string() };
        let number = |s: &str| s.trim().parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| bad(&format!("`{s}` is not a number")));
        if let Some(rest) = spec.strip_prefix("env:") {
            // A file's name may hold colons: a rotation is what follows the last one.
            let (file, rotation_deg) = match rest.rsplit_once(':') {
                Some((file, r)) => (file, number(r).map_err(|_| bad(&format!("the rotation `{r}` is not a number of degrees")))?),
                None => (rest, 0.0),
            };
            if file.is_empty() {
                return Err(bad("no FILE"));
            }
            return Ok(LightSpec::Env { path: PathBuf::from(file), rotation_deg });
        }
        let (kind, rest) = spec.split_once(':').ok_or_else(|| bad("no `:`"))?;
        let parts: Vec<&str> = rest.split(':').collect();
        Ok(match (kind, parts.as_slice()) {
            ("dir", [t, p]) => {
                let theta_deg = number(t)?;
                if !(0.0..=90.0).contains(&theta_deg) {
                    return Err(bad("THETA is a zenith angle from 0 to 90"));
                }
                LightSpec::Directional { theta_deg, phi_deg: number(p)? }
            }
            ("sliver", [a, w]) => LightSpec::Sliver { azimuth_deg: number(a)?, width_deg: width(number(w)?, &bad)? },
            ("sliver-anim", [n, w]) => {
                let frames =
                    n.trim().parse::<usize>().ok().filter(|n| (1..=MAX_FRAMES).contains(n)).ok_or_else(|| bad("FRAMES is a whole number from 1 to 1000000"))?;
                LightSpec::SliverAnimation { frames, width_deg: width(number(w)?, &bad)? }
            }
            _ => return Err(bad("unknown form")),
        })
    }
}

impl LightSpec {
    /// The lighting of each frame (an environment map is read once).
    pub fn lightings(&self) -> Result<Vec<Lighting>, RelightError> {
        Ok(match self {
            LightSpec::Directional { theta_deg, phi_deg } => vec![Lighting::Directional { theta_deg: *theta_deg, phi_deg: *phi_deg }],
            LightSpec::Sliver { azimuth_deg, width_deg } => vec![Lighting::Sliver { azimuth_deg: *azimuth_deg, width_deg: *width_deg }],
            LightSpec::SliverAnimation { frames, width_deg } => {
                (0..*frames).map(|f| Lighting::Sliver { azimuth_deg: f as f64 * 360.0 / *frames as f64, width_deg: *width_deg }).collect()
            }
            LightSpec::Env { path, rotation_deg } => vec![Lighting::Env { map: Arc::new(EnvMap::read(path)?), rotation_deg: *rotation_deg }],
        })
    }

    /// The radiance of each frame on `grid`, per channel.
    pub fn frames(&self, grid: &LatLong) -> Result<Vec<[Vec<f64>; 3]>, RelightError> {
        Ok(self.lightings()?.iter().map(|l| l.on_grid(grid)).collect())
    }
}

/// A sliver's width, as the studies take it ([`sliver_width_is_valid`]).
fn width(v: f64, bad: &dyn Fn(&str) -> RelightError) -> Result<f64, RelightError> {
    if sliver_width_is_valid(v) {
        Ok(v)
    } else {
        Err(bad("WIDTH is in degrees, from 1e-20 to 360"))
    }
}

/// Whether a sliver of `width_deg` can be relit: a width beyond the whole ring (360°) is
/// no sliver's (it would light the ring as 360° does, without a word), and one narrower
/// than [`NARROWEST_SLIVER_DEG`] would relight to a black frame.
pub fn sliver_width_is_valid(width_deg: f64) -> bool {
    (NARROWEST_SLIVER_DEG..=360.0).contains(&width_deg)
}

/// The lighting's coefficients lᵢ per channel: Sᵀ (L · dω).
pub fn project(kernel: Kernel, grid: &LatLong, radiance: &[Vec<f64>; 3]) -> [Vec<f32>; 3] {
    radiance.clone().map(|l| {
        let mut x: Vec<f32> = l.iter().enumerate().map(|(i, v)| (v * grid.solid_angle(i / grid.cols)) as f32).collect();
        grid::synthesis_transposed_2d(kernel, grid, &mut x);
        x
    })
}

/// [`project`] for a field whose pixels may keep MBA lattices (`--method auto`): the
/// wavelet coefficients' lighting, then each lattice control's, the lighting integrated
/// against the control's B-spline on the grid. So a lattice pixel relights exactly as its
/// spline sampled on the grid would.
pub fn project_field(kernel: Kernel, lattice: Option<&Lattices>, grid: &LatLong, radiance: &[Vec<f64>; 3]) -> [Vec<f32>; 3] {
    let mut out = project(kernel, grid, radiance);
    let Some(lattices) = lattice else { return out };
    let mut controls = [vec![0f64; lattices.total()], vec![0f64; lattices.total()], vec![0f64; lattices.total()]];
    for i in 0..grid.len() {
        let (row, col) = (i / grid.cols, i % grid.cols);
        let (d, omega) = (grid.direction(row, col), grid.solid_angle(row));
        for level in 1..=lattices.levels {
            let first = lattices.offset(level);
            for (k, w) in lattices.weights(level, d) {
                for (control, light) in controls.iter_mut().zip(radiance) {
                    control[first + k] += w * light[i] * omega;
                }
            }
        }
    }
    for (o, c) in out.iter_mut().zip(controls) {
        o.extend(c.iter().map(|&v| v as f32));
    }
    out
}

/// Pixels per parallel task of relighting: small enough that a field of one tile (as
/// `study tradeoff` relights a chunk at a time) keeps both cores busy.
const CHUNK: usize = 256;

/// The relit image (RGB per pixel, row-major): Σ rᵢ lᵢ for every pixel of the field.
/// f16 values are widened a pixel at a time into a buffer that stays in L1 (F16C where
/// the CPU has it), so memory is read once, at half the bytes of f32, and the sum is
/// multiplied by the pixel's scale.
pub fn relight(field: &Field, light: &[Vec<f32>; 3]) -> Vec<[f32; 3]> {
    use half::slice::HalfFloatSliceExt;
    let dot = |indices: &[u16], values: &[f32]| -> [f32; 3] {
        let mut acc = [0f32; 3];
        for (&index, v) in indices.iter().zip(values.chunks_exact(3)) {
            let i = index as usize;
            acc[0] += v[0] * light[0][i];
            acc[1] += v[1] * light[1][i];
            acc[2] += v[2] * light[2][i];
        }
        acc
    };
    let mut out = vec![[0f32; 3]; field.pixels()];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(chunk, pixels)| {
        let mut widened: Vec<f32> = Vec::new();
        for (i, px) in pixels.iter_mut().enumerate() {
            let p = chunk * CHUNK + i;
            let (a, b) = (field.offsets[p], field.offsets[p + 1]);
            let indices = &field.indices[a..b];
            *px = match &field.values {
                Values::F32(v) => dot(indices, &v[3 * a..3 * b]),
                Values::F16 { values, scales } => {
                    widened.resize(3 * (b - a), 0.0);
                    values[3 * a..3 * b].convert_to_f32_slice(&mut widened);
                    // The scale after the sum: the light's coefficients times values in
                    // [−1, 1] cannot overflow where the pixel's own would not.
                    dot(indices, &widened).map(|v| v * scales[p])
                }
            };
        }
    });
    out
}

/// Refuses a relit `image` (`width` pixels a row) that f32 could not hold: the lighting's
/// radiance times the field's overflowed (an environment map near f32's largest value,
/// or a bright one on a field of very bright samples), which would otherwise be written
/// as infinities and NaN.
pub fn check_relit(image: &[[f32; 3]], width: usize) -> Result<(), String> {
    match image.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        None => Ok(()),
        Some(i) => Err(format!(
            "pixel {},{} relit beyond f32's range (3.4e38), the lighting's radiance times the field's: the lighting is too bright for this field; scale it down",
            i % width.max(1),
            i / width.max(1)
        )),
    }
}

/// Adds each of a field's specular `lobes` ((image pixel, lobe), as [`Field::lobes`] and
/// [`crate::field::mapped::MappedField::lobes`] hold them) into its pixel of `image`,
/// integrated against `lighting` ([`crate::recon::lobe::relit`], through the half vectors
/// of its directions computed once, [`crate::recon::lobe::HalfVectors`]): exactly for a
/// directional light, on `grid`'s lit cells otherwise.
pub fn add_lobes(image: &mut [[f32; 3]], lobes: &[(usize, crate::recon::lobe::Lobe)], lighting: &Lighting, grid: &LatLong) {
    for ((p, _), v) in lobes.iter().zip(lobe_values(lobes, lighting, grid)) {
        if let Some(px) = image.get_mut(*p) {
            *px = std::array::from_fn(|c| px[c] + v[c]);
        }
    }
}

/// What each of `lobes` adds to its pixel under `lighting`, in their order (see
/// [`add_lobes`]): the values `view`'s page adds on the GPU.
pub fn lobe_values(lobes: &[(usize, crate::recon::lobe::Lobe)], lighting: &Lighting, grid: &LatLong) -> Vec<[f32; 3]> {
    if lobes.is_empty() {
        return Vec::new();
    }
    let weighted = lighting.weighted_directions(grid);
    let halves = crate::recon::lobe::HalfVectors::new(lobes[0].1.view, &weighted);
    lobes.par_iter().map(|(_, lobe)| halves.relit(lobe)).collect()
}

#[cfg(test)]
mod tests {
    use std::str::FromStr;

    use super::*;
    use crate::field::{Compressor, Rule};

    fn field_of(pixels: &[[Vec<f32>; 3]], kernel: Kernel, rule: Rule) -> Field {
        let c = Compressor::new(kernel, LatLong::RIG, rule);
        let mut f = Field::new(pixels.len(), 1, crate::field::file::Precision::F32);
        for p in pixels {
            f.push(&c.compress(p.clone()));
        }
        f
    }

    fn function(grid: &LatLong, f: impl Fn([f64; 3]) -> f64) -> Vec<f32> {
        (0..grid.len()).map(|i| f(grid.direction(i / grid.cols, i % grid.cols)) as f32).collect()
    }

    #[test]
    fn with_every_coefficient_kept_relighting_is_the_grids_inner_product() {
        let grid = LatLong::RIG;
        let r = function(&grid, |d| (3.0 * d[0]).sin().abs() * d[2] + 0.2 * d[1].max(0.0));
        let light = LightSpec::Sliver { azimuth_deg: 33.0, width_deg: 20.0 }.frames(&grid).unwrap().remove(0);
        let want: f64 = (0..grid.len()).map(|i| f64::from(r[i]) * light[0][i] * grid.solid_angle(i / grid.cols)).sum();
        for kernel in Kernel::ALL {
            let field = field_of(&[[r.clone(), r.clone(), r.clone()]], kernel, Rule::Coeffs(grid.len()));
            let got = relight(&field, &project(kernel, &grid, &light))[0][0];
            assert!((f64::from(got) / want - 1.0).abs() < 1e-5, "{kernel:?}: {got} vs {want}");
        }
    }

    #[test]
    fn a_lattice_pixel_relights_as_its_spline_on_the_grid() {
        let grid = LatLong::RIG;
        let lattices = Lattices { start: 2, levels: 6, extent: 1.0 + 1e-9 };
        let light = LightSpec::Sliver { azimuth_deg: 70.0, width_deg: 30.0 }.frames(&grid).unwrap().remove(0);
        let projected = project_field(Kernel::Cdf97, Some(&lattices), &grid, &light);
        for level in [1, 3, 5] {
            let n = lattices.controls(level);
            let controls: Vec<f32> = (0..n).map(|k| 0.5 + ((k * 37) % 17) as f32 / 17.0).collect();
            let first = grid.len() + lattices.offset(level);
            let pixel = crate::field::Sparse {
                indices: (first..first + n).map(|i| i as u16).collect(),
                values: controls.iter().flat_map(|&v| [v, 0.5 * v, 0.0]).collect(),
            };
            let mut field = Field::new(1, 1, crate::field::file::Precision::F32);
            field.push(&pixel);
            let got = relight(&field, &projected)[0];
            let want: f64 = (0..grid.len())
                .map(|i| {
                    let r: f64 = lattices.weights(level, grid.direction(i / grid.cols, i % grid.cols)).iter().map(|&(k, w)| w * f64::from(controls[k])).sum();
                    r * light[0][i] * grid.solid_angle(i / grid.cols)
                })
                .sum();
            assert!((f64::from(got[0]) / want - 1.0).abs() < 1e-5, "level {level}: {} vs {want}", got[0]);
            assert!((f64::from(got[1]) / want - 0.5).abs() < 1e-5 && got[2] == 0.0, "level {level}: {got:?}");
        }
    }

    #[test]
    fn an_f16_field_relights_as_its_f32_twin_within_f16_rounding() {
        let grid = LatLong::RIG;
        let r = function(&grid, |d| 0.3 * d[2] + (8.0 * (d[0] - 0.4)).exp().recip().min(2.0));
        let c = Compressor::new(Kernel::Cdf97, grid, Rule::Coeffs(512));
        let light = project(Kernel::Cdf97, &grid, &LightSpec::Sliver { azimuth_deg: 10.0, width_deg: 40.0 }.frames(&grid).unwrap()[0]);
        let mut images = Vec::new();
        for precision in [crate::field::file::Precision::F32, crate::field::file::Precision::F16] {
            // More pixels than one relighting chunk, so that chunk boundaries are crossed.
            let mut f = Field::new(5000, 1, precision);
            let s = c.compress([r.clone(), r.clone(), r.clone()]);
            for _ in 0..5000 {
                f.push(&s);
            }
            images.push(relight(&f, &light));
        }
        for (a, b) in images[0].iter().zip(&images[1]) {
            assert!((a[0] - b[0]).abs() <= 2e-3 * a[0].abs(), "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn a_lambertian_surface_under_a_unit_sky_gives_its_albedo() {
        let grid = LatLong::RIG;
        let albedo = 0.6;
        let r = function(&grid, |d| albedo / std::f64::consts::PI * d[2]);
        let sky = [vec![1.0; grid.len()], vec![1.0; grid.len()], vec![1.0; grid.len()]];
        for kernel in Kernel::ALL {
            let field = field_of(&[[r.clone(), r.clone(), r.clone()]], kernel, Rule::Coeffs(grid.len()));
            let got = relight(&field, &project(kernel, &grid, &sky))[0];
            for v in got {
                // The midpoint rule in θ over 64 rows: about 1e-4 relative.
                assert!((f64::from(v) / albedo - 1.0).abs() < 5e-4, "{kernel:?}: {v}");
            }
        }
    }

    #[test]
    fn extremes_keep_their_relative_error_and_never_make_nan() {
        let grid = LatLong::RIG;
        let highlight = function(&grid, |d| if d[0] > 0.95 { 1e6 } else { 1e-3 });
        let zeros = vec![0f32; grid.len()];
        let light = LightSpec::SliverAnimation { frames: 8, width_deg: 30.0 }.frames(&grid).unwrap();
        // The relative L2 error of the compressed pixel over all frames (its space-time
        // column), against every coefficient kept.
        let error = |field: &Field, full: &Field, kernel: Kernel, scale: f64| -> f64 {
            let (mut num, mut den) = (0f64, 0f64);
            for frame in &light {
                let scaled = frame.clone().map(|l| l.iter().map(|v| v * scale).collect::<Vec<_>>());
                let p = project(kernel, &grid, &scaled);
                let (a, t) = (relight(field, &p), relight(full, &p)[0][0]);
                assert!(a[0][0].is_finite() && t.is_finite(), "{kernel:?} at {scale}");
                assert_eq!(a[1], [0.0; 3], "{kernel:?}: the zero pixel");
                num += (f64::from(a[0][0]) - f64::from(t)).powi(2);
                den += f64::from(t).powi(2);
            }
            (num / den).sqrt()
        };
        for kernel in Kernel::ALL {
            let field = field_of(
                &[[highlight.clone(), highlight.clone(), highlight.clone()], [zeros.clone(), zeros.clone(), zeros.clone()]],
                kernel,
                Rule::Coeffs(256),
            );
            let full = field_of(&[[highlight.clone(), highlight.clone(), highlight.clone()]], kernel, Rule::Coeffs(grid.len()));
            let e = error(&field, &full, kernel, 1.0);
            for scale in [1e-8, 1e8] {
                let es = error(&field, &full, kernel, scale);
                assert!((es - e).abs() <= 1e-4 * e + 1e-6, "{kernel:?} at {scale}: {es} vs {e}");
            }
        }
    }

    #[test]
    fn an_environment_map_is_resampled_with_solid_angle_weights_and_turned() {
        let dir = tempfile::tempdir().unwrap();
        // A 40 × 20 full-sphere map: radiance 2 for azimuths in [0°, 180°), 0 elsewhere,
        // and nothing from below the horizon, which must not leak in.
        let (w, h) = (40usize, 20usize);
        let map: Vec<[f32; 3]> = (0..w * h).map(|i| if i % w < w / 2 && i / w < h / 2 { [2.0; 3] } else { [0.0; 3] }).collect();
        let path = dir.path().join("sky.exr");
        reflectrig_core::image_io::write_exr(&path, w, h, &map).unwrap();
        let grid = LatLong::RIG;
        for (rotation, lit_col) in [(0.0, 64), (180.0, 192)] {
            let l = LightSpec::from_str(&format!("env:{}:{rotation}", path.display())).unwrap().frames(&grid).unwrap().remove(0);
            assert!((l[0][10 * grid.cols + lit_col] - 2.0).abs() < 1e-9, "rotation {rotation}");
            assert!(l[0][10 * grid.cols + (lit_col + 128) % 256].abs() < 1e-9, "rotation {rotation}");
            // The hemisphere's irradiance on a horizontal surface: half the sky at 2 → 2π/2·… = π.
            let e: f64 = (0..grid.len()).map(|i| l[1][i] * grid.solid_angle(i / grid.cols) * grid.direction(i / grid.cols, i % grid.cols)[2]).sum();
            assert!((e - std::f64::consts::PI).abs() < 0.05, "rotation {rotation}: {e}");
        }
        let missing = LightSpec::from_str("env:/no/such.exr").unwrap().frames(&grid).unwrap_err().to_string();
        assert!(missing.contains("/no/such.exr"), "{missing}");
    }

    #[test]
    fn light_specs_parse_and_bad_ones_say_the_forms() {
        assert_eq!(LightSpec::from_str("dir:30:45").unwrap(), LightSpec::Directional { theta_deg: 30.0, phi_deg: 45.0 });
        assert_eq!(LightSpec::from_str("sliver-anim:32:11.25").unwrap(), LightSpec::SliverAnimation { frames: 32, width_deg: 11.25 });
        assert_eq!(LightSpec::from_str("env:sky.exr:90").unwrap(), LightSpec::Env { path: "sky.exr".into(), rotation_deg: 90.0 });
        assert_eq!(LightSpec::from_str("env:sky.exr").unwrap(), LightSpec::Env { path: "sky.exr".into(), rotation_deg: 0.0 });
        // A map's name may hold colons; the rotation follows the last.
        assert_eq!(LightSpec::from_str("env:maps:2026/sky.exr:45").unwrap(), LightSpec::Env { path: "maps:2026/sky.exr".into(), rotation_deg: 45.0 });
        for bad in ["sliver", "dir:100:0", "sliver:0:-1", "sliver-anim:0:10", "point:1:2", "dir:x:1", "env:", "env::90", "env:sky.exr:east"] {
            let e = LightSpec::from_str(bad).unwrap_err().to_string();
            assert!(e.contains("sliver-anim:FRAMES:WIDTH"), "{bad}: {e}");
        }
    }

    #[test]
    fn sliver_frames_match_the_simulators_azimuths() {
        let grid = LatLong::RIG;
        let frames = LightSpec::SliverAnimation { frames: 32, width_deg: 11.25 }.frames(&grid).unwrap();
        assert_eq!(frames.len(), 32);
        for (f, l) in frames.iter().enumerate() {
            // 11.25° is 8 whole columns of 1.40625°, from 5.625° before f · 11.25°.
            let lit: Vec<usize> = (0..grid.cols).filter(|&c| l[0][c] > 0.0).collect();
            let mut expected: Vec<usize> = (0..8).map(|k| (8 * f + grid.cols - 4 + k) % grid.cols).collect();
            expected.sort();
            assert_eq!(lit, expected, "frame {f}");
            assert!(lit.iter().all(|&c| l[0][c] == 1.0), "frame {f}");
        }
    }
}
