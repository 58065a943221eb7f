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

/// Buffers a worker reuses from tile to tile: the runs a tile matches, a run's values
/// widened to f32, and a q9 tile's sums per channel.
#[derive(Default)]
struct Scratch {
    matched: Vec<(usize, [f32; 3])>,
    widened: Vec<f32>,
    planes: [Vec<f32>; 3],
}

/// `out[k] += values[k] × pattern[k % 24]` over RGB triples laid flat (the two the same
/// length; the `pattern` is the light's RGB over the lanes, `l[k % 3]`), in 24-lane
/// blocks whose pattern repeats, so that the compiler vectorises it. A
/// multiply then an add, as the by-pixel path does them, never fused: a cut of 0 stays
/// bit for bit the exact path.
#[inline(always)]
fn add_flat_portable(out: &mut [f32], values: &[f32], pattern: &[f32; 48]) {
    let mut o = out.chunks_exact_mut(24);
    let mut v = values.chunks_exact(24);
    for (o, v) in (&mut o).zip(&mut v) {
        for k in 0..24 {
            o[k] += v[k] * pattern[k];
        }
    }
    for ((o, v), p) in o.into_remainder().iter_mut().zip(v.remainder()).zip(pattern) {
        *o += v * p;
    }
}

/// [`add_flat_portable`] compiled for AVX's 8 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn add_flat_avx(out: &mut [f32], values: &[f32], pattern: &[f32; 48]) {
    add_flat_portable(out, values, pattern)
}

/// [`add_flat_portable`] with the widest lanes of `simd`.
#[inline]
fn add_flat(out: &mut [f32], values: &[f32], pattern: &[f32; 48], simd: Simd) {
    #[cfg(target_arch = "x86_64")]
    if simd.avx {
        // SAFETY: the CPU has AVX (`simd`, detected).
        return unsafe { add_flat_avx(out, values, pattern) };
    }
    add_flat_portable(out, values, pattern)
}

/// [`add_flat`] for a run of q9 words (4 bytes each) into sums per channel (three
/// planes of one length, one word each): each word's mantissas and exponent unpacked in
/// the lanes that add it, so that nothing is written but the sums.
#[inline(always)]
fn add_q9_portable(planes: [&mut [f32]; 3], words: &[u8], l: [f32; 3]) {
    let [r, g, b] = planes;
    for (((r, g), b), w) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()).zip(words.chunks_exact(4)) {
        let v = q9_values(w);
        *r += v[0] * l[0];
        *g += v[1] * l[1];
        *b += v[2] * l[2];
    }
}

/// [`add_q9_portable`] compiled for AVX2 (its 8-lane integer shifts).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn add_q9_avx2(planes: [&mut [f32]; 3], words: &[u8], l: [f32; 3]) {
    add_q9_portable(planes, words, l)
}

/// [`add_q9_portable`] with the widest lanes of `simd`.
#[inline]
fn add_q9(planes: [&mut [f32]; 3], words: &[u8], l: [f32; 3], simd: Simd) {
    #[cfg(target_arch = "x86_64")]
    if simd.avx2 {
        // SAFETY: the CPU has AVX2 (`simd`, detected).
        return unsafe { add_q9_avx2(planes, words, l) };
    }
    add_q9_portable(planes, words, l)
}

/// Where a run's values go, holder by holder: its pixels, from the value numbered `v` on.
/// Each method says `None` for pixels outside the tile or values beyond the run's (a file
/// whose CRCs match was written so, but a crafted one need not be).
trait Sink {
    /// `pixels` hold the run, one value each.
    fn block(&mut self, pixels: std::ops::Range<usize>, v: usize) -> Option<()>;

    /// The pixels 16 w + i whose bit i of `bits` is set hold the run.
    fn word(&mut self, w: usize, bits: u16, v: usize) -> Option<()>;
}

/// [`Sink::word`] holder by holder.
#[inline(always)]
fn each_holder(sink: &mut impl Sink, w: usize, mut bits: u16, mut v: usize) -> Option<()> {
    while bits != 0 {
        let p = 16 * w + bits.trailing_zeros() as usize;
        sink.block(p..p + 1, v)?;
        v += 1;
        bits &= bits - 1;
    }
    Some(())
}

