//! `reflectrig study bracketing`: what adaptive bracketing saves in time and costs in HDR
//! error against the full bracket, on the simulated rig, measured against the world's
//! exact reflectance.
//!
//! For every N-th planned direction it takes every exposure of the bracket once, merges
//! them all (full), and merges the subset the engine's own adaptive rule
//! ([`crate::capture::bracketing::next_exposure`]) picks from the same frames, so that
//! both see the same noise.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{bail, Result};

use crate::capture::bracketing::next_exposure;
use crate::capture::dataset::Manifest;
use crate::capture::hdr::{self, Sensor};
use crate::cli::check_config::human_duration;
use crate::devices::camera::Frame;
use crate::rig::timing::hardware_time;
use crate::rig::RigConfig;

fn frame(f: reflectrig_sim::sensor::Frame) -> Frame {
    Frame { width: f.width, height: f.height, exposure_s: f.exposure_s, data: f.data }
}

pub fn bracketing(config_path: &Path, every: usize) -> Result<String> {
    let config = RigConfig::load(config_path)?;
    let Some(mut sim) = config.simulator.clone() else {
        bail!("{}: the study needs a simulated rig ([simulator] section)", config_path.display());
    };
    if every == 0 {
        bail!("--every 0: give a positive step between studied directions");
    }
    sim.time_scale = 0.0;
    sim.brace_wire = reflectrig_sim::config::BraceWire::Line;
    sim.faults = Default::default();
    let world = reflectrig_sim::world::World::new(sim.clone());
    world.turntable_feed(b"$X\n");
    let exposures: Vec<f64> = config.camera.exposures.iter().map(|t| t.as_secs_f64()).collect();
    let shoot = |t: f64| world.capture(t).map(frame).map_err(|e| anyhow::anyhow!("simulated camera: {e}"));
    let dark: Vec<Frame> = exposures.iter().map(|&t| shoot(t)).collect::<Result<_>>()?;
    let black = f64::from(config.camera.black_level);
    let stats = hdr::dark_stats(dark.last().expect("a bracket has an exposure"), black);
    let sensor = Sensor::from_dark(&config, &stats);
    let manifest = Manifest::plan(&config, "", sim.width as usize, sim.height as usize);
    let (mut err_full, mut err_adaptive, mut norm, mut diff) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut time_full, mut time_adaptive, mut studied) = (0.0, 0.0, 0usize);
    let mut counts = vec![0usize; exposures.len() + 1];
    let readout = config.camera.readout.as_secs_f64();
    for planned in manifest.sample.iter().step_by(every) {
        world.turntable_feed(format!("G90 G0 X{:.3}\nG4 P0\n", planned.table_deg).as_bytes());
        world.brace_feed(format!("L {} {}\n", planned.light, config.brace.level).as_bytes());
        let all: Vec<Frame> = exposures.iter().map(|&t| shoot(t)).collect::<Result<_>>()?;
        world.brace_feed(format!("L {} 0\n", planned.light).as_bytes());
        let mut taken: Vec<(usize, Frame)> = Vec::new();
        while let Some(j) = next_exposure(exposures.len(), &taken, &sensor) {
            taken.push((j, all[j].clone()));
        }
        counts[taken.len()] += 1;
        time_full += exposures.iter().map(|t| t + readout).sum::<f64>();
        time_adaptive += taken.iter().map(|(j, _)| exposures[*j] + readout).sum::<f64>();
        let subset: Vec<Frame> = taken.into_iter().map(|(_, f)| f).collect();
        let full = hdr::merge(&all, &sensor, planned.irradiance);
        let adaptive = hdr::merge(&subset, &sensor, planned.irradiance);
        for p in 0..world.optics.pixels() {
            let truth = world.optics.reflectance(p, planned.direction);
            for c in 0..3 {
                let (t, f, a) = (truth[c], f64::from(full.rgb[3 * p + c]), f64::from(adaptive.rgb[3 * p + c]));
                norm += t * t;
                err_full += (f - t) * (f - t);
                err_adaptive += (a - t) * (a - t);
                diff += (a - f) * (a - f);
            }
        }
        studied += 1;
    }
    let hardware = hardware_time(&config).total().as_secs_f64();
    let samples = manifest.sample.len() as f64;
    let saved = (time_full - time_adaptive) / studied as f64 * samples;
    let mut out = String::new();
    let _ = writeln!(out, "adaptive bracketing on {} ({} of {} directions, every {every}th)", config.rig.name, studied, manifest.sample.len());
    let _ = writeln!(out, "  exposures taken per direction: {}", (1..counts.len()).filter(|&k| counts[k] > 0).map(|k| format!("{k}: {}", counts[k])).collect::<Vec<_>>().join(", "));
    let _ = writeln!(
        out,
        "  camera time per direction:  full {:.4} s, adaptive {:.4} s ({:.1} % less)",
        time_full / studied as f64,
        time_adaptive / studied as f64,
        100.0 * (1.0 - time_adaptive / time_full)
    );
    let _ = writeln!(
        out,
        "  whole capture (hardware):   full {}, adaptive {} (saves {})",
        human_duration(std::time::Duration::from_secs_f64(hardware)),
        human_duration(std::time::Duration::from_secs_f64((hardware - saved).max(0.0))),
        human_duration(std::time::Duration::from_secs_f64(saved.max(0.0)))
    );
    let _ = writeln!(out, "  HDR error against the world's exact reflectance (relative L2):");
    let _ = writeln!(out, "    full bracket      {:.4} %", 100.0 * (err_full / norm).sqrt());
    let _ = writeln!(out, "    adaptive          {:.4} %", 100.0 * (err_adaptive / norm).sqrt());
    let _ = writeln!(out, "    adaptive vs full  {:.4} %", 100.0 * (diff / norm).sqrt());
    Ok(out)
}
