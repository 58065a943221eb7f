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

use anyhow::{bail, Context, Result};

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

/// `study compression`: the compression study on a dataset, written to `out`
/// (`compression.csv`, `compression.json`, the plots, the space-time figure and, with
/// ground truth, `truth_by_class.csv`); returns the table to print and the files written.
pub fn compression(args: &CompressionArgs) -> anyhow::Result<(String, Vec<String>)> {
    use crate::eval::compression::{self, Input, COEFFS, THRESHOLDS};
    use rayon::prelude::*;
    use crate::field::Rule;
    use crate::recon::tile::for_each_tile;
    use crate::recon::Target;
    use crate::relight::Light;
    use crate::sphere::LatLong;

    let captured = crate::capture::read::Captured::open(&args.dataset)?;
    let method = crate::recon::parse(&args.method)?;
    let grid = LatLong::RIG;
    let pixels = captured.object_pixels();
    let stack = captured.stack(&pixels)?;
    tracing::info!("reconstructing {} pixels by {}", pixels.len(), method.name());
    let (tiles, _) = for_each_tile(method.as_ref(), &stack, &Target::Grid(grid), |range, out| crate::recon::tile::pixel_channels(out, range.len(), grid.len()))?;
    let grids: Vec<[Vec<f32>; 3]> = tiles.into_iter().flatten().collect();
    let frames = Light::SliverAnimation { frames: args.frames, width_deg: args.width }.frames(&grid)?;
    // Ground truth when the dataset comes from the simulator: the same slivers, rendered.
    let sim = reflectrig_sim::config::SimConfig::parse(&captured.manifest.config_toml).ok().flatten();
    let optics = sim.map(|sim| reflectrig_sim::optics::Optics::new(&sim));
    let truth: Option<compression::Video> = optics.as_ref().map(|optics| {
        tracing::info!("rendering the ground truth of {} frames", args.frames);
        (0..args.frames)
            .map(|f| {
                let lighting = reflectrig_sim::truth::Lighting::Sliver { azimuth_deg: f as f64 * 360.0 / args.frames as f64, width_deg: args.width };
                reflectrig_sim::truth::render(optics, &lighting)
            })
            .collect()
    });
    if truth.is_none() {
        tracing::warn!("{}: not a simulated capture, so no ground truth; only the compression's own errors", args.dataset.display());
    }
    let input = Input { width: captured.width, height: captured.height, pixels: &pixels, grids: &grids, grid, frames: &frames, truth: truth.as_ref() };
    tracing::info!("compressing and relighting: 3 bases × {} rules", COEFFS.len() + THRESHOLDS.len());
    let shown_rule = Rule::Coeffs(256);
    let (rows, shown, reference) = compression::study(&input, shown_rule);

    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut csv = String::from("basis,rule,value,l2,h1,l2_truth,h1_truth,avg_coeffs,bytes_per_pixel,ratio,relight_seconds\n");
    for r in &rows {
        csv += &format!(
            "{},{},{},{},{},{},{},{},{},{},{}\n",
            r.basis, r.rule, r.value, r.l2, r.h1, r.l2_truth, r.h1_truth, r.avg_coeffs, r.bytes_per_pixel, r.ratio, r.relight_seconds
        );
    }
    std::fs::write(args.out.join("compression.csv"), csv)?;
    std::fs::write(args.out.join("compression.json"), serde_json::to_string_pretty(&rows)? + "\n")?;
    let series = |rule: &str, pick: &dyn Fn(&compression::Row) -> f64| -> Vec<(String, Vec<f64>)> {
        crate::wavelet::Kernel::ALL
            .iter()
            .map(|k| (k.name().to_string(), rows.iter().filter(|r| r.basis == k.name() && r.rule == rule).map(pick).collect()))
            .collect()
    };
    let xs: Vec<f64> = COEFFS.iter().map(|&k| k as f64).collect();
    let chart = |e: String| anyhow::anyhow!(e);
    crate::eval::chart::lines(&args.out.join("h1_vs_coeffs.png"), "H1 error of the relit sliver, vs K", "coefficients per pixel", &xs, &series("coeffs", &|r| r.h1)).map_err(chart)?;
    crate::eval::chart::lines(&args.out.join("l2_vs_coeffs.png"), "L2 error of the relit sliver, vs K", "coefficients per pixel", &xs, &series("coeffs", &|r| r.l2)).map_err(chart)?;
    let groups: Vec<String> = THRESHOLDS.iter().map(|t| format!("{}%", t * 100.0)).collect();
    let names: Vec<String> = crate::wavelet::Kernel::ALL.iter().map(|k| k.name().to_string()).collect();
    let values: Vec<Vec<f64>> = THRESHOLDS
        .iter()
        .map(|&t| names.iter().map(|b| rows.iter().find(|r| &r.basis == b && r.rule == "threshold" && r.value == t).map_or(f64::NAN, |r| r.h1)).collect())
        .collect();
    crate::eval::chart::grouped_bars(&args.out.join("h1_by_threshold.png"), "H1 error by threshold", &groups, &names, &values).map_err(chart)?;
    // Where the error against the truth comes from: the uncompressed reconstruction, per
    // class, beside the world's exact reflectance on the same grid (the grid's own share).
    let by_class = match (&truth, &optics, &captured.classes) {
        (Some(truth), Some(optics), Some(classes)) => {
            let exact: Vec<[Vec<f32>; 3]> = pixels
                .par_iter()
                .map(|&p| {
                    let r: Vec<[f64; 3]> = (0..grid.len()).map(|i| optics.reflectance(p, grid.direction(i / grid.cols, i % grid.cols))).collect();
                    std::array::from_fn(|c| r.iter().map(|v| v[c] as f32).collect())
                })
                .collect();
            let exact = compression::uncompressed(&Input { grids: &exact, ..input });
            let rows: Vec<(&str, f64, f64)> = compression::l2_by_class(&reference, truth, classes)
                .into_iter()
                .zip(compression::l2_by_class(&exact, truth, classes))
                .map(|((name, recon), (_, floor))| (name, recon, floor))
                .collect();
            let mut csv = String::from("class,l2_uncompressed,l2_exact_on_grid\n");
            for (name, recon, floor) in &rows {
                csv += &format!("{name},{recon},{floor}\n");
            }
            std::fs::write(args.out.join("truth_by_class.csv"), csv)?;
            rows
        }
        _ => Vec::new(),
    };

    let mut columns = Vec::new();
    if let Some(t) = &truth {
        columns.push(("truth".to_string(), t.clone()));
    }
    columns.push(("uncompressed".to_string(), reference));
    columns.extend(shown.into_iter().map(|(k, v)| (format!("{} k=256", k.name()), v)));
    spacetime(&args.out.join("spacetime.png"), captured.width, captured.height, &columns)?;

    let mut s = format!("{:<9} {:<9} {:>7} {:>8} {:>8} {:>9} {:>9} {:>8} {:>7} {:>7} {:>9}\n", "basis", "rule", "value", "l2", "h1", "l2 truth", "h1 truth", "coeffs", "B/px", "ratio", "relight s");
    for r in &rows {
        let value = if r.rule == "threshold" { format!("{}%", r.value * 100.0) } else { format!("{}", r.value) };
        s += &format!(
            "{:<9} {:<9} {:>7} {:>7.3}% {:>7.3}% {:>8.3}% {:>8.3}% {:>8.1} {:>7.0} {:>7.1} {:>9.5}\n",
            r.basis, r.rule, value, r.l2 * 100.0, r.h1 * 100.0, r.l2_truth * 100.0, r.h1_truth * 100.0, r.avg_coeffs, r.bytes_per_pixel, r.ratio, r.relight_seconds
        );
    }
    if !by_class.is_empty() {
        s += &format!("\nL2 against the ground truth by class, before compression ({}):\n", method.name());
        s += &format!("{:<9} {:>13} {:>18}\n", "class", "reconstructed", "exact R on grid");
        for (name, recon, floor) in &by_class {
            s += &format!("{:<9} {:>12.3}% {:>17.3}%\n", name, recon * 100.0, floor * 100.0);
        }
    }
    let mut files: Vec<String> = ["compression.csv", "compression.json", "h1_vs_coeffs.png", "l2_vs_coeffs.png", "h1_by_threshold.png", "spacetime.png"].map(String::from).to_vec();
    if !by_class.is_empty() {
        files.push("truth_by_class.csv".into());
    }
    Ok((s, files))
}