/// Walks a run's holders in a tile of `pixels` into `sink`: every pixel, and each
/// stretch of whole bitmap words, as one block.
#[inline(always)]
fn walk(holders: &Holders<'_>, pixels: usize, sink: &mut impl Sink) -> Option<()> {
    match *holders {
        Holders::All => sink.block(0..pixels, 0),
        Holders::List(list) => match bytemuck::try_cast_slice::<u8, u16>(list) {
            // In place where the map aligns them (it does: tiles start at multiples of 8).
            Ok(h) if cfg!(target_endian = "little") => {
                for (v, &p) in h.iter().enumerate() {
                    sink.block(usize::from(p)..usize::from(p) + 1, v)?;
                }
                Some(())
            }
            _ => {
                for (v, b) in list.chunks_exact(2).enumerate() {
                    let p = usize::from(u16::from_le_bytes([b[0], b[1]]));
                    sink.block(p..p + 1, v)?;
                }
                Some(())
            }
        },
        Holders::Bitmap(bits) => {
            let word = |w: usize| bits.get(2 * w..2 * w + 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
            let (n, mut w, mut v) = (bits.len() / 2, 0, 0);
            while w < n {
                let bits = word(w)?;
                if bits == u16::MAX {
                    let mut end = w + 1;
                    while end < n && word(end)? == u16::MAX {
                        end += 1;
                    }
                    sink.block(16 * w..16 * end, v)?;
                    v += 16 * (end - w);
                    w = end;
                    continue;
                }
                sink.word(w, bits, v)?;
                v += bits.count_ones() as usize;
                w += 1;
            }
            Some(())
        }
    }
}

/// An f16 or f32 run's widened values (3 per holder) × l, into the tile's RGB sums.
struct Interleaved<'a> {
    out: &'a mut [[f32; 3]],
    values: &'a [f32],
    /// The light's RGB, l[k % 3], over 16 pixels' lanes: made once per run.
    pattern: [f32; 48],
    simd: Simd,
}

impl Sink for Interleaved<'_> {
    #[inline(always)]
    fn block(&mut self, pixels: std::ops::Range<usize>, v: usize) -> Option<()> {
        let (values, l) = (self.values.get(3 * v..3 * (v + pixels.len()))?, &self.pattern);
        let out = self.out.get_mut(pixels)?.as_flattened_mut();
        if out.len() == 3 {
            out[0] += values[0] * l[0];
            out[1] += values[1] * l[1];
            out[2] += values[2] * l[2];
        } else {
            add_flat(out, values, l, self.simd);
        }
        Some(())
    }

    #[inline(always)]
    fn word(&mut self, w: usize, bits: u16, v: usize) -> Option<()> {
        #[cfg(target_arch = "x86_64")]
        if self.simd.avx512 {
            let n = bits.count_ones() as usize;
            let (values, out) = (self.values.get(3 * v..3 * (v + n))?, self.out.get_mut(16 * w..16 * w + 16));
            if let Some(out) = out {
                // SAFETY: the CPU has AVX-512 and BMI2 (`simd.avx512`); `values` holds the word's
                // 3 × n values and `out` its 16 pixels, as the function needs.
                unsafe { avx512::interleaved_word(out.as_flattened_mut(), values, bits, &self.pattern) };
                return Some(());
            }
        }
        each_holder(self, w, bits, v)
    }
}

/// A q9 run's words × l, into the tile's sums per channel.
struct Planar<'a> {
    planes: &'a mut [Vec<f32>; 3],
    words: &'a [u8],
    l: [f32; 3],
    simd: Simd,
}

impl Sink for Planar<'_> {
    #[inline(always)]
    fn block(&mut self, pixels: std::ops::Range<usize>, v: usize) -> Option<()> {
        let (words, l) = (self.words.get(4 * v..4 * (v + pixels.len()))?, self.l);
        let [r, g, b] = self.planes;
        if pixels.len() == 1 {
            let (p, x) = (pixels.start, q9_values(words));
            *r.get_mut(p)? += x[0] * l[0];
            *g.get_mut(p)? += x[1] * l[1];
            *b.get_mut(p)? += x[2] * l[2];
        } else {
            add_q9([r.get_mut(pixels.clone())?, g.get_mut(pixels.clone())?, b.get_mut(pixels)?], words, l, self.simd);
        }
        Some(())
    }

    #[inline(always)]
    fn word(&mut self, w: usize, bits: u16, v: usize) -> Option<()> {
        #[cfg(target_arch = "x86_64")]
        if self.simd.avx512 {
            let n = bits.count_ones() as usize;
            let words = self.words.get(4 * v..4 * (v + n))?;
            let [r, g, b] = self.planes;
            let span = 16 * w..16 * w + 16;
            if let (Some(r), Some(g), Some(b)) = (r.get_mut(span.clone()), g.get_mut(span.clone()), b.get_mut(span)) {
                // SAFETY: the CPU has AVX-512 (`simd.avx512`); `words` holds the word's n q9
                // words and each plane its 16 pixels, as the function needs.
                unsafe { avx512::planar_word([r, g, b], words, bits, self.l) };
                return Some(());
            }
        }
        each_holder(self, w, bits, v)
    }
}

