//! `study bracketing`: what adaptive bracketing saves in time and costs in HDR error
//! against the full bracket, on the simulated rig, measured against the world's exact
//! reflectance.
//!
//! For every N-th planned direction it takes every exposure of the bracket once, through
//! a dry run's own ports and camera as a session would, merges them all (full), and merges
//! the subset the engine's own adaptive rule ([`crate::capture::bracketing::next_exposure`])
//! picks from the same frames, so that both see the same noise.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use crate::capture::bracketing::next_exposure;
use crate::capture::dry_run::DryRun;
use crate::capture::engine::Rig;
use crate::capture::hdr::{self, Sensor};
use crate::dataset::Manifest;
use crate::devices::camera::{Camera, Frame};
use crate::jobs::JobError;
use crate::rig::timing::hardware_time;
use crate::rig::RigConfig;

#[derive(Debug, Clone)]
pub struct BracketingSpec {
    /// A simulated rig's config.
    pub config: PathBuf,
    /// Study every N-th direction of the plan.
    pub every: usize,
}

/// What the study measured.
#[derive(Debug, Clone)]
pub struct BracketingReport {
    pub rig: String,
    pub studied: usize,
    pub planned: usize,
    pub every: usize,
    /// `taken[k]`: directions for which the adaptive rule took k exposures.
    pub taken: Vec<usize>,
    /// Camera time (exposures and readouts) per direction.
    pub camera_full_s: f64,
    pub camera_adaptive_s: f64,
    /// The whole capture's hardware time, with each rule.
    pub hardware_full: Duration,
    pub hardware_adaptive: Duration,
    /// Relative L2 errors of the merged samples against the world's exact reflectance,
    /// and of adaptive against full.
    pub hdr_full: f64,
    pub hdr_adaptive: f64,
    pub adaptive_vs_full: f64,
}

pub async fn bracketing(spec: &BracketingSpec) -> Result<BracketingReport, JobError> {
    let mut config = RigConfig::load(&spec.config)?;
    let Some(sim) = config.simulator.as_mut() else {
        return Err(JobError::Invalid(format!("{}: the study needs a simulated rig ([simulator] section)", spec.config.display())));
    };
    if spec.every == 0 {
        return Err(JobError::Invalid("--every 0: give a positive step between studied directions".into()));
    }
    // The world as it is, at full speed and without faults.
    sim.time_scale = 0.0;
    sim.faults = Default::default();
    let (width, height) = (sim.width as usize, sim.height as usize);
    let dry_run = DryRun::start(&config)?;
    let world = dry_run.served.world.clone();
    let mut rig = Rig::connect(Arc::new(DryRun::scaled(&config)), dry_run.paths(), dry_run.camera()).await.map_err(|e| JobError::Capture(e.into()))?;
    let exposures: Vec<f64> = config.camera.exposures.iter().map(|t| t.as_secs_f64()).collect();
    let camera_error = |e| JobError::Capture(crate::capture::engine::CaptureError::Camera(e));
    let dark = rig.dark_bracket().await.map_err(camera_error)?;
    let black = f64::from(config.camera.black_level);
    let stats = hdr::dark_stats(dark.last().ok_or_else(|| JobError::Failed("the bracket has no exposure".into()))?, black);
    let sensor = Sensor::from_dark(&config, &stats);
    let manifest = Manifest::plan(&config, "", width, height);
    let (mut err_full, mut err_adaptive, mut norm, mut diff) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut time_full, mut time_adaptive, mut studied) = (0.0, 0.0, 0usize);
    let mut counts = vec![0usize; exposures.len() + 1];
    let readout = config.camera.readout.as_secs_f64();
    let device_error = |e: crate::devices::DeviceError| JobError::Capture(e.into());
    for planned in manifest.sample.iter().step_by(spec.every) {
        rig.turntable.move_to(planned.table_deg).await.map_err(device_error)?;
        rig.brace.set(planned.light, config.brace.level).await.map_err(device_error)?;
        let mut all: Vec<Frame> = Vec::with_capacity(exposures.len());
        for &t in &exposures {
            all.push(rig.camera.capture(t).await.map_err(camera_error)?);
        }
        rig.brace.set(planned.light, 0).await.map_err(device_error)?;
        let mut taken: Vec<(usize, Frame)> = Vec::new();
        while let Some(j) = next_exposure(exposures.len(), &taken, &sensor) {
            taken.push((j, all[j].clone()));
        }
        counts[taken.len()] += 1;
        time_full += exposures.iter().map(|t| t + readout).sum::<f64>();
        time_adaptive += taken.iter().map(|(j, _)| exposures[*j] + readout).sum::<f64>();
        let subset: Vec<Frame> = taken.into_iter().map(|(_, f)| f).collect();
        let full = hdr::merge(&all, &sensor, planned.channel_irradiance()).map_err(|e| JobError::Failed(e.to_string()))?;
        let adaptive = hdr::merge(&subset, &sensor, planned.channel_irradiance()).map_err(|e| JobError::Failed(e.to_string()))?;
        for p in 0..world.optics.pixels() {
            let truth = world.optics.reflectance(p, planned.direction);
            for (c, &t) in truth.iter().enumerate() {
                let (f, a) = (f64::from(full.rgb[3 * p + c]), f64::from(adaptive.rgb[3 * p + c]));
                norm += t * t;
                err_full += (f - t) * (f - t);
                err_adaptive += (a - t) * (a - t);
                diff += (a - f) * (a - f);
            }
        }
        studied += 1;
    }
    let _ = rig.brace.off().await;
    let hardware = hardware_time(&config).total().as_secs_f64();
    let saved = (time_full - time_adaptive) / studied as f64 * manifest.sample.len() as f64;
    Ok(BracketingReport {
        rig: config.rig.name.clone(),
        studied,
        planned: manifest.sample.len(),
        every: spec.every,
        taken: counts,
        camera_full_s: time_full / studied as f64,
        camera_adaptive_s: time_adaptive / studied as f64,
        hardware_full: Duration::from_secs_f64(hardware),
        hardware_adaptive: Duration::from_secs_f64((hardware - saved).max(0.0)),
        hdr_full: (err_full / norm).sqrt(),
        hdr_adaptive: (err_adaptive / norm).sqrt(),
        adaptive_vs_full: (diff / norm).sqrt(),
    })
}
