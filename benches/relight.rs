//! Relighting speed against the error it adds: one frame of a 1-megapixel field at the
//! 0.2 % rule, under a sliver and an environment map, relit by the lighting cut at
//! several error bounds (`relight --cut E`), beside exact relighting of the same field the
//! way `relight --exact` does it and this machine's streaming read bandwidth, all
//! measured in the same run. Target: 100 ms a frame at an added error of at most 0.5 %
//! (relative L2 over the frame, against exact relighting of the same field).
//!
//! The field: 4096 synthetic pixels (a matte term with texture and a GGX lobe of random
//! normal and roughness, on the rig's grid, compressed by the 0.2 % rule in f16), drawn
//! at random with a random gain into 1024 tiles of 1024 pixels, so that no two tiles
//! share bytes (the machine's caches see a whole megapixel). It is held in memory twice
//! (by pixel for the exact path, by coefficient for the cut), about 10 GB. Then the same
//! field in q9 (`process --precision q9`), relit by the cut, against the f16 field's
//! exact frames: what the smaller values cost and save (q9's words are unpacked in the
//! lanes that add them, so its frames read fewer bytes at the same rate).
//!
//! `cargo bench --bench relight`; `REFLECTRIG_BENCH_PIXELS=N` for another size;
//! `REFLECTRIG_BENCH_FIELD=FILE` relights a field file (`process`'s) the same way too.

mod common;

use std::time::Instant;

use common::{median, splitmix, time, uniform};
use rayon::prelude::*;
use reflectrig::field::by_coefficient::Coding;
use reflectrig::field::file::{Header, Precision};
use reflectrig::field::mapped::MappedField;
use reflectrig::field::{by_coefficient, Compressor, Field, Rule, Sparse};
use reflectrig::relight::mapped::relight_mapped;
use reflectrig::relight::{project_field, relight};
use reflectrig::wavelet::Kernel;
use reflectrig_core::lighting::{EnvMap, Lighting};
use reflectrig_core::sphere::LatLong;

const TILE: usize = 1024;
const DISTINCT: usize = 4096;
const CUTS: [f64; 5] = [0.0005, 0.001, 0.002, 0.003, 0.005];

/// Pixel k's reflectance on the grid: texture-modulated Lambert plus a GGX lobe about a
/// random normal seen from the zenith.
fn pixel(grid: &LatLong, k: u64) -> [Vec<f32>; 3] {
    let u = |j: u64| uniform(k * 16 + j);
    let albedo = [0.2 + 0.6 * u(0), 0.2 + 0.6 * u(1), 0.2 + 0.6 * u(2)];
    let (tilt, turn) = (0.6 * u(3), std::f64::consts::TAU * u(4));
    let normal = [tilt.sin() * turn.cos(), tilt.sin() * turn.sin(), tilt.cos()];
    let alpha = 0.05 + 0.4 * u(5);
    let ks = 0.5 * u(6);
    let (a2, view) = (alpha * alpha, [0.0, 0.0, 1.0]);
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut out = [vec![0f32; grid.len()], vec![0f32; grid.len()], vec![0f32; grid.len()]];
    for i in 0..grid.len() {
        let d = grid.direction(i / grid.cols, i % grid.cols);
        let cos = dot(normal, d).max(0.0);
        let h = [d[0] + view[0], d[1] + view[1], d[2] + view[2]];
        let hn = dot(h, h).sqrt().max(1e-12);
        let nh = (dot(normal, h) / hn).max(0.0);
        let ggx = a2 / (std::f64::consts::PI * (nh * nh * (a2 - 1.0) + 1.0).powi(2));
        let texture = 1.0 + 0.1 * (7.0 * d[0] + 3.0 * u(7)).sin() * (5.0 * d[1]).cos();
        for (c, ch) in out.iter_mut().enumerate() {
            ch[i] = ((albedo[c] / std::f64::consts::PI * texture + ks * ggx / 4.0) * cos) as f32;
        }
    }
    out
}

fn relative_l2(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let (mut num, mut den) = (0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        for c in 0..3 {
            num += f64::from(x[c] - y[c]).powi(2);
            den += f64::from(y[c]).powi(2);
        }
    }
    (num / den.max(f64::MIN_POSITIVE)).sqrt()
}

/// A sky: a bright sun, a horizon glow and a blue gradient, 512 × 256.
fn sky() -> EnvMap {
    let (w, h) = (512, 256);
    let data = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f64 / w as f64, (i / w) as f64 / h as f64);
            let sun = if (x - 0.3).abs() < 0.01 && (y - 0.2).abs() < 0.02 { 2000.0 } else { 0.0 };
            let glow = (-(y - 0.5).abs() * 12.0).exp() * 3.0;
            [(0.3 + glow + sun) as f32, (0.5 + glow + sun) as f32, (1.2 - y + 0.5 * glow + sun) as f32]
        })
        .collect();
    EnvMap { width: w, height: h, data }
}