/// One bitmap word's 16 pixels at a time: the held pixels' values, stored one after the
/// other, expanded into their lanes (`vexpandps`), multiplied and added under the word's
/// mask, so that the pixels not held keep their sums bit for bit.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// Whether the CPU has what these need.
    pub fn available() -> bool {
        is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("bmi2")
    }

    /// `out` (16 pixels × RGB) += the `values` (3 per set bit of `bits`, in order) × the
    /// light's `pattern` (its RGB over the 48 lanes).
    ///
    /// # Safety
    /// The CPU has AVX-512F and BMI2; `out.len() == 48`; `values.len() == 3 × bits.count_ones()`.
    #[target_feature(enable = "avx512f,bmi2")]
    pub unsafe fn interleaved_word(out: &mut [f32], values: &[f32], bits: u16, pattern: &[f32; 48]) {
        debug_assert!(out.len() == 48 && values.len() == 3 * bits.count_ones() as usize);
        // Each pixel's bit three times: lanes 3i, 3i + 1, 3i + 2.
        let lanes = _pdep_u64(u64::from(bits), 0x2492_4924_9249) * 7;
        let mut from = values.as_ptr();
        for block in 0..3 {
            let mask = (lanes >> (16 * block)) as u16;
            // SAFETY: the expansion reads count_ones(mask) values from `from`, and the three
            // masks together count the 3 × count_ones(bits) that `values` holds; `out` and
            // `pattern` have 16 lanes at 16 × block.
            unsafe {
                let x = _mm512_maskz_expandloadu_ps(mask, from);
                let at = out.as_mut_ptr().add(16 * block);
                let sum =
                    _mm512_mask_add_ps(_mm512_loadu_ps(at), mask, _mm512_loadu_ps(at), _mm512_mul_ps(x, _mm512_loadu_ps(pattern.as_ptr().add(16 * block))));
                _mm512_storeu_ps(at, sum);
                from = from.add(mask.count_ones() as usize);
            }
        }
    }

    /// Each plane's 16 pixels += their channel of the q9 `words` (one per set bit of
    /// `bits`, in order) × l.
    ///
    /// # Safety
    /// The CPU has AVX-512F; each plane is 16 long; `words.len() == 4 × bits.count_ones()`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn planar_word(planes: [&mut [f32]; 3], words: &[u8], bits: u16, l: [f32; 3]) {
        debug_assert!(planes.iter().all(|p| p.len() == 16) && words.len() == 4 * bits.count_ones() as usize);
        // SAFETY: the expansion reads count_ones(bits) u32s, which `words` holds (unaligned
        // loads); each plane has the 16 lanes written.
        unsafe {
            let w = _mm512_maskz_expandloadu_epi32(bits, words.as_ptr().cast());
            // As `q9_values`: 2^−(e+7) from the top 5 bits, each 9-bit mantissa sign-extended.
            let unit = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_sub_epi32(_mm512_set1_epi32(127 - 7), _mm512_srli_epi32::<27>(w))));
            let channels = [
                _mm512_srai_epi32::<23>(_mm512_slli_epi32::<23>(w)),
                _mm512_srai_epi32::<23>(_mm512_slli_epi32::<14>(w)),
                _mm512_srai_epi32::<23>(_mm512_slli_epi32::<5>(w)),
            ];
            for ((plane, m), l) in planes.into_iter().zip(channels).zip(l) {
                let value = _mm512_mul_ps(_mm512_cvtepi32_ps(m), unit);
                let at = plane.as_mut_ptr();
                let sum = _mm512_mask_add_ps(_mm512_loadu_ps(at), bits, _mm512_loadu_ps(at), _mm512_mul_ps(value, _mm512_set1_ps(l)));
                _mm512_storeu_ps(at, sum);
            }
        }
    }
}

/// The SIMD paths a frame takes, detected once for it rather than at every run.
#[derive(Debug, Clone, Copy)]
struct Simd {
    /// AVX: the f16 and f32 runs' blocks.
    avx: bool,
    /// AVX2: the q9 runs' blocks.
    avx2: bool,
    /// AVX-512 and BMI2: partial bitmap words.
    avx512: bool,
}

impl Simd {
    /// The portable paths only.
    #[cfg(test)]
    const PORTABLE: Simd = Simd { avx: false, avx2: false, avx512: false };

