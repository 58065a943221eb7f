//! What the benchmarks share: a fixed stream of made-up numbers, and the median time of a
//! few runs. Each bench takes what it needs with `mod common;`.

#![allow(dead_code)]

use std::time::Instant;

/// splitmix64: a fixed, well-mixed stream, so that every run times the same data.
pub fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// A number in [0, 1) from `seed`.
pub fn uniform(seed: u64) -> f64 {
    (splitmix(seed) >> 11) as f64 / (1u64 << 53) as f64
}

pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `f` run `runs` times: the median of its times in seconds, and its last result.
pub fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut out = None;
    let t: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            out = Some(std::hint::black_box(f()));
            t.elapsed().as_secs_f64()
        })
        .collect();
    (median(t), out.expect("runs > 0"))
}
