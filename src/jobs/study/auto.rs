//! `study auto`: `--method auto` at each target against `--method mba` on one dataset, in
//! one run: each processed by `process` itself (time, bytes, pixels per model), E_avg of
//! each by `eval`, and, for a simulated capture, each field relit under the rotating sliver
//! against the ground truth (L2 and H1, and L2 per pixel class). Writes `auto.json` and
//! the fields.

use std::path::PathBuf;

use reflectrig_core::sphere::LatLong;
use serde::Serialize;

use super::super::eval::{eval, EvalSpec, Methods, Subset};
use super::super::process::{process, ProcessSpec};
use super::super::{JobError, ProgressSink, Silent};
use super::compression::{check_sliver, truth};
use crate::dataset::read::{Captured, BAND_BUDGET};
use crate::eval::compression::{errors, l2_by_class, Video};
use crate::field::file::{Precision, Reader};
use crate::field::Rule;
use crate::recon::Method;
use crate::relight::{project_field, relight, LightSpec};
use crate::wavelet::Kernel;

#[derive(Debug, Clone)]
pub struct AutoSpec {
    pub dataset: PathBuf,
    /// `auto`'s targets (see `recon::auto`), one run each.
    pub targets: Vec<f64>,
    pub basis: Kernel,
    pub rule: Rule,
    /// Frames of the rotating sliver, and its width in degrees.
    pub frames: usize,
    pub width_deg: f64,
    pub out: PathBuf,
}

/// One method's figures.
#[derive(Debug, Clone, Serialize)]
pub struct Side {
    pub method: String,
    /// Wall time of `process`, and its object pixels per second.
    pub seconds: f64,
    pub pixels_per_second: f64,
    pub bytes: u64,
    pub bytes_per_pixel: f64,
    /// Pixels per model.
    pub models: Vec<(String, usize)>,
    /// E_avg over every pixel with light (eval's protocol: the regular 320, or every 4th
    /// sample of an irregular set).
    pub e_avg: f64,
    /// Relit sliver against the ground truth (NaN without one).
    pub l2_truth: f64,
    pub h1_truth: f64,
    pub l2_by_class: Vec<(String, f64)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct AutoReport {
    pub pixels: usize,
    pub mba: Side,
    /// One per target, in the order given.
    pub auto: Vec<Side>,
    /// Samples E_avg reconstructs from, of how many.
    pub e_avg_from: usize,
    pub e_avg_of: usize,
    pub files: Vec<String>,
}

impl AutoReport {
    /// `mba`'s process time over `side`'s.
    pub fn speedup(&self, side: &Side) -> f64 {
        self.mba.seconds / side.seconds.max(1e-9)
    }

    /// `mba`'s field size over `side`'s.
    pub fn smaller(&self, side: &Side) -> f64 {
        self.mba.bytes as f64 / side.bytes.max(1) as f64
    }

