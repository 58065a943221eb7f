//! E_avg (paper eq. 3): reconstruct each pixel from a subset of its samples (the 320 regular
//! ones), evaluate at every captured direction, and compare with what was captured:
//! E² = Σᵢ ‖sᵢ − R(ωᵢ)‖² / Σᵢ ‖sᵢ‖², over the pixel's valid samples and its three channels.
//! E_avg of a pixel set is the mean of E over its pixels (pixels that saw no light at all
//! have no relative error and are left out).

use std::time::Instant;

use serde::Serialize;

use crate::recon::lobe;
use crate::recon::tile::{apply_tiles, SampleStack};
use crate::recon::{Operator, ReconError, Reconstruction, Target};

/// The pixel classes of the simulator's mask, by grey level, besides `all`.
pub const CLASSES: [(&str, u8); 3] = [("diffuse", 85), ("shadowed", 170), ("specular", 255)];

/// One line of the report.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub method: String,
    pub class: String,
    pub e_avg: f64,
    /// Pixels the mean is over.
    pub pixels: usize,
    /// Time to build the method's operator and reconstruct every pixel at every captured
    /// direction.
    pub seconds: f64,
}

/// E of every pixel of `stack` (None: no light), how many pixels needed their own operator,
/// and the time the reconstruction took.
pub fn pixel_errors(method: &dyn Reconstruction, stack: &SampleStack, subset: &[usize]) -> Result<(Vec<Option<f64>>, usize, f64), ReconError> {
    let start = Instant::now();
    let shared = operator(method, &stack.directions, subset)?;
    let (errors, fallbacks, _) = pixel_errors_with(method, shared.as_ref(), stack, subset, None)?;
    Ok((errors, fallbacks, start.elapsed().as_secs_f64()))
}

/// The shared operator of [`pixel_errors`]: from the `subset` of `directions` to all of
/// them. The same for every band of a dataset, so `eval` builds it once per method.
pub fn operator(method: &dyn Reconstruction, directions: &[[f64; 3]], subset: &[usize]) -> Result<Box<dyn Operator>, ReconError> {
    let from: Vec<[f64; 3]> = subset.iter().map(|&s| directions[s]).collect();
    method.operator(&from, &Target::Points(directions.to_vec()))
}

/// Each pixel's specular lobes fitted to the `subset` of `stack` by `process --lobes`'s
/// rule, seen from `view` (the camera's direction, unit, object frame), and the subset's
/// samples with them taken off: what [`pixel_errors_with`] reconstructs a method with
/// lobes from. The same for every method, so a caller fits them once.
pub fn lobes_off(stack: &SampleStack, subset: &[usize], view: [f64; 3]) -> (Vec<lobe::Fit>, SampleStack) {
    let from = stack.select(subset);
    lobe::take_off_all(&from, &from.directions, view, &lobe::Rule::DEFAULT)
}

/// [`pixel_errors`] with its shared operator already built; the time is the
/// reconstruction's alone. With `lobed` ([`lobes_off`] of the same subset), the pixels'
/// samples without their lobes are reconstructed and the lobes are added back at every
/// direction.
pub fn pixel_errors_with(
    method: &dyn Reconstruction,
    shared: &dyn Operator,
    stack: &SampleStack,
    subset: &[usize],
    lobed: Option<&(Vec<lobe::Fit>, SampleStack)>,
) -> Result<(Vec<Option<f64>>, usize, f64), ReconError> {
    let start = Instant::now();
    let selected;
    let (fits, from): (&[lobe::Fit], &SampleStack) = match lobed {
        Some((fits, rest)) => (fits, rest),
        None => {
            selected = stack.select(subset);
            (&[], &selected)
        }
    };
    let target = Target::Points(stack.directions.clone());
    let (tiles, fallbacks) = apply_tiles(method, shared, from, &target, |range, out| {
        let lanes = range.len() * 3;
        range
            .clone()
            .enumerate()
            .map(|(i, px)| {
                let (mut num, mut den) = (0f64, 0f64);
                let own: &[lobe::Lobe] = fits.get(px).map_or(&[], |f| &f.lobes);
                for m in 0..stack.samples() {
                    if !stack.valid[m * stack.pixels + px] {
                        continue;
                    }
                    let s = stack.rgb(m, px);
                    let added = own.iter().fold([0.0; 3], |a, l| {
                        let v = l.value(stack.directions[m]);
                        std::array::from_fn(|c| a[c] + v[c])
                    });
                    for c in 0..3 {
                        let r = f64::from(out[m * lanes + 3 * i + c]) + added[c];
                        let e = f64::from(s[c]) - r;
                        num += e * e;
                        den += f64::from(s[c]) * f64::from(s[c]);
                    }
                }
                (den > 0.0 && num.is_finite()).then(|| (num / den).sqrt())
            })
            .collect::<Vec<_>>()
    })?;
    Ok((tiles.into_iter().flatten().collect(), fallbacks, start.elapsed().as_secs_f64()))
}

/// The report's rows for one method: `all`, then each class the mask has pixels of.
/// `classes[p]` is the grey level of stack pixel p.
pub fn rows(method: &str, errors: &[Option<f64>], classes: Option<&[u8]>, seconds: f64) -> Vec<Row> {
    let mut sums = Sums::default();
    sums.add(errors, classes);
    sums.rows(method, classes.is_some(), seconds)
}

/// Per-pixel errors summed as they come, band after band, in pixel order (so the means
/// are those of one pass over every pixel), for `all` and each class.
#[derive(Debug, Clone, Default)]
pub struct Sums {
    all: (f64, usize),
    by_class: [(f64, usize); CLASSES.len()],
}

impl Sums {
    /// Adds a band's errors; `classes[p]` is the grey level of its pixel p.
    pub fn add(&mut self, errors: &[Option<f64>], classes: Option<&[u8]>) {
        for (p, e) in errors.iter().enumerate() {
            let Some(e) = *e else { continue };
            self.all = (self.all.0 + e, self.all.1 + 1);
            if let Some(k) = classes.and_then(|c| CLASSES.iter().position(|&(_, grey)| grey == c[p])) {
                self.by_class[k] = (self.by_class[k].0 + e, self.by_class[k].1 + 1);
            }
        }
    }

    /// The rows of one method: `all`, then each class with pixels, if there is a mask.
    pub fn rows(&self, method: &str, with_classes: bool, seconds: f64) -> Vec<Row> {
        let mean = |(sum, n): (f64, usize)| if n == 0 { f64::NAN } else { sum / n as f64 };
        let mut out = vec![Row { method: method.into(), class: "all".into(), e_avg: mean(self.all), pixels: self.all.1, seconds }];
        if with_classes {
            for ((name, _), &s) in CLASSES.iter().zip(&self.by_class) {
                if s.1 > 0 {
                    out.push(Row { method: method.into(), class: (*name).into(), e_avg: mean(s), pixels: s.1, seconds });
                }
            }
        }
        out
    }
}
