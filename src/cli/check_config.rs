//! `reflectrig check-config`: validate a rig config and summarise what a capture with it
//! would do. It opens no port and starts no device.

use std::fmt::Write as _;
use std::time::Duration;

use reflectrig::rig::config::{BraceProtocol, CameraBackend, TurntableProtocol};
use reflectrig::rig::timing::{hardware_time, human_duration};
use reflectrig::rig::{DirectionSet, RigConfig};

fn exposure(d: Duration) -> String {
    let s = d.as_secs_f64();
    if s < 1.0 {
        format!("1/{:.0} s", 1.0 / s)
    } else {
        format!("{s} s")
    }
}

/// The summary `check-config` prints for a valid config.
pub fn summary(config: &RigConfig) -> String {
    let set = DirectionSet::from_config(config);
    let time = hardware_time(config);
    let cam = &config.camera;
    let mut out = String::new();
    let _ = writeln!(out, "{}: valid rig config", config.source.display());
    let _ = writeln!(out, "  rig:            {}", config.rig.name);
    let _ = writeln!(
        out,
        "  directions:     {} ({} turntable steps × {} lights), {} calibrated, direction set {}",
        set.len(),
        config.rig.turntable_steps,
        config.rig.lights,
        config.brace.lights.iter().filter(|l| l.calibration_entry.is_some()).count(),
        set.hash()
    );
    let _ = writeln!(out, "  regular subset: {}", set.regular_subset().len());
    if let Some(c) = &config.calibration {
        let lights = config.rig.lights;
        let moved: Vec<f64> = config
            .brace
            .lights
            .iter()
            .enumerate()
            .map(|(i, l)| {
                reflectrig_core::sphere::angle_between(l.world_direction, reflectrig::rig::config::nominal_light_direction(i as u32, lights)).to_degrees()
            })
            .collect();
        let (most, at) = moved.iter().enumerate().fold((0.0, 0), |(m, a), (i, &v)| if v > m { (v, i) } else { (m, a) });
        let relative: Vec<f64> = c.calibration.light.iter().filter_map(|l| l.irradiance).collect();
        let _ = writeln!(out, "  calibration:    {} (turntable offset {:+.3}°)", c.path.display(), c.calibration.turntable_offset_deg);
        let _ = writeln!(
            out,
            "    directions:   off nominal by {:.3}° on average, {most:.3}° at most (light {at})",
            moved.iter().sum::<f64>() / moved.len().max(1) as f64
        );
        if !relative.is_empty() {
            let (lo, hi) = relative.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            let coloured = config.brace.lights.iter().filter(|l| l.colour != [1.0; 3]).count();
            let _ = writeln!(
                out,
                "    irradiance:   {} lights measured, {:+.2} % to {:+.2} % of the brace's mean; {coloured} with a colour",
                relative.len(),
                100.0 * (lo - 1.0),
                100.0 * (hi - 1.0)
            );
        }
    }
    let _ = writeln!(
        out,
        "  exposures:      {} per direction ({} … {}), {} bracketing",
        cam.exposures.len(),
        exposure(cam.exposures[0]),
        exposure(*cam.exposures.last().unwrap_or(&cam.exposures[0])),
        match config.capture.bracketing {
            reflectrig::rig::config::Bracketing::Full => "full",
            reflectrig::rig::config::Bracketing::Adaptive => "adaptive (the estimate is for the full bracket)",
        }
    );
    let _ = writeln!(
        out,
        "  estimated time: {} (moves {}, settling {}, exposures {}, readouts {})",
        human_duration(time.total()),
        human_duration(time.moves),
        human_duration(time.settles),
        human_duration(time.exposures),
        human_duration(time.readouts)
    );
    if time.overlapped > Duration::ZERO {
        let _ = writeln!(out, "                  {} with each bracket's last readout overlapping the next light", human_duration(time.pipelined()));
    }
    let simulated = config.is_simulated();
    let port = |p: &str| if simulated { "the simulator's pseudo-terminal".to_string() } else { p.to_string() };
    let _ = writeln!(
        out,
        "  turntable:      {} on {} at {} baud",
        match config.turntable.protocol {
            TurntableProtocol::Grbl => "GRBL",
        },
        port(&config.turntable.port),
        config.turntable.baud
    );
    let _ = writeln!(
        out,
        "  brace:          {} on {}",
        match config.brace.protocol {
            BraceProtocol::Line => "line protocol",
            BraceProtocol::EnttecDmx => "ENTTEC DMX USB Pro",
        },
        port(&config.brace.port)
    );
    match cam.backend {
        CameraBackend::Simulated => {
            let _ = writeln!(out, "  camera:         {}", simulated_camera(config));
        }
        CameraBackend::Gphoto2 => {
            let _ = writeln!(out, "  camera:         gphoto2 (`{}`)", cam.command);
            let _ = writeln!(out, "  frames:         {}", frames(config));
        }
    }
    if let Some(p) = &config.processing {
        let _ = writeln!(out, "  processing:     {} reconstruction, {} basis, {}; {}", p.method, p.basis, p.selection, p.runner);
    }
    out
}

/// What a gphoto2 camera's downloads are and how they become samples.
fn frames(config: &RigConfig) -> String {
    use reflectrig::rig::ImageFormat;
    let cam = &config.camera;
    match cam.format {
        ImageFormat::Tiff | ImageFormat::Png => format!(
            "16-bit linear {} (demosaiced by the camera; black level {}, clipping at {} from the config)",
            cam.format.name().to_uppercase(),
            cam.black_level,
            cam.saturation_level
        ),
        ImageFormat::Raw => {
            let d = &cam.develop;
            let matrix = match d.color_matrix {
                Some(m) => format!("the config's colour matrix {m:?}"),
                None => "each file's own colour matrix".into(),
            };
            let balance = match d.white_balance {
                Some(w) => format!("white balance {w:?} fixed by the config"),
                None => "white balance fixed to make the matrix's white equal (never the camera's per-shot auto)".into(),
            };
            let kept = if config.capture.keep_raw { "; RAW files kept under raw/ for `reflectrig remerge`" } else { "" };
            format!(
                "RAW (CR2, CR3, NEF, ARW, RAF, ORF, RW2, DNG; set the camera to RAW only), merged per photosite against each file's own black and white levels, {} demosaic, {matrix}, {balance}; EXIF exposure within 1/6 stop of the request, ISO and aperture held to the first frame's{kept}",
                d.demosaic.name()
            )
        }
    }
}

#[cfg(feature = "simulated-rig")]
fn simulated_camera(config: &RigConfig) -> String {
    match &config.simulator {
        Some(sim) => format!(
            "simulated, {} × {} pixels, scene {}, time scale {}{}",
            sim.width,
            sim.height,
            sim.scene.name(),
            sim.time_scale,
            if sim.time_scale == 0.0 { " (moves and exposures take no real time)" } else { "" }
        ),
        None => "simulated".into(),
    }
}

#[cfg(not(feature = "simulated-rig"))]
fn simulated_camera(_: &RigConfig) -> String {
    "simulated (not in this build)".into()
}
