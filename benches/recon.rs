//! Reconstruction speed beside the accuracy it buys: every method on a tile of 64 × 64
//! object pixels of the `sim.toml` spheres scene (1280 exact samples each, from the
//! simulator), reconstructed to the 256 × 64 grid, in the same run as two baselines:
//!
//! - per pixel: what a per-pixel program does, building the method for each pixel
//!   (neighbour searches, triangulation, factorisations) and applying it to that pixel;
//! - untiled: the shared operator, but applied one pixel at a time.
//!
//! Each line prints pixels per second, the speed-up over both baselines, and E_avg of the
//! method on the same pixels (from the 320 regular samples). Targets: every operator at
//! least 5 × its per-pixel form; MBA to the grid at a rate that does 1 megapixel in 60 s.
//!
//! Then the dense product of the global methods (PTM, SH, HSH, the wavelet interpolation's
//! separable steps) against the kernel it replaced, one multiply-add of a weight over a
//! row of lanes at a time, on a matrix of the shape of SH25's projection over tiles: both
//! rates, and the check that both give the same bits.
//!
//! `cargo bench --bench recon` (about 2 minutes on 2 cores); `REFLECTRIG_BENCH_METHODS=zoh,mba`
//! runs only those.

use std::time::Instant;

use rayon::prelude::*;
use reflectrig::eval::e_avg;
use reflectrig::recon::operator::{Dense, Operator};
use reflectrig::recon::tile::{apply_tiles, SampleStack};
use reflectrig::recon::{self, Target};
use reflectrig::rig::DirectionSet;
use reflectrig_core::sphere::LatLong;
use reflectrig_sim::config::SimConfig;
use reflectrig_sim::optics::Optics;

const SIDE: usize = 64;

fn stack() -> SampleStack {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-configs/sim.toml")).expect("rig-configs/sim.toml");
    let config = SimConfig::parse(&text).expect("valid").expect("a [simulator] section");
    let optics = Optics::new(&config);
    let object: Vec<usize> = (0..optics.pixels()).filter(|&p| optics.view.surfaces[p].is_some()).collect();
    // A 64 × 64 block's worth of object pixels, spread over the object.
    let step = (object.len() / (SIDE * SIDE)).max(1);
    let pixels: Vec<usize> = object.iter().step_by(step).take(SIDE * SIDE).copied().collect();
    let directions = DirectionSet::nominal(32, 40).directions().to_vec();
    let per_sample: Vec<Vec<f32>> = directions.par_iter().map(|&d| pixels.iter().flat_map(|&p| optics.reflectance(p, d).map(|v| v as f32)).collect()).collect();
    let n = directions.len() * pixels.len();
    SampleStack { directions, pixels: pixels.len(), values: per_sample.concat(), valid: vec![true; n] }
}

