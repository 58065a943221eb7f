//! Relighting a field laid out by coefficient ([`MappedField`]) under a cut lighting:
//! per tile, for each kept lighting coefficient the tile holds, its run of values is
//! added into the tile's pixels, then each pixel is multiplied by its scale. The work and
//! the memory read follow the kept coefficients, not the pixels' kept coefficients.

use rayon::prelude::*;

use crate::field::by_coefficient::{q9_values, widen, Holders, Tile};
use crate::field::file::Precision;
use crate::field::mapped::MappedField;

/// A tile that cannot be relit: a run whose CRC does not match, a run outside it, or a
/// scale that is not a positive finite number (which no field file is written with).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Damaged {
    pub tile: usize,
}

/// Asks the memory for `bytes` ahead of their use, so that the next run streams in while
/// this one is added (the hardware's prefetcher starts over at each run).
#[inline]
fn prefetch(bytes: &[u8]) {
    #[cfg(target_arch = "x86_64")]
    for line in bytes.chunks(64) {
        // SAFETY: a prefetch is a hint: it reads nothing into the program and never faults;
        // SSE is part of every x86-64 target.
        unsafe { std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(line.as_ptr().cast()) };
    }
}

/// Buffers a worker reuses from tile to tile: the runs a tile matches, and a run's values
/// widened to f32.
#[derive(Default)]
struct Scratch {
    matched: Vec<(usize, [f32; 3])>,
    widened: Vec<f32>,
}

/// Adds each of `values` × l into its holder's pixel of `out`, holder by holder; `None`
/// if a holder is outside the tile or the values end before the holders (a file whose
/// CRCs match was written so, but a crafted one need not be). The values come as an
/// iterator zipped with the holders, which keeps the loops free of index checks.
#[inline(always)]
fn accumulate(holders: &Holders<'_>, out: &mut [[f32; 3]], l: [f32; 3], mut values: impl Iterator<Item = [f32; 3]>) -> Option<()> {
    let add = |o: &mut [f32; 3], v: [f32; 3]| {
        o[0] += v[0] * l[0];
        o[1] += v[1] * l[1];
        o[2] += v[2] * l[2];
    };
    match *holders {
        Holders::All => out.iter_mut().zip(values).for_each(|(o, v)| add(o, v)),
        Holders::List(list) => match bytemuck::try_cast_slice::<u8, u16>(list) {
            // In place where the map aligns them (it does: tiles start at multiples of 8).
            Ok(h) if cfg!(target_endian = "little") => {
                for (&p, v) in h.iter().zip(values) {
                    add(out.get_mut(usize::from(p))?, v);
                }
            }
            _ => {
                for (b, v) in list.chunks_exact(2).zip(values) {
                    add(out.get_mut(usize::from(u16::from_le_bytes([b[0], b[1]])))?, v);
                }
            }
        },
        Holders::Bitmap(bits) => {
            for (w, b) in bits.chunks_exact(2).enumerate() {
                let mut word = u16::from_le_bytes([b[0], b[1]]);
                while word != 0 {
                    add(out.get_mut(16 * w + word.trailing_zeros() as usize)?, values.next()?);
                    word &= word - 1;
                }
            }
        }
    }
    Some(())
}

fn relight_tile(intact: impl Fn(usize) -> bool, tile: &Tile<'_>, kept: &[(u16, [f32; 3])], out: &mut [[f32; 3]], scratch: &mut Scratch) -> Option<()> {
    let Scratch { matched, widened } = scratch;
    // The runs of the kept coefficients the tile holds (both lists ascend).
    let mut from = 0;
    matched.clear();
    matched.extend(kept.iter().filter_map(|&(index, l)| {
        let k = tile.find_from(index, from)?;
        from = k + 1;
        Some((k, l))
    }));
    for (j, &(k, l)) in matched.iter().enumerate() {
        if !intact(k) {
            return None;
        }
        let run = tile.run(k)?;
        if let Some(next) = matched.get(j + 1).and_then(|&(k, _)| tile.run(k)) {
            prefetch(next.holders.bytes());
            prefetch(next.values);
        }
        if tile.precision() == Precision::Q9 {
            // Decoded where they are added: a q9 word is as cheap to unpack as to copy.
            accumulate(&run.holders, out, l, run.values.chunks_exact(4).map(q9_values))?;
        } else {
            widen(run.values, tile.precision(), run.count, widened);
            accumulate(&run.holders, out, l, widened.chunks_exact(3).map(|v| [v[0], v[1], v[2]]))?;
        }
    }
    // The values passed their CRCs, and no file is written with one that is not finite;
    // a scale is checked too (its directory's CRC covers it). A lighting bright enough to
    // overflow f32 gives what the exact path gives.
    for (p, o) in out.iter_mut().enumerate() {
        let s = tile.scale(p);
        if !s.iter().all(|s| s.is_finite() && *s > 0.0) {
            return None;
        }
        *o = [o[0] * s[0], o[1] * s[1], o[2] * s[2]];
    }
    Some(())
}