    /// What this CPU has.
    fn detect() -> Simd {
        #[cfg(target_arch = "x86_64")]
        return Simd { avx: is_x86_feature_detected!("avx"), avx2: is_x86_feature_detected!("avx2"), avx512: avx512::available() };
        #[cfg(not(target_arch = "x86_64"))]
        Simd { avx: false, avx2: false, avx512: false }
    }
}

fn relight_tile(
    intact: impl Fn(usize) -> bool,
    tile: &Tile<'_>,
    kept: &[(u16, [f32; 3])],
    out: &mut [[f32; 3]],
    scratch: &mut Scratch,
    simd: Simd,
) -> Option<()> {
    let Scratch { matched, widened, planes } = scratch;
    // The runs of the kept coefficients the tile holds (both lists ascend).
    let mut from = 0;
    matched.clear();
    matched.extend(kept.iter().filter_map(|&(index, l)| {
        let k = tile.find_from(index, from)?;
        from = k + 1;
        Some((k, l))
    }));
    let q9 = tile.precision() == Precision::Q9;
    if q9 {
        planes.iter_mut().for_each(|p| {
            p.clear();
            p.resize(out.len(), 0.0);
        });
    }
    for (j, &(k, l)) in matched.iter().enumerate() {
        if !intact(k) {
            return None;
        }
        let run = tile.run(k)?;
        if let Some(next) = matched.get(j + 1).and_then(|&(k, _)| tile.run(k)) {
            prefetch(next.holders.bytes());
            prefetch(next.values);
        }
        if q9 {
            walk(&run.holders, out.len(), &mut Planar { planes, words: run.values, l, simd })?;
        } else {
            widen(run.values, tile.precision(), run.count, widened);
            let pattern = std::array::from_fn(|k| l[k % 3]);
            walk(&run.holders, out.len(), &mut Interleaved { out, values: widened, pattern, simd })?;
        }
    }
    // The values passed their CRCs, and no file is written with one that is not finite;
    // a scale is checked too (its directory's CRC covers it). A lighting bright enough to
    // overflow f32 gives what the exact path gives. A q9 tile's sums come from its planes.
    for (p, o) in out.iter_mut().enumerate() {
        let s = tile.scale(p);
        if !s.iter().all(|s| s.is_finite() && *s > 0.0) {
            return None;
        }
        let sum = if q9 { [planes[0][p], planes[1][p], planes[2][p]] } else { *o };
        *o = [sum[0] * s[0], sum[1] * s[1], sum[2] * s[2]];
    }
    Some(())
}

/// The relit image (RGB per pixel, row-major): for every pixel, Σ rᵢ lᵢ over the `kept`
/// lighting coefficients ([`super::cut::cut`]) that the pixel holds.
pub fn relight_mapped(field: &MappedField, kept: &[(u16, [f32; 3])]) -> Result<Vec<[f32; 3]>, Damaged> {
    relight_mapped_using(field, kept, Simd::detect())
}

