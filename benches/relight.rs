//! Relighting speed: one frame of a synthetic 1-megapixel field with 500 coefficients per
//! pixel (f16 values, as files store them), against this machine's streaming read
//! bandwidth measured in the same run (a parallel sum over 1 GiB). Target: under 0.5 s a
//! frame. Beside it, what f16 costs in accuracy: the largest relative difference from the
//! same field held in f32, over its first 100 000 pixels.
//!
//! `cargo bench --bench relight` (needs about 5 GB of memory); `REFLECTRIG_BENCH_PIXELS=N`
//! for another size.

use std::time::Instant;

use rayon::prelude::*;
use reflectrig::field::{Field, Values};
use reflectrig::relight::{project, relight, LightSpec};
use reflectrig::wavelet::Kernel;
use reflectrig_core::sphere::LatLong;

const PER_PIXEL: usize = 500;

fn field(pixels: usize, f16: bool) -> Field {
    let grid = LatLong::RIG;
    let stride = grid.len() / PER_PIXEL;
    let indices: Vec<u16> = (0..pixels * PER_PIXEL).into_par_iter().map(|e| ((e % PER_PIXEL) * stride + (e / PER_PIXEL * 7) % stride) as u16).collect();
    let value = |e: usize| ((e * 2_654_435_761) % 1000) as f32 / 1000.0 - 0.3;
    let values = if f16 {
        // Values already in [−1, 1]: every pixel's scale is 1.
        Values::F16 { values: (0..3 * pixels * PER_PIXEL).into_par_iter().map(|e| half::f16::from_f32(value(e))).collect(), scales: vec![1.0; pixels] }
    } else {
        Values::F32((0..3 * pixels * PER_PIXEL).into_par_iter().map(value).collect())
    };
    Field { width: pixels, height: 1, offsets: (0..=pixels).map(|p| p * PER_PIXEL).collect(), indices, values }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let pixels: usize = std::env::var("REFLECTRIG_BENCH_PIXELS").ok().and_then(|v| v.parse().ok()).unwrap_or(1 << 20);
    let grid = LatLong::RIG;
    let light = project(Kernel::Cdf97, &grid, &LightSpec::Sliver { azimuth_deg: 30.0, width_deg: 11.25 }.frames(&grid).expect("sliver")[0]);

    // Baseline: streaming read bandwidth, a parallel sum over 1 GiB.
    let big: Vec<f32> = (0..(1usize << 28)).into_par_iter().map(|i| (i % 7) as f32).collect();
    let stream = median(
        (0..5)
            .map(|_| {
                let t = Instant::now();
                let s: f32 = big.par_chunks(1 << 16).map(|c| c.iter().sum::<f32>()).sum();
                std::hint::black_box(s);
                (big.len() * 4) as f64 / t.elapsed().as_secs_f64()
            })
            .collect(),
    );
    drop(big);

    let f = field(pixels, true);
    let bytes = (f.indices.len() * 2 + f.indices.len() * 3 * 2 + f.offsets.len() * 12) as f64;
    let times: Vec<f64> = (0..5)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(relight(&f, &light));
            t.elapsed().as_secs_f64()
        })
        .collect();
    let frame = median(times);
    let check = pixels.min(100_000);
    let image16 = relight(
        &Field {
            width: check,
            height: 1,
            offsets: f.offsets[..=check].to_vec(),
            indices: f.indices[..check * PER_PIXEL].to_vec(),
            values: match &f.values {
                Values::F16 { values, scales } => Values::F16 { values: values[..3 * check * PER_PIXEL].to_vec(), scales: scales[..check].to_vec() },
                Values::F32(v) => Values::F32(v[..3 * check * PER_PIXEL].to_vec()),
            },
        },
        &light,
    );
    drop(f);
    let image32 = relight(&field(check, false), &light);
    let worst = image16.iter().zip(&image32).flat_map(|(a, b)| (0..3).map(move |c| ((a[c] - b[c]).abs() / b[c].abs().max(1e-6)) as f64)).fold(0.0, f64::max);
    println!("relight one frame: {pixels} pixels × {PER_PIXEL} coefficients (f16), median of 5");
    println!("  frame time       {:.3} s (target < 0.5 s for 1 megapixel)", frame);
    println!(
        "  bandwidth        {:.1} GB/s effective, streaming read {:.1} GB/s: {:.0} % of it",
        bytes / frame / 1e9,
        stream / 1e9,
        100.0 * bytes / frame / stream
    );
    println!("  f16 vs f32       largest relative difference {:.2e} over {check} pixels", worst);
}