/// The space-time images of the middle column (figure 12): for each video, the column over
/// the frames (time to the right), side by side, each scaled to its own 99th percentile.
fn spacetime(path: &std::path::Path, width: usize, height: usize, columns: &[(String, crate::eval::compression::Video)]) -> anyhow::Result<()> {
    use crate::eval::chart::{text, text_width};
    let x = width / 2;
    let frames = columns.first().map_or(0, |c| c.1.len());
    let (sx, sy) = (6usize, 4usize);
    let (cell_w, cell_h, pad, head) = (frames * sx, height * sy, 12usize, 20usize);
    let total_w = columns.len() * (cell_w.max(110) + pad) + pad;
    let mut img = image::RgbImage::from_pixel(total_w as u32, (cell_h + head + pad) as u32, image::Rgb([255, 255, 255]));
    // One exposure for all: the reference's 99th percentile.
    let mut lum: Vec<f32> = columns[0].1.iter().flat_map(|f| (0..height).map(move |y| f[y * width + x].iter().sum::<f32>() / 3.0)).collect();
    lum.sort_by(f32::total_cmp);
    let white = lum.get(lum.len() * 99 / 100).copied().filter(|v| *v > 0.0).unwrap_or(1.0);
    for (k, (name, video)) in columns.iter().enumerate() {
        let x0 = pad + k * (cell_w.max(110) + pad);
        text(&mut img, x0 as i64 + (cell_w as i64 - text_width(name, 1)) / 2, 6, name, 1, image::Rgb([0, 0, 0]));
        for (f, frame) in video.iter().enumerate() {
            for y in 0..height {
                let v = frame[y * width + x].map(|c| {
                    let t = (c / white).clamp(0.0, 1.0);
                    (t.powf(1.0 / 2.2) * 255.0) as u8
                });
                for dy in 0..sy {
                    for dx in 0..sx {
                        img.put_pixel((x0 + f * sx + dx) as u32, (head + y * sy + dy) as u32, image::Rgb(v));
                    }
                }
            }
        }
    }
    img.save_with_format(path, image::ImageFormat::Png).with_context(|| format!("cannot write {}", path.display()))
}

#[derive(Debug, clap::Args)]
pub struct CompressionArgs {
    pub dataset: std::path::PathBuf,
    /// The reconstruction to compress (as for eval).
    #[arg(long, default_value = "mba")]
    pub method: String,
    /// Frames of the rotating sliver.
    #[arg(long, default_value_t = 32)]
    pub frames: usize,
    /// The sliver's width in degrees.
    #[arg(long, default_value_t = 11.25)]
    pub width: f64,
    #[arg(long)]
    pub out: std::path::PathBuf,
}