/// The relit image (RGB per pixel, row-major): for every pixel, Σ rᵢ lᵢ over the `kept`
/// lighting coefficients ([`super::cut::cut`]) that the pixel holds.
pub fn relight_mapped(field: &MappedField, kept: &[(u16, [f32; 3])]) -> Result<Vec<[f32; 3]>, Damaged> {
    let mut out = vec![[0f32; 3]; field.header.width * field.header.height];
    let tile_pixels = field.header.tile_pixels.max(1);
    out.par_chunks_mut(tile_pixels).enumerate().try_for_each_init(Scratch::default, |scratch, (t, pixels)| {
        let tile = field.tile(t).filter(|tile| tile.pixels == pixels.len()).ok_or(Damaged { tile: t })?;
        relight_tile(|k| field.run_intact(t, &tile, k), &tile, kept, pixels, scratch).ok_or(Damaged { tile: t })
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::file::{Header, Writer};
    use crate::field::{Compressor, Rule, Sparse};
    use crate::relight::cut::cut;
    use crate::relight::{project, relight, LightSpec};
    use crate::wavelet::Kernel;
    use reflectrig_core::sphere::LatLong;

    /// 2500 pixels (two whole tiles and a part): lobes of varied centre, sharpness and
    /// brightness (1e-20 to 1e20), and every seventh pixel empty.
    fn pixels() -> Vec<Sparse> {
        let grid = LatLong::RIG;
        let c = Compressor::new(Kernel::Cdf97, grid, Rule::Threshold(0.002));
        (0..2500)
            .map(|p| {
                if p % 7 == 3 {
                    return Sparse::default();
                }
                let centre = reflectrig_core::sphere::direction_from_az_el(p as f64 * 0.37, 0.3 + (p % 11) as f64 * 0.1);
                let (power, scale) = (2 + p % 40, [1e-20, 1.0, 1e20][p % 3]);
                let r: Vec<f32> = (0..grid.len())
                    .map(|i| {
                        let d = grid.direction(i / grid.cols, i % grid.cols);
                        (scale * (reflectrig_core::sphere::dot(d, centre).max(0.0).powi(power as i32) + 0.2 * d[2].max(0.0))) as f32
                    })
                    .collect();
                c.compress([r.clone(), r.iter().map(|v| 0.5 * v).collect(), r.iter().map(|v| 0.8 * v).collect()])
            })
            .collect()
    }

    fn write(path: &std::path::Path, pixels: &[Sparse], precision: Precision) {
        let header = Header {
            width: 50,
            height: 50,
            grid_cols: 256,
            grid_rows: 64,
            basis: "cdf97".into(),
            method: "mba".into(),
            rule: "threshold".into(),
            value: 0.002,
            precision,
            directions: String::new(),
            source: "test".into(),
            tile_pixels: 1024,
            part: None,
            lattice: None,
            denoise: None,
            lobes: None,
        };
        let mut w = Writer::create(path, header).unwrap();
        for tile in pixels.chunks(1024) {
            w.tile(tile).unwrap();
        }
        w.finish().unwrap();
    }

    fn relative_l2(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
        // Each pixel weighed by its own brightness, so that 1e-20 and 1e20 pixels count alike.
        let (mut num, mut den) = (0f64, 0f64);
        for (x, y) in a.iter().zip(b) {
            let norm: f64 = y.iter().map(|&v| f64::from(v).powi(2)).sum();
            if norm > 0.0 {
                num += x.iter().zip(y).map(|(&u, &v)| f64::from(u - v).powi(2)).sum::<f64>() / norm;
                den += 1.0;
            }
        }
        (num / den).sqrt()
    }

    #[test]
    fn a_cut_of_zero_relights_bit_for_bit_as_the_exact_path() {
        let dir = tempfile::tempdir().unwrap();
        let grid = LatLong::RIG;
        let px = pixels();
        for precision in [Precision::F16, Precision::F32] {
            let path = dir.path().join(format!("{precision}.field"));
            write(&path, &px, precision);
            let exact_field = crate::field::file::Reader::open(&path).unwrap().read_all().unwrap();
            let mapped = crate::field::mapped::open(&path).unwrap();
            assert!(mapped.mapped);
            for spec in ["sliver:30:11.25", "dir:40:200", "sliver:300:90"] {
                let light = project(Kernel::Cdf97, &grid, &spec.parse::<LightSpec>().unwrap().frames(&grid).unwrap()[0]);
                let want = relight(&exact_field, &light);
                let got = relight_mapped(&mapped, &cut(&light, &mapped.energy, 0.0).coefficients).unwrap();
                assert!(want.iter().flatten().any(|&v| v != 0.0));
                for (p, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "{precision} {spec} pixel {p}: {a:?} vs {b:?}");
                }
            }
        }
    }

    #[test]
    fn an_f16_or_q9_field_relights_as_its_decoded_values_do_and_near_the_f32_field() {
        let dir = tempfile::tempdir().unwrap();
        let grid = LatLong::RIG;
        let px = pixels();
        let f32_path = dir.path().join("f32.field");
        write(&f32_path, &px, Precision::F32);
        let f32_field = crate::field::mapped::open(&f32_path).unwrap();
        // Per pixel, relative to itself: f16 is about 0.05 % off here, q9 0.4 %.
        for (precision, bound) in [(Precision::F16, 0.001), (Precision::Q9, 0.006)] {
            let path = dir.path().join(format!("{precision}.field"));
            write(&path, &px, precision);
            let decoded = crate::field::file::Reader::open(&path).unwrap().read_all().unwrap();
            let mapped = crate::field::mapped::open(&path).unwrap();
            for spec in ["sliver:30:11.25", "dir:40:200"] {
                let light = project(Kernel::Cdf97, &grid, &spec.parse::<LightSpec>().unwrap().frames(&grid).unwrap()[0]);
                let got = relight_mapped(&mapped, &cut(&light, &mapped.energy, 0.0).coefficients).unwrap();
                // The step is applied to the lighting rather than to each value: f32 rounding apart.
                let want = relight(&decoded, &light);
                assert!(relative_l2(&got, &want) < 1e-5, "{precision} {spec}: {}", relative_l2(&got, &want));
                let full = relight_mapped(&f32_field, &cut(&light, &f32_field.energy, 0.0).coefficients).unwrap();
                let e = relative_l2(&got, &full);
                assert!(e > 0.0 && e < bound, "{precision} {spec}: {e} from the f32 field's frame");
            }
        }
    }

    #[test]
    fn the_cut_adds_at_most_a_few_times_its_estimate_and_less_as_it_tightens() {
        let dir = tempfile::tempdir().unwrap();
        let grid = LatLong::RIG;
        let path = dir.path().join("f.field");
        write(&path, &pixels(), Precision::F16);
        let mapped = crate::field::mapped::open(&path).unwrap();
        for spec in ["sliver:30:11.25", "dir:40:200"] {
            let light = project(Kernel::Cdf97, &grid, &spec.parse::<LightSpec>().unwrap().frames(&grid).unwrap()[0]);
            let exact = relight_mapped(&mapped, &cut(&light, &mapped.energy, 0.0).coefficients).unwrap();
            let mut last = (f64::INFINITY, 0);
            for e in [0.01, 0.003, 0.001] {
                let kept = cut(&light, &mapped.energy, e);
                let added = relative_l2(&relight_mapped(&mapped, &kept.coefficients).unwrap(), &exact);
                assert!(kept.estimate <= e && added <= 4.0 * e, "{spec} at {e}: added {added}, estimated {}", kept.estimate);
                assert!(added <= last.0 && kept.coefficients.len() > last.1, "{spec} at {e}: {added} after {last:?}");
                assert!(kept.coefficients.len() < kept.candidates, "{spec} at {e}: nothing cut");
                last = (added, kept.coefficients.len());
            }
        }
    }

    #[test]
    fn a_damaged_directory_is_refused_and_a_damaged_run_is_never_relit() {
        let dir = tempfile::tempdir().unwrap();
        let grid = LatLong::RIG;
        let path = dir.path().join("f.field");
        write(&path, &pixels(), Precision::F16);
        let (offset, _, _) = crate::field::file::Reader::open(&path).unwrap().table()[1];
        let good = std::fs::read(&path).unwrap();
        let at = offset as usize;
        let m = u32::from_le_bytes(good[at..at + 4].try_into().unwrap()) as usize;
        // Tile 1's first scale: its directory's CRC no longer matches.
        let mut bytes = good.clone();
        bytes[at + 8 + 22 * m] ^= 0x10;
        std::fs::write(&path, &bytes).unwrap();
        let e = crate::field::mapped::open(&path).err().expect("opened").to_string();
        assert!(e.contains("corrupted (tile 1: its directory"), "{e}");
        // A byte of tile 1's first run (index 0, which every lighting keeps).
        let mut bytes = good.clone();
        bytes[at + 8 + 22 * m + 4 * 1024 + 1] ^= 0x10;
        std::fs::write(&path, &bytes).unwrap();
        let mapped = crate::field::mapped::open(&path).unwrap();
        let light = project(Kernel::Cdf97, &grid, &LightSpec::Directional { theta_deg: 10.0, phi_deg: 0.0 }.frames(&grid).unwrap()[0]);
        assert_eq!(relight_mapped(&mapped, &cut(&light, &mapped.energy, 0.001).coefficients), Err(Damaged { tile: 1 }));
        let spec = crate::jobs::relight::RelightSpec {
            field: path.clone(),
            light: LightSpec::Directional { theta_deg: 10.0, phi_deg: 0.0 },
            out: dir.path().join("frames"),
            relighting: crate::jobs::relight::Relighting::Cut(0.001),
        };
        let e = crate::jobs::relight::relight_frames(&spec, &crate::jobs::Silent).unwrap_err().to_string();
        assert!(e.contains("corrupted (tile 1"), "{e}");
        assert!(!dir.path().join("frames/frame_0000.exr").exists());
    }
}
