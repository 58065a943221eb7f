//! `reflectrig process` at three image sizes, on synthetic datasets (a matte sphere with a
//! glossy lobe at the rig's 1280 directions, every pixel an object pixel): about 0.05 and
//! 0.25 megapixels, and 1 megapixel with `REFLECTRIG_BENCH_1MP=1` (11.4 GB of samples,
//! about 6 minutes to write here). For each it prints object pixels per second, peak
//! memory, the temporary disk the run took beside its field (none: the samples are read
//! in place), and the share of thread time in each stage, beside the MBA operator alone on
//! the same directions and the 9/7 transform alone in the same run (and the rate of both in
//! turn, which bounds `process`'s). Time should grow with the pixels and memory should not.
//!
//! `cargo bench --bench process` (about 6 minutes on 2 cores without the 1 MP size).
//! The datasets go to a temporary folder (`TMPDIR`), one at a time.
//!
//! `REFLECTRIG_BENCH_LOBES=DATASET` instead times `process` on that dataset with
//! `--lobes` against without, in turns (three rounds), and prints the ratio of the
//! medians: what specular lobes cost (issue 18 asks for at most 1.5 times).

mod common;

use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use reflectrig::recon::{Method, Target};
use reflectrig::rig::DirectionSet;
use reflectrig_core::sphere::LatLong;

/// Bytes under `dir`.
fn size_of(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|entries| entries.flatten().map(|e| if e.path().is_dir() { size_of(&e.path()) } else { e.metadata().map_or(0, |m| m.len()) }).sum())
        .unwrap_or(0)
}

/// `pixels` pixels a tile of `tile` at a time on every thread, as `process` runs its
/// stages, each tile through `stage` (which returns a value of its result, so that the work
/// is not left out); pixels per second.
fn per_second(pixels: usize, tile: usize, stage: impl Fn() -> f32 + Sync) -> f64 {
    let t = Instant::now();
    let sum: f64 = (0..pixels.div_ceil(tile)).into_par_iter().map(|_| f64::from(stage())).sum();
    assert!(sum.is_finite());
    pixels as f64 / t.elapsed().as_secs_f64()
}

/// MBA alone: its shared operator applied to `pixels` pixels of made-up samples, tile by
/// tile on every thread, as `process` applies it; pixels per second.
fn mba_alone(pixels: usize) -> f64 {
    let directions = DirectionSet::nominal(32, 40).directions().to_vec();
    let target = Target::Grid(LatLong::RIG);
    let op = Method::Mba.reconstruction(&reflectrig_core::sphere::CameraFrame::IDENTITY).operator(&directions, &target).expect("operator");
    let tile = reflectrig::recon::tile::tile_pixels(target.len());
    let lanes = 3 * tile;
    let input: Vec<f32> = (0..directions.len() * lanes).map(|i| ((i * 7919) % 1000) as f32 / 1000.0).collect();
    per_second(pixels, tile, || {
        let mut out = vec![0f32; target.len() * lanes];
        op.apply(&input, lanes, &mut out);
        out[lanes + 1]
    })
}

/// The 9/7 transform alone, on `pixels` pixels of made-up grid values, tile by tile on
/// every thread, as `process` runs it after the operator; pixels per second.
fn transform_alone(pixels: usize) -> f64 {
    let grid = LatLong::RIG;
    let compressor = reflectrig::field::Compressor::new(reflectrig::wavelet::Kernel::Cdf97, grid, reflectrig::field::Rule::Threshold(0.002));
    let tile = reflectrig::recon::tile::tile_pixels(grid.len());
    let lanes = 3 * tile;
    let values: Vec<f32> = (0..grid.len() * lanes).map(|i| ((i * 7919) % 1000) as f32 / 1000.0).collect();
    per_second(pixels, tile, || {
        let mut data = values.clone();
        compressor.transform_lanes(&mut data, lanes);
        data[lanes + 1]
    })
}

/// `process` of `dataset` into `field`, with `extra` arguments: its wall time and its
/// report's stage shares.
fn timed_process(dataset: &str, field: &Path, extra: &[&str]) -> (f64, String) {
    let t = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_reflectrig"))
        .args(["process", dataset, "--method", "mba", "--basis", "cdf97", "--threshold", "0.002"])
        .args(extra)
        .args(["--out", field.to_str().unwrap_or_default()])
        .env("RUST_LOG", "warn")
        .output()
        .expect("process");
    let seconds = t.elapsed().as_secs_f64();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    (seconds, stdout.split("time by stage: ").nth(1).and_then(|s| s.split(';').next()).unwrap_or("?").to_string())
}

