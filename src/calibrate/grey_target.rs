//! Each light's irradiance and colour from a matte grey target: a Lambertian card shows
//! ρ/π E_i (n · l) in every channel, so with the lights' directions and the card's normal
//! known, each light's irradiance per channel follows by least squares. The samples
//! were divided by the config's irradiance, so what is measured is how far each light
//! is from it, relative to the brace's mean (the card's albedo is not known and need not
//! be). Samples where the card is shadowed or barely lit are left out.

/// A rectangle of the image: left, top, width, height in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Target {
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
}

impl std::str::FromStr for Target {
    type Err = String;

    fn from_str(s: &str) -> Result<Target, String> {
        let v: Vec<usize> = s
            .split(',')
            .map(|v| v.trim().parse::<usize>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("a grey target is X,Y,W,H in whole pixels, got `{s}`"))?;
        match v[..] {
            [x, y, w, h] if w > 0 && h > 0 => Ok(Target { x, y, w, h }),
            _ => Err(format!("a grey target is X,Y,W,H in whole pixels with a width and height, got `{s}`")),
        }
    }
}

impl Target {
    /// Its pixels, row-major image indices; `None` if it leaves the image.
    pub fn pixels(&self, width: usize, height: usize) -> Option<Vec<usize>> {
        (self.x + self.w <= width && self.y + self.h <= height)
            .then(|| (self.y..self.y + self.h).flat_map(|y| (self.x..self.x + self.w).map(move |x| y * width + x)).collect())
    }
}

/// A light's measured irradiance.
#[derive(Debug, Clone, Copy)]
pub struct LightIrradiance {
    /// Relative to the brace's mean (1 = the mean light).
    pub irradiance: f64,
    /// Each channel relative to the light's own mean.
    pub colour: [f64; 3],
    /// RMS of the fit's relative residuals over the samples used, and how many.
    pub residual: f64,
    pub samples: usize,
}

/// Samples lit at a grazing angle (n · l below this) are left out: the card's value there
/// is small and most sensitive to the direction's error.
const MIN_COSINE: f64 = 0.15;

/// A sample further than this from its light's fit (relative) is taken as shadowed.
const SHADOW_RESIDUAL: f64 = 0.05;

/// A light is measured from at least this many samples that light the card well.
const MIN_SAMPLES: usize = 4;

/// Why the irradiances could not be measured.
#[derive(Debug, thiserror::Error)]
pub enum TargetError {
    /// No light lights the card well (it is dark in every sample, or outside the image).
    #[error("the grey target shows no light: is it inside the image and lit?")]
    Unlit,
}

/// Fits each light's irradiance and colour: `values[s]` is the target's RGB in sample `s`,
/// lit by light `light[s]` from object-frame direction `direction[s]`, on a card of unit
/// normal `normal`. A light that lights the card well in too few samples (one near the
/// horizon, over a flat card) is `None`; the brace's mean is over the others.
///
/// The normal is given, not fitted: each light sees the card over half a turn only, from
/// its own side of the brace, so a card tilted toward one side and a brace brighter on the
/// other give nearly the same samples, and a fit would trade one for the other. A card
/// lies flat on the turntable: its normal is +z.
pub fn fit(lights: usize, light: &[usize], direction: &[[f64; 3]], values: &[[f64; 3]], normal: [f64; 3]) -> Result<Vec<Option<LightIrradiance>>, TargetError> {
    let grey = |v: &[f64; 3]| (v[0] + v[1] + v[2]) / 3.0;
    let cosine = |s: usize| reflectrig_core::sphere::dot(normal, direction[s]);
    let mut raw = Vec::with_capacity(lights);
    for i in 0..lights {
        let lit = || (0..light.len()).filter(move |&s| light[s] == i && cosine(s) >= MIN_COSINE);
        // A first guess that shadows cannot pull down, whatever share of the samples they
        // darken (the sphere shades the card for half a turn of some lights): the
        // brightest quarter's least ratio, then the samples near it.
        let mut ratios: Vec<f64> = lit().map(|s| grey(&values[s]) / cosine(s)).collect();
        ratios.sort_by(f64::total_cmp);
        let guess = ratios.get(ratios.len() * 3 / 4).copied().unwrap_or(0.0);
        let mut used: Vec<usize> = lit().filter(|&s| (grey(&values[s]) / cosine(s) - guess).abs() <= SHADOW_RESIDUAL * guess).collect();
        let mut e = [0f64; 3];
        for _ in 0..4 {
            if used.len() < MIN_SAMPLES {
                break;
            }
            // E = Σ v c / Σ c² per channel: the one-parameter least squares.
            let cc: f64 = used.iter().map(|&s| cosine(s).powi(2)).sum();
            e = std::array::from_fn(|c| used.iter().map(|&s| values[s][c] * cosine(s)).sum::<f64>() / cc);
            let next: Vec<usize> = lit().filter(|&s| (grey(&values[s]) - grey(&e) * cosine(s)).abs() <= SHADOW_RESIDUAL * grey(&e) * cosine(s)).collect();
            if next == used {
                break;
            }
            used = next;
        }
        let residual =
            (used.iter().map(|&s| ((grey(&values[s]) - grey(&e) * cosine(s)) / (grey(&e) * cosine(s))).powi(2)).sum::<f64>() / used.len().max(1) as f64).sqrt();
        // A light too low to light the card well is not measured.
        raw.push((used.len() >= MIN_SAMPLES).then_some((e, residual, used.len())));
    }
    let measured: Vec<_> = raw.iter().flatten().collect();
    if measured.is_empty() {
        return Err(TargetError::Unlit);
    }
    let mean = measured.iter().map(|(e, ..)| grey(e)).sum::<f64>() / measured.len() as f64;
    if mean.is_nan() || mean <= 0.0 {
        return Err(TargetError::Unlit);
    }
    Ok(raw
        .iter()
        .map(|r| {
            r.map(|(e, residual, samples)| {
                let g = grey(&e);
                LightIrradiance { irradiance: g / mean, colour: e.map(|c| c / g), residual, samples }
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_card_under_known_lights_gives_back_their_irradiances_and_colours_shadows_left_out() {
        let normal = reflectrig_core::sphere::unit([0.1, -0.05, 1.0]).unwrap();
        let truth = [[1.0, 1.0, 1.0], [1.1, 1.05, 1.2], [0.9, 0.95, 0.85]];
        let (mut light, mut direction, mut values) = (Vec::new(), Vec::new(), Vec::new());
        for (i, e) in truth.iter().enumerate() {
            for k in 0..16 {
                let phi = k as f64 * 0.39;
                let el = 0.3 + 0.3 * i as f64;
                let d = [el.cos() * phi.cos(), el.cos() * phi.sin(), el.sin()];
                let c = reflectrig_core::sphere::dot(normal, d);
                // One sample in shadow.
                let shade = if k == 5 { 0.2 } else { 1.0 };
                light.push(i);
                direction.push(d);
                values.push(e.map(|e| 0.16 * e * c * shade));
            }
        }
        let fit = fit(3, &light, &direction, &values, normal).unwrap();
        let mean: f64 = truth.iter().map(|e| e.iter().sum::<f64>() / 3.0).sum::<f64>() / 3.0;
        for (f, e) in fit.iter().flatten().zip(&truth) {
            let g = e.iter().sum::<f64>() / 3.0;
            assert!((f.irradiance - g / mean).abs() < 1e-9, "{f:?}");
            assert!((0..3).all(|c| (f.colour[c] - e[c] / g).abs() < 1e-9), "{f:?}");
            assert_eq!(f.samples, 15);
        }
    }
}
