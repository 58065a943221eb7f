//! `calibrate`: a light calibration from a capture of a mirror sphere and, optionally, a
//! grey target. Every sample's highlight gives its light's direction; the brace's 40
//! lights and the turntable's offset are fitted to all of them; the grey target gives each
//! light's irradiance and colour. The file is written whole or not at all.

use std::path::PathBuf;

use super::{JobError, ProgressSink};
use crate::calibrate::brace::{self, BraceFit, Observation};
use crate::calibrate::grey_target::{self, LightIrradiance, Target};
use crate::calibrate::mirror_sphere::{self, Sphere};
use crate::dataset::read::{Bands, Captured, BAND_BUDGET, TILE_PIXELS};
use crate::rig::calibration::{Calibration, LightCalibration};
use crate::rig::config::nominal_light_direction;
use reflectrig_core::sphere::{angle_between, rotate_z, theta_phi};

/// Where the mirror sphere is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SphereSpec {
    /// Found from the brightest pixel of every sample and the lights' nominal directions.
    Auto,
    /// Given in pixels (refined by the fit).
    At(Sphere),
}

impl std::str::FromStr for SphereSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<SphereSpec, String> {
        if s == "auto" {
            Ok(SphereSpec::Auto)
        } else {
            s.parse().map(SphereSpec::At).map_err(|e| format!("{e}, or `auto`"))
        }
    }
}

#[derive(Debug, Clone)]
pub struct CalibrateSpec {
    pub dataset: PathBuf,
    pub mirror_sphere: SphereSpec,
    pub grey_target: Option<Target>,
    pub out: PathBuf,
}

/// What `calibrate` measured.
#[derive(Debug, Clone)]
pub struct CalibrateReport {
    pub calibration: Calibration,
    pub fit: BraceFit,
    /// Samples with a highlight found, of how many; and the first samples without one.
    pub found: usize,
    pub of: usize,
    pub not_found: Vec<usize>,
    /// Per light, the angle between its calibrated and its nominal direction, degrees.
    pub moved_deg: Vec<f64>,
    pub irradiance: Option<Vec<Option<LightIrradiance>>>,
}

/// A calibration fails when the highlight is missing from more than this share of samples.
const MOST_SAMPLES: f64 = 0.5;

/// The brightest pixel of every sample, band by band over the image.
fn brightest(captured: &Captured, progress: &dyn ProgressSink) -> Result<Vec<Option<[f64; 2]>>, JobError> {
    let image = captured.width * captured.height;
    let all: Vec<usize> = (0..image).collect();
    let samples = captured.manifest.sample.len();
    let bands = Bands::new(&all, image, TILE_PIXELS, 0..image.div_ceil(TILE_PIXELS), samples, BAND_BUDGET);
    let mut best: Vec<(f32, usize)> = vec![(f32::MIN, 0); samples];
    progress.start(bands.bands.len() as u64, "bands");
    for b in 0..bands.bands.len() {
        let pixels = bands.band_pixels(b);
        let stack = captured.stack(pixels)?;
        for (s, best) in best.iter_mut().enumerate() {
            for (i, &p) in pixels.iter().enumerate() {
                let at = (s * stack.pixels + i) * 3;
                let v = mirror_sphere::luminance(&stack.values[at..at + 3]);
                if v > best.0 {
                    *best = (v, p);
                }
            }
        }
        progress.step();
    }
    progress.finish();
    let w = captured.width;
    Ok(best.iter().map(|&(v, p)| (v > 0.0).then(|| [(p % w) as f64 + 0.5, (p / w) as f64 + 0.5])).collect())
}

