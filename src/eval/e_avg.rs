//! E_avg (paper eq. 3): reconstruct each pixel from a subset of its samples (the 320 regular
//! ones), evaluate at every captured direction, and compare with what was captured:
//! E² = Σᵢ ‖sᵢ − R(ωᵢ)‖² / Σᵢ ‖sᵢ‖², over the pixel's valid samples and its three channels.
//! E_avg of a pixel set is the mean of E over its pixels (pixels that saw no light at all
//! have no relative error and are left out).

use std::time::Instant;

use serde::Serialize;

use crate::recon::tile::{for_each_tile, SampleStack};
use crate::recon::{ReconError, Reconstruction, Target};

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
    let from = stack.select(subset);
    let target = Target::Points(stack.directions.clone());
    let (tiles, fallbacks) = for_each_tile(method, &from, &target, |range, out| {
        let lanes = range.len() * 3;
        range
            .clone()
            .enumerate()
            .map(|(i, px)| {
                let (mut num, mut den) = (0f64, 0f64);
                for m in 0..stack.samples() {
                    if !stack.valid[m * stack.pixels + px] {
                        continue;
                    }
                    let s = stack.rgb(m, px);
                    for c in 0..3 {
                        let r = out[m * lanes + 3 * i + c];
                        let e = f64::from(s[c]) - f64::from(r);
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
    let mean = |keep: &dyn Fn(usize) -> bool| -> (f64, usize) {
        let v: Vec<f64> = errors.iter().enumerate().filter(|(p, _)| keep(*p)).filter_map(|(_, e)| *e).collect();
        (if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }, v.len())
    };
    let mut out = Vec::new();
    let (e, n) = mean(&|_| true);
    out.push(Row { method: method.into(), class: "all".into(), e_avg: e, pixels: n, seconds });
    if let Some(classes) = classes {
        for (name, grey) in CLASSES {
            let (e, n) = mean(&|p| classes[p] == grey);
            if n > 0 {
                out.push(Row { method: method.into(), class: name.into(), e_avg: e, pixels: n, seconds });
            }
        }
    }
    out
}