    /// `side`'s field against `mba`'s in words: "1.50× smaller", or "1.19× larger" where
    /// it is the larger (not "0.84× smaller").
    pub fn size_against_mba(&self, side: &Side) -> String {
        match self.smaller(side) {
            r if r > 0.0 && r < 1.0 => format!("{:.2}× larger", 1.0 / r),
            r => format!("{r:.2}× smaller"),
        }
    }
}

pub fn auto(spec: &AutoSpec, progress: &dyn ProgressSink) -> Result<AutoReport, JobError> {
    check_sliver(spec.frames, spec.width_deg)?;
    super::super::refuse_output_inside("--out", &spec.dataset, &spec.out)?;
    crate::jobs::output_folder(&spec.out)?;
    let captured = Captured::open(&spec.dataset)?;
    if spec.targets.is_empty() {
        return Err(JobError::Invalid("--targets: give at least one target".into()));
    }
    let mut methods = vec![Method::Mba];
    for t in &spec.targets {
        methods.push(format!("auto:{t}").parse::<Method>().map_err(|_| JobError::Invalid(format!("--targets: {t} is not a fraction from 0 to 10")))?);
    }
    // E_avg first (it reads the samples once for both), then each process run alone.
    let subset = match Subset::Regular(320).indices(&captured) {
        Ok(_) => Subset::Regular(320),
        Err(_) => Subset::Every(4),
    };
    tracing::info!("E_avg of {} methods", methods.len());
    let evaluated = eval(
        &EvalSpec { dataset: spec.dataset.clone(), methods: Methods::List(methods.to_vec()), subset, chart: Some(spec.out.join("e_avg.png")), lobes: false },
        &Silent,
    )?;
    let sliver = LightSpec::SliverAnimation { frames: spec.frames, width_deg: spec.width_deg };
    let lightings = sliver.lightings()?;
    let truth = truth(&captured, &lightings);
    let grid = LatLong::RIG;
    let classes = captured.classes.clone();
    let mut sides = Vec::new();
    for &method in &methods {
        let field = spec.out.join(format!("{}.field", method.to_string().replace(':', "-")));
        let run = ProcessSpec {
            dataset: spec.dataset.clone(),
            method,
            basis: spec.basis,
            rule: spec.rule,
            precision: Precision::F16,
            denoise: None,
            lobes: None,
            shard: None,
            band_budget: BAND_BUDGET,
            out: field.clone(),
        };
        tracing::info!("process --method {method}");
        let processed = process(&run, progress)?;
        let e_avg = evaluated.rows.iter().find(|r| r.method == method.to_string() && r.class == "all").map_or(f64::NAN, |r| r.e_avg);
        let (mut l2_truth, mut h1_truth, mut by_class) = (f64::NAN, f64::NAN, Vec::new());
        if let Some(truth) = &truth {
            let mut reader = Reader::open(&field)?;
            let header = reader.header.clone();
            let loaded = reader.read_all()?;
            let video: Video =
                lightings.iter().map(|l| relight(&loaded, &project_field(spec.basis, header.lattice.as_ref(), &grid, &l.on_grid(&grid)))).collect();
            (l2_truth, h1_truth) = errors(&video, &truth.video, captured.width, captured.height);
            if let Some(c) = &classes {
                by_class = l2_by_class(&video, &truth.video, c).into_iter().map(|(n, e)| (n.to_string(), e)).collect();
            }
        }
        sides.push(Side {
            method: method.to_string(),
            seconds: processed.seconds,
            pixels_per_second: processed.pixels_per_second(),
            bytes: processed.bytes,
            bytes_per_pixel: processed.bytes as f64 / processed.pixels.max(1) as f64,
            models: processed.models,
            e_avg,
            l2_truth,
            h1_truth,
            l2_by_class: by_class,
        });
    }
    if truth.is_none() {
        tracing::warn!("{}: not a simulated capture, so no ground truth; E_avg only", spec.dataset.display());
    }
    let mut files = vec!["auto.json".to_string(), "e_avg.png".into()];
    files.extend(methods.iter().map(|m| format!("{}.field", m.to_string().replace(':', "-"))));
    let auto = sides.split_off(1);
    let report = AutoReport { pixels: captured.object_pixels().len(), mba: sides.remove(0), auto, e_avg_from: evaluated.from, e_avg_of: evaluated.of, files };
    let json = serde_json::to_vec_pretty(&report).map_err(|e| JobError::Failed(e.to_string()))?;
    let path = spec.out.join("auto.json");
    std::fs::write(&path, json).map_err(JobError::write(&path))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn side(bytes: u64) -> Side {
        Side {
            method: "m".into(),
            seconds: 1.0,
            pixels_per_second: 1.0,
            bytes,
            bytes_per_pixel: 1.0,
            models: Vec::new(),
            e_avg: 0.1,
            l2_truth: 0.1,
            h1_truth: 0.1,
            l2_by_class: Vec::new(),
        }
    }

    #[test]
    fn a_field_larger_than_mbas_reads_larger_not_a_fraction_smaller() {
        let report = AutoReport { pixels: 1, mba: side(3941), auto: Vec::new(), e_avg_from: 1, e_avg_of: 1, files: Vec::new() };
        assert_eq!(report.size_against_mba(&side(3941)), "1.00× smaller");
        assert_eq!(report.size_against_mba(&side(770)), "5.12× smaller");
        assert_eq!(report.size_against_mba(&side(4688)), "1.19× larger");
    }
}