fn main() {
    let started = Instant::now();
    let stack = stack();
    eprintln!("{} pixels × {} samples from the simulator in {:.1} s", stack.pixels, stack.samples(), started.elapsed().as_secs_f64());
    let grid = Target::Grid(LatLong::RIG);
    let subset = DirectionSet::nominal(32, 40).regular_subset();
    let names = std::env::var("REFLECTRIG_BENCH_METHODS").unwrap_or_else(|_| "all".into());
    println!(
        "{:<10} {:>8} {:>11} {:>11} {:>9} {:>11} {:>9} {:>8}",
        "method", "build s", "tiled px/s", "per-px px/s", "speed-up", "untiled px/s", "speed-up", "E_avg"
    );
    for method in recon::parse_list(&names).expect("method list") {
        // Tiled: the shared operator over every pixel (its build timed on its own).
        let t = Instant::now();
        let op = method.operator(&stack.directions, &grid).expect("operator");
        let build = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (sums, _) = apply_tiles(method.as_ref(), op.as_ref(), &stack, &grid, |_, out| out.iter().map(|&v| f64::from(v)).sum::<f64>()).expect("tiles");
        let tiled = t.elapsed().as_secs_f64().max(1e-9);
        let checksum: f64 = sums.iter().sum();
        // Per pixel: build and apply for each pixel, as many pixels as fit in ~2 s.
        let rate = |f: &(dyn Fn(usize) -> f64 + Sync)| -> f64 {
            let t = Instant::now();
            let mut done = 0;
            while t.elapsed().as_secs_f64() < 2.0 && done < stack.pixels {
                let batch = (done + 2).min(stack.pixels);
                let s: f64 = (done..batch).into_par_iter().map(f).sum();
                std::hint::black_box(s);
                done = batch;
            }
            done as f64 / t.elapsed().as_secs_f64()
        };
        let pixel_input = |p: usize| -> Vec<f32> { (0..stack.samples()).flat_map(|s| stack.rgb(s, p)).collect() };
        let per_pixel = rate(&|p| {
            let op = method.operator(&stack.directions, &grid).expect("operator");
            let mut out = vec![0f32; grid.len() * 3];
            op.apply(&pixel_input(p), 3, &mut out);
            out.iter().map(|&v| f64::from(v)).sum()
        });
        let untiled = rate(&|p| {
            let mut out = vec![0f32; grid.len() * 3];
            op.apply(&pixel_input(p), 3, &mut out);
            out.iter().map(|&v| f64::from(v)).sum()
        });
        let (errors, _, _) = e_avg::pixel_errors(method.as_ref(), &stack, &subset).expect("E_avg");
        let e = e_avg::rows(&method.name(), &errors, None, 0.0)[0].e_avg;
        let px_s = stack.pixels as f64 / tiled;
        println!(
            "{:<10} {:>8.3} {:>11.0} {:>11.1} {:>8.0}× {:>11.0} {:>8.1}× {:>7.2}%",
            method.name(),
            build,
            px_s,
            per_pixel,
            px_s / per_pixel,
            untiled,
            px_s / untiled,
            e * 100.0
        );
        if method.name() == "mba" {
            println!("           1 megapixel to the 256 × 64 grid: {:.0} s at this rate (target < 60 s)", 1e6 / px_s);
        }
        std::hint::black_box(checksum);
    }
    dense_product(&stack);
}

/// The dense product before its register-blocked kernel: for each output row, one
/// `out += w · x` over the lanes per weight (zeros skipped).
fn dense_by_rows(m: &Dense, input: &[f32], lanes: usize, out: &mut [f32]) {
    out.fill(0.0);
    for (r, o) in out.chunks_exact_mut(lanes).enumerate() {
        for c in 0..m.cols {
            let w = m.get(r, c);
            if w != 0.0 {
                for (o, &x) in o.iter_mut().zip(&input[c * lanes..(c + 1) * lanes]) {
                    *o += w * x;
                }
            }
        }
    }
}

/// A dense product: matrix, input, lanes, output.
type Product<'a> = dyn Fn(&Dense, &[f32], usize, &mut [f32]) + Sync + 'a;

/// A 325 × 1280 matrix (the shape of SH25's projection: 325 coefficients from the 1280
/// samples; its weights made up) over the stack's pixels a tile of 16 (48 lanes) at a
/// time, by [`Dense`]'s kernel and by [`dense_by_rows`].
fn dense_product(stack: &SampleStack) {
    let terms = 325;
    let m = Dense::from_fn(terms, stack.samples(), |r, c| ((r * 131 + c * 71) % 997) as f64 / 997.0 - 0.5);
    let lanes = 48;
    let tiles: Vec<Vec<f32>> =
        (0..stack.pixels / 16).map(|t| (0..stack.samples()).flat_map(|s| (16 * t..16 * t + 16).flat_map(move |p| stack.rgb(s, p))).collect()).collect();
    let run = |f: &Product<'_>| -> (f64, Vec<u32>) {
        let t = Instant::now();
        let outs: Vec<Vec<f32>> = tiles
            .par_iter()
            .map(|x| {
                let mut out = vec![0f32; terms * lanes];
                f(&m, x, lanes, &mut out);
                out
            })
            .collect();
        let seconds = t.elapsed().as_secs_f64().max(1e-9);
        (16.0 * tiles.len() as f64 / seconds, outs.concat().iter().map(|v| v.to_bits()).collect())
    };
    let (blocked, bits) = run(&|m, x, lanes, out| m.apply(x, lanes, out));
    let (by_rows, want) = run(&dense_by_rows);
    assert_eq!(bits, want, "the kernels disagree");
    println!(
        "dense product, {terms} × {} over tiles of 16 pixels: {blocked:.0} px/s against {by_rows:.0} px/s one weight at a time ({:.2}×), the same bits",
        stack.samples(),
        blocked / by_rows
    );
}