pub fn calibrate(spec: &CalibrateSpec, progress: &dyn ProgressSink) -> Result<CalibrateReport, JobError> {
    super::refuse_output_inside("--out", &spec.dataset, &spec.out)?;
    super::output_file("--out", &spec.out)?;
    let captured = Captured::open(&spec.dataset)?;
    // The lights to measure are this rig's: an import's come with their directions.
    super::capture::refuse_import(&spec.dataset, &captured.manifest, "calibrate measures this rig's lights from its own capture of a mirror sphere")?;
    let camera = captured.camera_frame()?;
    let (width, height) = (captured.width, captured.height);
    let planned = &captured.manifest.sample;
    let lights = planned.iter().map(|s| s.light as usize).max().unwrap_or(0) + 1;
    let grey_pixels = match spec.grey_target {
        Some(t) => Some(
            t.pixels(width, height)
                .ok_or_else(|| JobError::Invalid(format!("--grey-target {},{},{},{} leaves the {width}×{height} image", t.x, t.y, t.w, t.h)))?,
        ),
        None => None,
    };
    let sphere = match spec.mirror_sphere {
        SphereSpec::At(s) => s,
        SphereSpec::Auto => {
            progress.message("looking for the sphere");
            let at = brightest(&captured, progress)?;
            let nominal: Vec<[f64; 3]> = planned.iter().map(|s| camera.camera_from_object(s.direction)).collect();
            mirror_sphere::locate(&at, &nominal).ok_or_else(|| {
                JobError::Invalid(
                    "--mirror-sphere auto: the samples' brightest pixels do not lie on one sphere; give the sphere as --mirror-sphere X,Y,R".into(),
                )
            })?
        }
    };
    // A margin, since the fit may move and grow the sphere a little.
    let wide = Sphere { r: sphere.r + 2.0, ..sphere };
    let disk = wide.pixels(width, height);
    if disk.len() < 12 {
        return Err(JobError::Invalid(format!("the mirror sphere at {sphere} covers {} pixels of the image; give it as --mirror-sphere X,Y,R", disk.len())));
    }
    progress.message("finding the highlights");
    let stack = captured.stack(&disk)?;
    let found: Vec<Option<([f64; 2], f32)>> = (0..planned.len())
        .map(|s| {
            let lum: Vec<f32> = (0..disk.len()).map(|i| mirror_sphere::luminance(&stack.values[(s * stack.pixels + i) * 3..][..3])).collect();
            mirror_sphere::highlight(&wide, width, &disk, &lum).filter(|&(at, _)| sphere.light_at(at, &camera).is_some())
        })
        .collect();
    let mut peaks: Vec<f32> = found.iter().flatten().map(|&(_, peak)| peak).collect();
    peaks.sort_by(f32::total_cmp);
    let faint = peaks.get(peaks.len() / 2).map_or(0.0, |m| mirror_sphere::FAINT * m);
    let mut obs = Vec::new();
    let mut not_found = Vec::new();
    for (p, f) in planned.iter().zip(&found) {
        match f {
            Some((at, peak)) if *peak >= faint => obs.push(Observation { sample: p.index, light: p.light as usize, table_deg: p.table_deg, at: *at }),
            _ => not_found.push(p.index),
        }
    }
    let of = planned.len();
    if (obs.len() as f64) < MOST_SAMPLES * of as f64 {
        let first: Vec<String> = not_found.iter().take(8).map(|n| n.to_string()).collect();
        return Err(JobError::Invalid(format!(
            "the sphere's highlight is in only {} of {of} samples (none in samples {}, …): is the sphere at {sphere}? Give it as --mirror-sphere X,Y,R; nothing was written",
            obs.len(),
            first.join(", ")
        )));
    }
    progress.message("fitting the brace");
    let fit = brace::fit(sphere, &camera, lights, &obs).map_err(|e| JobError::Invalid(e.to_string()))?;

    // The turntable's offset: the lights' mean azimuth error, each weighted by cos² of
    // its elevation (an azimuth near the zenith says little).
    let wrap = |d: f64| (d + 180.0).rem_euclid(360.0) - 180.0;
    // Azimuths within ±180°, so that a light a little off 0° reads as such.
    let azimuth_elevation = |d: [f64; 3]| {
        let (theta, phi) = theta_phi(d);
        (wrap(phi.to_degrees()), 90.0 - theta.to_degrees())
    };
    let nominal: Vec<[f64; 3]> = (0..lights).map(|i| nominal_light_direction(i as u32, lights as u32)).collect();
    let (az, el): (Vec<f64>, Vec<f64>) = fit.lights.iter().map(|l| azimuth_elevation(l.world_direction)).unzip();
    let (mut sum, mut weight) = (0.0, 0.0);
    for i in 0..lights {
        let w = el[i].to_radians().cos().powi(2);
        sum += w * wrap(az[i] - azimuth_elevation(nominal[i]).0);
        weight += w;
    }
    let offset = if weight > 0.0 { sum / weight } else { 0.0 };

    let irradiance = match &grey_pixels {
        Some(pixels) => {
            progress.message("measuring the grey target");
            let stack = captured.stack(pixels)?;
            let mut light = Vec::new();
            let mut direction = Vec::new();
            let mut values = Vec::new();
            for (s, p) in planned.iter().enumerate() {
                // The median of each channel over the target: a shadow over part of it (the
                // sphere's, under a low light) leaves it alone, where a mean would dim.
                let valid: Vec<usize> = (0..pixels.len()).filter(|&i| stack.valid[s * stack.pixels + i]).collect();
                if valid.is_empty() {
                    continue;
                }
                let median = |c: usize| {
                    let mut v: Vec<f32> = valid.iter().map(|&i| stack.values[(s * stack.pixels + i) * 3 + c]).collect();
                    v.sort_by(f32::total_cmp);
                    f64::from(v[v.len() / 2])
                };
                light.push(p.light as usize);
                direction.push(rotate_z(fit.lights[p.light as usize].world_direction, -p.table_deg.to_radians()));
                values.push([median(0), median(1), median(2)]);
            }
            // The card lies flat on the turntable (see grey_target::fit for why it is not fitted).
            Some(grey_target::fit(lights, &light, &direction, &values, [0.0, 0.0, 1.0]).map_err(|e| JobError::Invalid(format!("--grey-target: {e}")))?)
        }
        None => None,
    };
    let moved_deg: Vec<f64> = (0..lights).map(|i| angle_between(fit.lights[i].world_direction, nominal[i]).to_degrees()).collect();
    let calibration = Calibration {
        measured_from: spec.dataset.display().to_string(),
        turntable_offset_deg: offset,
        light: (0..lights)
            .map(|i| LightCalibration {
                index: i as u32,
                azimuth_deg: az[i] - offset,
                elevation_deg: el[i],
                irradiance: irradiance.as_ref().and_then(|m| m[i].map(|l| l.irradiance)),
                colour: irradiance.as_ref().and_then(|m| m[i].map(|l| l.colour)),
                residual_deg: fit.lights[i].residual_deg,
                samples: fit.lights[i].samples as u32,
            })
            .collect(),
    };
    crate::dataset::write_atomic(&spec.out, calibration.to_toml().as_bytes())?;
    not_found.truncate(8);
    Ok(CalibrateReport { calibration, fit, found: obs.len(), of, not_found, moved_deg, irradiance })
}
