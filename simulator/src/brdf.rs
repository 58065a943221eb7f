//! Reflectance models of the world: Lambert, and a microfacet model (GGX distribution,
//! separable Smith masking-shadowing, Schlick Fresnel) with an optional Lambertian base.
//! Both are reciprocal, and with the parameters of the scenes they conserve energy
//! (directional albedo ≤ 1); the tests check both.

pub type Rgb = [f64; 3];

pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = dot(a, a).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    /// Ideal diffuse reflector of the given albedo.
    Lambert { albedo: Rgb },
    /// GGX microfacets of roughness `alpha` (α = perceptual roughness²) over a Lambertian
    /// base of albedo `diffuse`, scaled by (1 − F0) so that the sum stays within energy.
    Microfacet { diffuse: Rgb, f0: Rgb, alpha: f64 },
}

impl Material {
    /// Whether the evaluation counts this material as glossy or specular.
    pub fn is_glossy(&self) -> bool {
        matches!(self, Material::Microfacet { .. })
    }

    /// f_r(ω_i, ω_o) at a surface of normal `n`, all unit vectors pointing away from it.
    /// Zero when either direction is below the surface.
    pub fn eval(&self, n: [f64; 3], wi: [f64; 3], wo: [f64; 3]) -> Rgb {
        let (ci, co) = (dot(n, wi), dot(n, wo));
        if ci <= 0.0 || co <= 0.0 {
            return [0.0; 3];
        }
        match *self {
            Material::Lambert { albedo } => albedo.map(|a| a / std::f64::consts::PI),
            Material::Microfacet { diffuse, f0, alpha } => {
                let h = normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
                let ch = dot(n, h).max(0.0);
                let a2 = alpha * alpha;
                let d_denom = ch * ch * (a2 - 1.0) + 1.0;
                let d = a2 / (std::f64::consts::PI * d_denom * d_denom);
                let g1 = |c: f64| 2.0 * c / (c + (a2 + (1.0 - a2) * c * c).sqrt());
                let g = g1(ci) * g1(co);
                let schlick = (1.0 - dot(h, wi).clamp(0.0, 1.0)).powi(5);
                let spec = d * g / (4.0 * ci * co);
                let mut out = [0.0; 3];
                for c in 0..3 {
                    let fresnel = f0[c] + (1.0 - f0[c]) * schlick;
                    out[c] = diffuse[c] * (1.0 - f0[c]) / std::f64::consts::PI + fresnel * spec;
                }
                out
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, TAU};

    fn dir(theta: f64, phi: f64) -> [f64; 3] {
        [theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()]
    }

    fn materials() -> [Material; 3] {
        [
            Material::Lambert { albedo: [0.8, 0.5, 0.2] },
            Material::Microfacet { diffuse: [0.4, 0.4, 0.5], f0: [0.04; 3], alpha: 0.25 },
            Material::Microfacet { diffuse: [0.0; 3], f0: [0.95, 0.64, 0.54], alpha: 0.05 },
        ]
    }

    #[test]
    fn every_material_is_reciprocal() {
        let n = [0.0, 0.0, 1.0];
        for m in materials() {
            for (a, b) in [((0.3, 0.1), (1.1, 2.0)), ((1.4, 0.0), (0.2, 3.0)), ((0.05, 1.0), (0.06, 4.2))] {
                let (wi, wo) = (dir(a.0, a.1), dir(b.0, b.1));
                let (f, g) = (m.eval(n, wi, wo), m.eval(n, wo, wi));
                for c in 0..3 {
                    assert!((f[c] - g[c]).abs() <= 1e-12 * f[c].abs().max(1.0), "{m:?}: {f:?} vs {g:?}");
                }
            }
        }
    }

    #[test]
    fn no_material_reflects_more_than_it_receives() {
        let n = [0.0, 0.0, 1.0];
        // Fine grid near the pole, where the sharp lobe is, and far from it.
        let (rows, cols) = (2000, 400);
        for m in materials() {
            for theta_o in [0.0, 0.5, 1.0, 1.3, 1.5] {
                let wo = dir(theta_o, 0.0);
                let mut albedo = [0.0; 3];
                for r in 0..rows {
                    let t0 = r as f64 / rows as f64 * FRAC_PI_2;
                    let t1 = (r + 1) as f64 / rows as f64 * FRAC_PI_2;
                    let omega = (t0.cos() - t1.cos()) * TAU / cols as f64;
                    for c in 0..cols {
                        let wi = dir(0.5 * (t0 + t1), (c as f64 + 0.5) / cols as f64 * TAU);
                        let f = m.eval(n, wi, wo);
                        for k in 0..3 {
                            albedo[k] += f[k] * wi[2] * omega;
                        }
                    }
                }
                for a in albedo {
                    assert!(a <= 1.0 + 1e-3, "{m:?} at θo={theta_o}: albedo {albedo:?}");
                }
                if let Material::Lambert { albedo: rho } = m {
                    for k in 0..3 {
                        assert!((albedo[k] - rho[k]).abs() < 1e-4);
                    }
                }
            }
        }
    }

    #[test]
    fn nothing_is_reflected_from_below_the_surface() {
        let n = [0.0, 0.0, 1.0];
        for m in materials() {
            assert_eq!(m.eval(n, dir(1.7, 0.0), dir(0.3, 0.0)), [0.0; 3]);
            assert_eq!(m.eval(n, dir(0.3, 0.0), dir(2.0, 1.0)), [0.0; 3]);
        }
    }
}