/// Times one lighting on both layouts and prints a row per cut; hands back the frame
/// with every coefficient. The added error is against that frame; with `against`
/// (another field's exact frame), the distance from it too.
#[allow(clippy::too_many_arguments)]
fn rows(
    name: &str,
    pixel_major: Option<&Field>,
    mapped: &MappedField,
    kernel: Kernel,
    grid: &LatLong,
    lighting: &Lighting,
    stream: f64,
    against: Option<&[[f32; 3]]>,
) -> Vec<[f32; 3]> {
    let light = project_field(kernel, mapped.header.lattice.as_ref(), grid, &lighting.on_grid(grid));
    let all = mapped.cut(&light, 0.0);
    let (t_all, own) = time(3, || relight_mapped(mapped, &all.coefficients).expect("relight"));
    if let Some(against) = against {
        println!(
            "  {name} ({}): all {} coefficients: {:.1} ms, {:.3} % from the f16 field's exact frame",
            mapped.precision(),
            all.candidates,
            t_all * 1e3,
            relative_l2(&own, against) * 100.0
        );
    } else if let Some(field) = pixel_major {
        let (t_exact, reference) = time(3, || relight(field, &light));
        println!(
            "  {name}: exact (--exact, by pixel) {:.1} ms; by coefficient, all {} coefficients the lighting and field share: {:.1} ms (differs from exact by {:.1e})",
            t_exact * 1e3,
            all.candidates,
            t_all * 1e3,
            relative_l2(&own, &reference)
        );
    } else {
        println!("  {name}: by coefficient, all {} coefficients the lighting and field share: {:.1} ms", all.candidates, t_all * 1e3);
    }
    for e in CUTS {
        let (t, (kept, image)) = time(5, || {
            let kept = mapped.cut(&light, e);
            let image = relight_mapped(mapped, &kept.coefficients).expect("relight");
            (kept, image)
        });
        let read: usize = read_bytes(mapped, &kept.coefficients);
        // Against another field's exact frame: the cut's own error, then the distance.
        let from_other = against.map(|a| format!(" ({:.3} % from the f16 field's exact frame)", relative_l2(&image, a) * 100.0)).unwrap_or_default();
        println!(
            "    --cut {e:<6}  {:>7.1} ms   kept {:>4}   estimated {:.3} %   added error {:.3} %{from_other}   {:.1} GB/s read ({:.0} % of streaming)",
            t * 1e3,
            kept.coefficients.len(),
            kept.estimate * 100.0,
            relative_l2(&image, &own) * 100.0,
            read as f64 / t / 1e9,
            100.0 * read as f64 / t / stream
        );
    }
    own
}

/// The bytes of the runs a cut reads.
fn read_bytes(field: &MappedField, kept: &[(u16, [f32; 3])]) -> usize {
    (0..field.tiles().len())
        .into_par_iter()
        .map(|t| {
            let Some(tile) = field.tile(t) else { return 0 };
            kept.iter().filter_map(|&(i, _)| tile.find(i).and_then(|k| tile.run(k))).map(|r| r.values.len() + r.holders.bytes().len()).sum::<usize>()
        })
        .sum()
}

