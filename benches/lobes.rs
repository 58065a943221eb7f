//! Relighting specular lobes: what `relight`, `view` and the studies pay per frame for a
//! field's lobes (`relight::lobe_values`, each direction's half vector computed once for
//! every lobe), beside the way it was done before (`recon::lobe::relit` per lobe, which
//! normalises two half vectors per lobe and direction), measured in the same run, with
//! the two checked bit for bit.
//!
//! 2000 lobes (`sim.toml`'s capture keeps 610 at the default rule), seen from the rig's
//! camera 35° off the zenith, of random centres, widths and colours; lit by a sliver of
//! 11.25°, an environment map (every cell of the grid lit) and a directional light.
//!
//! `cargo bench --bench lobes`.

mod common;

use common::{time, uniform};
use rayon::prelude::*;
use reflectrig::recon::lobe::{relit, Lobe};
use reflectrig::relight::lobe_values;
use reflectrig_core::lighting::{EnvMap, Lighting};
use reflectrig_core::sphere::{direction_from_theta_phi, LatLong};

const LOBES: usize = 2000;
const RUNS: usize = 15;

fn lobes() -> Vec<(usize, Lobe)> {
    let view = direction_from_theta_phi(35f64.to_radians(), 0.0);
    (0..LOBES)
        .map(|p| {
            let u = |j: u64| uniform(8 * p as u64 + j);
            let centre = direction_from_theta_phi(1.4 * u(0), std::f64::consts::TAU * u(1));
            (p, Lobe { centre, view, alpha: 0.01 + 0.14 * u(2), rgb: [u(3), u(4), u(5)] })
        })
        .collect()
}

fn main() {
    let grid = LatLong::RIG;
    let lobes = lobes();
    let (w, h) = (128, 64);
    let sky = EnvMap { width: w, height: h, data: (0..w * h).map(|i| [1.0 + (i % w) as f32 / w as f32, 0.5, 2.0 - (i / w) as f32 / h as f32]).collect() };
    let lightings = [
        ("sliver:40:11.25", Lighting::Sliver { azimuth_deg: 40.0, width_deg: 11.25 }),
        ("env (every cell)", Lighting::Env { map: std::sync::Arc::new(sky), rotation_deg: 0.0 }),
        ("dir:30:45", Lighting::Directional { theta_deg: 30.0, phi_deg: 45.0 }),
    ];
    println!("{LOBES} lobes on {} threads, median of {RUNS} frames each:", rayon::current_num_threads());
    for (name, lighting) in &lightings {
        let directions = lighting.weighted_directions(&grid).len();
        let (before, want) = time(RUNS, || {
            let weighted = lighting.weighted_directions(&grid);
            lobes.par_iter().map(|(_, l)| relit(std::slice::from_ref(l), &weighted)).collect::<Vec<_>>()
        });
        let (now, got) = time(RUNS, || lobe_values(&lobes, lighting, &grid));
        let (before, now) = (before * 1e3, now * 1e3);
        let same = got.iter().flatten().map(|v| v.to_bits()).eq(want.iter().flatten().map(|v| v.to_bits()));
        assert!(same, "{name}: the lobes' values changed");
        println!(
            "  {name:<17} {directions:>5} directions: {now:8.2} ms a frame against {before:8.2} ms per lobe as before ({:.2} times as fast), the same bits",
            before / now
        );
    }
}