/// `process --lobes` against `process`, in turns on the same dataset.
fn lobes_against_none(dataset: &str) {
    let root = tempfile::tempdir().expect("temp dir");
    let field = root.path().join("field");
    let (mut with, mut without) = (Vec::new(), Vec::new());
    for round in 1..=3 {
        let (plain, stages) = timed_process(dataset, &field, &[]);
        println!("round {round}: without lobes {plain:.1} s ({stages})");
        let (lobed, stages) = timed_process(dataset, &field, &["--lobes"]);
        println!("round {round}: with lobes    {lobed:.1} s ({stages})");
        without.push(plain);
        with.push(lobed);
    }
    let (a, b) = (common::median(with), common::median(without));
    println!("process --lobes: {a:.1} s against {b:.1} s without (medians of 3): {:.2} times", a / b);
}

fn main() {
    if let Ok(dataset) = std::env::var("REFLECTRIG_BENCH_LOBES") {
        lobes_against_none(&dataset);
        return;
    }
    let root = tempfile::tempdir().expect("temp dir");
    let mut sizes = vec![(256, 192), (576, 432)];
    if std::env::var("REFLECTRIG_BENCH_1MP").is_ok_and(|v| v == "1") {
        sizes.push((1152, 864));
    }
    // The two stages every pixel of `--method mba` goes through, alone: together they bound
    // what `process` can reach, were reading, selection and writing free.
    let (mba, transform) = (mba_alone(16_384), transform_alone(16_384));
    println!("MBA operator alone: {mba:.0} px/s; 9/7 transform alone: {transform:.0} px/s; both: {:.0} px/s", 1.0 / (1.0 / mba + 1.0 / transform));
    println!(
        "{:>9} {:>8} {:>9} {:>9} {:>9} {:>10}  thread time by stage (read, reconstruct, transform, select, write)",
        "image", "pixels", "seconds", "px/s", "peak MB", "temp disk"
    );
    let mut rows = Vec::new();
    for (w, h) in sizes {
        let data = root.path().join(format!("synthetic-{w}x{h}"));
        let t = Instant::now();
        reflectrig::dataset::synthetic::write(&data, w, h).expect("synthetic dataset");
        eprintln!("{w}×{h}: {:.1} GB of samples written in {:.0} s", size_of(&data) as f64 / 1e9, t.elapsed().as_secs_f64());
        let out_dir = root.path().join(format!("out-{w}x{h}"));
        std::fs::create_dir_all(&out_dir).expect("out folder");
        let field = out_dir.join("field");
        // The output folder's largest size while the run lasts, less the field at the end.
        let (done, peak) = (AtomicBool::new(false), AtomicU64::new(0));
        let stdout = std::thread::scope(|s| {
            s.spawn(|| {
                while !done.load(Ordering::Relaxed) {
                    peak.fetch_max(size_of(&out_dir), Ordering::Relaxed);
                    std::thread::sleep(std::time::Duration::from_millis(100));
                }
            });
            let out = Command::new(env!("CARGO_BIN_EXE_reflectrig"))
                .args(["process", data.to_str().unwrap_or_default(), "--method", "mba", "--basis", "cdf97", "--threshold", "0.002"])
                .args(["--out", field.to_str().unwrap_or_default()])
                .env("RUST_LOG", "warn")
                .output()
                .expect("process");
            done.store(true, Ordering::Relaxed);
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            String::from_utf8_lossy(&out.stdout).to_string()
        });
        let temp = peak.load(Ordering::Relaxed).saturating_sub(std::fs::metadata(&field).map_or(0, |m| m.len()));
        // "…, S s" then "N object pixels per second; time by stage: …; peak memory M MB"
        let seconds: f64 = stdout.lines().next().and_then(|l| l.rsplit(", ").next()).and_then(|s| s.trim_end_matches(" s").parse().ok()).unwrap_or(f64::NAN);
        let rate: f64 = stdout.lines().nth(1).and_then(|l| l.split(' ').next()).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN);
        let stages = stdout.split("time by stage: ").nth(1).and_then(|s| s.split(';').next()).unwrap_or("?").to_string();
        let peak_mb: f64 = stdout.split("peak memory ").nth(1).and_then(|s| s.split(' ').next()).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN);
        println!("{:>9} {:>8} {:>9.1} {:>9.0} {:>9.0} {:>8} B  {stages}", format!("{w}×{h}"), w * h, seconds, rate, peak_mb, temp);
        rows.push((w * h, seconds, peak_mb));
        std::fs::remove_dir_all(&data).ok();
        std::fs::remove_dir_all(&out_dir).ok();
    }
    let (first, last) = (rows[0], rows[rows.len() - 1]);
    println!(
        "{:.1} × the pixels: {:.2} × the time per pixel, {:.2} × the peak memory",
        last.0 as f64 / first.0 as f64,
        (last.1 / last.0 as f64) / (first.1 / first.0 as f64),
        last.2 / first.2
    );
}