/// [`relight_mapped`] by the SIMD paths `simd` allows.
fn relight_mapped_using(field: &MappedField, kept: &[(u16, [f32; 3])], simd: Simd) -> Result<Vec<[f32; 3]>, Damaged> {
    let mut out = vec![[0f32; 3]; field.header.width * field.header.height];
    let tile_pixels = field.header.tile_pixels.max(1);
    out.par_chunks_mut(tile_pixels).enumerate().try_for_each_init(Scratch::default, |scratch, (t, pixels)| {
        let tile = field.tile(t).filter(|tile| tile.pixels == pixels.len()).ok_or(Damaged { tile: t })?;
        relight_tile(|k| field.run_intact(t, &tile, k), &tile, kept, pixels, scratch, simd).ok_or(Damaged { tile: t })
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::by_coefficient::Run;
    use crate::field::file::{Header, Writer};
    use crate::field::{Compressor, Rule, Sparse};
    use crate::relight::{project, relight, LightSpec};
    use crate::wavelet::Kernel;
    use reflectrig_core::sphere::LatLong;

    /// 2500 pixels (two whole tiles and a part): lobes of varied centre, sharpness and
    /// brightness (1e-20 to 1e20); in the first tile every seventh pixel is empty (no
    /// whole bitmap word), in the second every 37th (stretches of whole words), in the
    /// last none (runs of every pixel).
    fn pixels() -> Vec<Sparse> {
        let grid = LatLong::RIG;
        let c = Compressor::new(Kernel::Cdf97, grid, Rule::Threshold(0.002));
        (0..2500)
            .map(|p| {
                if (p < 1024 && p % 7 == 3) || ((1024..2048).contains(&p) && p % 37 == 3) {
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
            // Every way of holding a run is here: all pixels, whole bitmap words, lists.
            let runs: Vec<Run<'_>> = (0..3).flat_map(|t| mapped.tile(t).map(|tile| (0..tile.len()).filter_map(move |k| tile.run(k)))).flatten().collect();
            assert!(runs.iter().any(|r| matches!(r.holders, Holders::All)));
            assert!(runs.iter().any(|r| matches!(r.holders, Holders::Bitmap(b) if b.chunks_exact(2).any(|w| w == [0xff, 0xff]))));
            assert!(runs.iter().any(|r| matches!(r.holders, Holders::List(_))));
            for spec in ["sliver:30:11.25", "dir:40:200", "sliver:300:90"] {
                // Tinted, so that a channel mixed up shows.
                let mut light = project(Kernel::Cdf97, &grid, &spec.parse::<LightSpec>().unwrap().frames(&grid).unwrap()[0]);
                light[1].iter_mut().for_each(|l| *l *= 0.5);
                light[2].iter_mut().for_each(|l| *l *= -0.25);
                let want = relight(&exact_field, &light);
                let got = relight_mapped(&mapped, &mapped.cut(&light, 0.0).coefficients).unwrap();
                assert!(want.iter().flatten().any(|&v| v != 0.0));
                for (p, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "{precision} {spec} pixel {p}: {a:?} vs {b:?}");
                }
            }
        }
    }

    #[test]
    fn the_avx512_word_paths_relight_bit_for_bit_as_the_portable_ones() {
        if !Simd::detect().avx512 {
            eprintln!("no AVX-512 here: only the portable paths run");
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let grid = LatLong::RIG;
        let px = pixels();
        for precision in [Precision::F16, Precision::F32, Precision::Q9] {
            let path = dir.path().join(format!("{precision}.field"));
            write(&path, &px, precision);
            let mapped = crate::field::mapped::open(&path).unwrap();
            let mut light = project(Kernel::Cdf97, &grid, &LightSpec::Sliver { azimuth_deg: 30.0, width_deg: 40.0 }.frames(&grid).unwrap()[0]);
            light[1].iter_mut().for_each(|l| *l *= 0.5);
            light[2].iter_mut().for_each(|l| *l *= -0.25);
            let kept = mapped.cut(&light, 0.0).coefficients;
            let (wide, portable) =
                (relight_mapped_using(&mapped, &kept, Simd::detect()).unwrap(), relight_mapped_using(&mapped, &kept, Simd::PORTABLE).unwrap());
            assert!(portable.iter().flatten().any(|&v| v != 0.0));
            for (p, (a, b)) in wide.iter().zip(&portable).enumerate() {
                assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "{precision} pixel {p}: {a:?} vs {b:?}");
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
                let mut light = project(Kernel::Cdf97, &grid, &spec.parse::<LightSpec>().unwrap().frames(&grid).unwrap()[0]);
                light[1].iter_mut().for_each(|l| *l *= 0.5);
                light[2].iter_mut().for_each(|l| *l *= -0.25);
                let got = relight_mapped(&mapped, &mapped.cut(&light, 0.0).coefficients).unwrap();
                // The step is applied to the lighting rather than to each value: f32 rounding apart.
                let want = relight(&decoded, &light);
                assert!(relative_l2(&got, &want) < 1e-5, "{precision} {spec}: {}", relative_l2(&got, &want));
                let full = relight_mapped(&f32_field, &f32_field.cut(&light, 0.0).coefficients).unwrap();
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
            let exact = relight_mapped(&mapped, &mapped.cut(&light, 0.0).coefficients).unwrap();
            let mut last = (f64::INFINITY, 0);
            for e in [0.01, 0.003, 0.001] {
                let kept = mapped.cut(&light, e);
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
        assert_eq!(relight_mapped(&mapped, &mapped.cut(&light, 0.001).coefficients), Err(Damaged { tile: 1 }));
        let spec = crate::jobs::relight::RelightSpec {
            field: path.clone(),
            light: LightSpec::Directional { theta_deg: 10.0, phi_deg: 0.0 },
            out: dir.path().join("frames"),
            relighting: crate::jobs::relight::Relighting::Cut(0.001),
            force: false,
        };
        let e = crate::jobs::relight::relight_frames(&spec, &crate::jobs::Silent).unwrap_err().to_string();
        assert!(e.contains("corrupted (tile 1"), "{e}");
        assert!(!dir.path().join("frames/frame_0000.exr").exists());
    }
}