fn main() {
    let pixels: usize = std::env::var("REFLECTRIG_BENCH_PIXELS").ok().and_then(|v| v.parse().ok()).unwrap_or(1 << 20);
    let grid = LatLong::RIG;
    let kernel = Kernel::Cdf97;

    // Baseline: streaming read bandwidth, a parallel sum over 1 GiB.
    let big: Vec<f32> = (0..(1usize << 28)).into_par_iter().map(|i| (i % 7) as f32).collect();
    let (seconds, _) = time(5, || big.par_chunks(1 << 16).map(|c| c.iter().sum::<f32>()).sum::<f32>());
    let stream = (big.len() * 4) as f64 / seconds;
    drop(big);

    let compressor = Compressor::new(kernel, grid, Rule::Threshold(0.002));
    let t = Instant::now();
    let distinct: Vec<Sparse> = (0..DISTINCT as u64).into_par_iter().map(|k| compressor.compress(pixel(&grid, k))).collect();
    let coefficients = distinct.iter().map(|p| p.indices.len()).sum::<usize>() as f64 / DISTINCT as f64;
    let tiles = pixels.div_ceil(TILE);
    let tile_pixels: Vec<Vec<Sparse>> = (0..tiles as u64)
        .into_par_iter()
        .map(|t| {
            let n = TILE.min(pixels - t as usize * TILE);
            (0..n as u64)
                .map(|p| {
                    let seed = splitmix(t << 20 | p);
                    let mut px = distinct[(seed % DISTINCT as u64) as usize].clone();
                    let gain = 0.5 + 1.5 * uniform(seed) as f32;
                    px.values.iter_mut().for_each(|v| *v *= gain);
                    px
                })
                .collect()
        })
        .collect();
    let header = Header {
        width: pixels,
        height: 1,
        grid_cols: grid.cols,
        grid_rows: grid.rows,
        basis: "cdf97".into(),
        method: "synthetic".into(),
        rule: "threshold".into(),
        value: 0.002,
        precision: Precision::F16,
        directions: String::new(),
        source: "benches/relight.rs".into(),
        tile_pixels: TILE,
        part: None,
        lattice: None,
        denoise: None,
        lobes: None,
    };
    let encoded: Vec<Vec<u8>> = tile_pixels.par_iter().map(|t| by_coefficient::encode(t, Precision::F16).expect("encode")).collect();
    let mapped = MappedField::from_tiles(header, &encoded).expect("layout");
    drop(encoded);
    let mut field = Field::new(pixels, 1, Precision::F16);
    for t in &tile_pixels {
        for p in t {
            field.push(p);
        }
    }
    drop(tile_pixels);
    println!(
        "relight one frame: {pixels} pixels, {coefficients:.0} coefficients per pixel on average (0.2 % rule, f16), {:.1} GB by coefficient; made in {:.0} s",
        mapped.bytes() as f64 / 1e9,
        t.elapsed().as_secs_f64()
    );
    println!("  streaming read {:.1} GB/s (a parallel sum over 1 GiB); times are medians", stream / 1e9);
    let lightings = [
        ("sliver 11.25° at 30°", Lighting::Sliver { azimuth_deg: 30.0, width_deg: 11.25 }),
        ("sky (sun and glow)", Lighting::Env { map: std::sync::Arc::new(sky()), rotation_deg: 40.0 }),
        ("directional 40°, 30°", Lighting::Directional { theta_deg: 40.0, phi_deg: 30.0 }),
    ];
    let exact: Vec<Vec<[f32; 3]>> = lightings.iter().map(|(name, lighting)| rows(name, Some(&field), &mapped, kernel, &grid, lighting, stream, None)).collect();
    drop(field);
    // The same field in q9, from the f16 tiles.
    let q9: Vec<Vec<u8>> = (0..mapped.tiles().len())
        .into_par_iter()
        .map(|t| by_coefficient::encode(&mapped.tile(t).expect("tile").decode().expect("decode"), Precision::Q9).expect("encode"))
        .collect();
    let header = Header { precision: Precision::Q9, ..mapped.header.clone() };
    let f16_bytes = mapped.bytes();
    drop(mapped);
    let mapped = MappedField::from_tiles(header, &q9).expect("layout");
    drop(q9);
    println!("the same field in q9: {:.1} GB by coefficient ({:.0} % of f16's)", mapped.bytes() as f64 / 1e9, 100.0 * mapped.bytes() as f64 / f16_bytes as f64);
    for ((name, lighting), exact) in lightings.iter().zip(&exact) {
        rows(name, None, &mapped, kernel, &grid, lighting, stream, Some(exact));
    }
    drop(mapped);

    if let Ok(path) = std::env::var("REFLECTRIG_BENCH_FIELD") {
        let path = std::path::Path::new(&path);
        let field = reflectrig::field::file::Reader::open(path).and_then(|mut r| r.read_all()).expect("REFLECTRIG_BENCH_FIELD: a field file");
        let mapped = reflectrig::field::mapped::open(path).expect("REFLECTRIG_BENCH_FIELD: a field file");
        let kernel: Kernel = mapped.header.basis.parse().expect("basis");
        let grid = LatLong { cols: mapped.header.grid_cols, rows: mapped.header.grid_rows };
        println!(
            "{}: {} × {} pixels, {:.0} coefficients per pixel on average",
            path.display(),
            mapped.header.width,
            mapped.header.height,
            field.average_coefficients()
        );
        for (name, lighting) in &lightings {
            rows(name, Some(&field), &mapped, kernel, &grid, lighting, stream, None);
        }
        // The same tiles with holders as lists (version 4) and as bitmaps where smaller
        // (version 5), in f16, and in q9: the default cut of the sliver, alternated.
        let decoded: Vec<Vec<Sparse>> = (0..mapped.tiles().len()).into_par_iter().map(|t| mapped.tile(t).expect("tile").decode().expect("decode")).collect();
        let codings =
            [("f16, lists", Coding::of(4, Precision::F16)), ("f16, bitmaps", Coding::of(5, Precision::F16)), ("q9, bitmaps", Coding::of(5, Precision::Q9))];
        let fields: Vec<(&str, MappedField)> = codings
            .iter()
            .map(|&(name, coding)| {
                let encoded: Vec<Vec<u8>> = decoded.par_iter().map(|t| by_coefficient::encode_as(t, coding).expect("encode")).collect();
                (name, MappedField::from_coded_tiles(Header { precision: coding.precision, ..mapped.header.clone() }, &encoded, coding).expect("layout"))
            })
            .collect();
        let light = project_field(kernel, mapped.header.lattice.as_ref(), &grid, &lightings[0].1.on_grid(&grid));
        let mut times = vec![Vec::new(); fields.len()];
        for _ in 0..7 {
            for (f, (_, m)) in fields.iter().enumerate() {
                let kept = m.cut(&light, 0.001);
                times[f].push(time(1, || relight_mapped(m, &kept.coefficients).expect("relight")).0);
            }
        }
        for ((name, m), t) in fields.iter().zip(times) {
            println!("  {}, --cut 0.001, {name}: {:.2} ms, {:.0} MB of tiles", lightings[0].0, median(t) * 1e3, m.bytes() as f64 / 1e6);
        }
    }
}
