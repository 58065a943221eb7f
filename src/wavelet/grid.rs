//! The 2-D wavelet transform of a function on the lat-long grid (rows in θ, columns in φ,
//! row-major), separable and multilevel (Mallat's layout): each level transforms the rows
//! of the current low band (periodic in φ) and then its columns (symmetric in θ), as long
//! as each is longer than 1, down to a single coefficient. Coefficient (r, c) of the
//! result sits at index r · cols + c, low bands first along each axis.
//!
//! Besides forward and inverse (synthesis), the transpose of the synthesis: relighting
//! projects the lighting with it, so that Σ rᵢ lᵢ is the grid's inner product exactly.

use super::{forward_swept, inverse_bands, inverse_transposed_bands, Boundary, Kernel, HALO};
use reflectrig_core::sphere::LatLong;

/// The band sizes (rows, cols) before each level, finest first.
fn levels(grid: &LatLong) -> Vec<(usize, usize)> {
    let (mut h, mut w) = (grid.rows, grid.cols);
    let mut out = Vec::new();
    while h > 1 || w > 1 {
        out.push((h, w));
        h = if h > 1 { h / 2 } else { 1 };
        w = if w > 1 { w / 2 } else { 1 };
    }
    out
}

/// The level of coefficient `index`: 1 for the finest details, up to the number of
/// levels for the last low band's coefficient (index 0).
pub fn level_of(grid: &LatLong, index: usize) -> usize {
    let (r, c) = (index / grid.cols, index % grid.cols);
    // The last level whose band (before it) still holds (r, c).
    levels(grid).iter().take_while(|&&(h, w)| r < h && c < w).count()
}

/// Whether the grid's sides are powers of two, as the transform needs.
pub fn supports(grid: &LatLong) -> bool {
    grid.rows.is_power_of_two() && grid.cols.is_power_of_two()
}

/// Which 1-D level a pass applies.
#[derive(Debug, Clone, Copy)]
enum Op {
    Forward,
    Inverse,
    Transposed,
}

/// Where `lanes` functions on the grid sit in one buffer: cell i of lane l at
/// `i · stride + first + l`. One function alone is `Lanes::ONE`; the tile of a processing
/// run holds every pixel's three channels side by side, so that each lifting step runs
/// over lanes and vectorises, while every lane sees exactly a lone function's arithmetic.
#[derive(Debug, Clone, Copy)]
pub struct Lanes {
    pub stride: usize,
    pub first: usize,
    pub lanes: usize,
}

impl Lanes {
    pub const ONE: Lanes = Lanes { stride: 1, first: 0, lanes: 1 };
}

/// `L` lanes of f32 into a buffer's cell, in place (a returned array would be built on
/// the stack and copied). A function, not a closure: a closure may be left out of line,
/// and then it is compiled without the caller's SIMD features.
#[inline(always)]
fn widen<const L: usize>(dst: &mut [f64; L], src: &[f32]) {
    let src: &[f32; L] = src[..L].try_into().expect("L lanes");
    for k in 0..L {
        dst[k] = f64::from(src[k]);
    }
}

/// A buffer's cell back into `L` lanes of f32.
#[inline(always)]
fn narrow<const L: usize>(dst: &mut [f32], src: &[f64; L]) {
    let dst: &mut [f32; L] = (&mut dst[..L]).try_into().expect("L lanes");
    for k in 0..L {
        dst[k] = src[k] as f32;
    }
}

/// One 1-D level over `len` cells of `data` at `index(0..len)`, `L` lanes from lane
/// `first` of each cell (`stride` apart), through the reused line buffer `buf`: samples
/// are split into even and odd halves, or bands merged back.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn pass<const L: usize>(
    data: &mut [f32],
    (stride, first): (usize, usize),
    len: usize,
    index: impl Fn(usize) -> usize,
    kernel: Kernel,
    boundary: Boundary,
    op: Op,
    buf: &mut Vec<[f64; L]>,
) {
    buf.resize(len, [0.0; L]);
    let half = len / 2;
    let band = |i: usize| if i.is_multiple_of(2) { i / 2 } else { half + i / 2 };
    let at = |i: usize| index(i) * stride + first;
    match op {
        Op::Forward => {
            // Each band with a halo of the other end for a periodic signal (see
            // `forward_swept`), the steps in one sweep, and the scale as it is written back.
            let halo = if boundary == Boundary::Periodic { HALO } else { 0 };
            let ext = half + 2 * halo;
            buf.resize(2 * ext, [0.0; L]);
            for i in 0..len {
                let k = if i.is_multiple_of(2) { halo + i / 2 } else { ext + halo + i / 2 };
                widen(&mut buf[k], &data[at(i)..at(i) + L]);
            }
            for band in [0, ext] {
                for k in 0..halo {
                    buf[band + k] = buf[band + halo + (k + half * HALO - halo) % half];
                    buf[band + halo + half + k] = buf[band + halo + k % half];
                }
            }
            let (s, d) = buf.split_at_mut(ext);
            forward_swept(kernel, s, d);
            let (ks, kd) = kernel.scale();
            for (cells, first, k) in [(0..half, halo, ks), (half..len, ext + halo - half, kd)] {
                for i in cells {
                    let (src, dst): (&[f64; L], &mut [f32; L]) = (&buf[first + i], (&mut data[at(i)..at(i) + L]).try_into().expect("L lanes"));
                    for q in 0..L {
                        dst[q] = (src[q] * k) as f32;
                    }
                }
            }
        }
        Op::Transposed => {
            for i in 0..len {
                widen(&mut buf[band(i)], &data[at(i)..at(i) + L]);
            }
            let (s, d) = buf.split_at_mut(half);
            inverse_transposed_bands(kernel, boundary, s, d);
            for i in 0..len {
                narrow(&mut data[at(i)..at(i) + L], &buf[i]);
            }
        }
        Op::Inverse => {
            for i in 0..len {
                widen(&mut buf[i], &data[at(i)..at(i) + L]);
            }
            let (s, d) = buf.split_at_mut(half);
            inverse_bands(kernel, boundary, s, d);
            for i in 0..len {
                narrow(&mut data[at(i)..at(i) + L], &buf[band(i)]);
            }
        }
    }
}

/// One direction of the 2-D transform (fine-to-coarse for the forward transform and the
/// transposed synthesis, coarse-to-fine for the synthesis) over `L` lanes.
///
/// `LC` is a multiple of `L`: where the `L` lanes are all of the buffer's (`at` is
/// `(L, 0)`), `LC / L` adjacent columns lie side by side in memory, and the column pass
/// lifts them together as `LC` lanes. Each lane's arithmetic is the same; a column pass
/// then reads whole runs of memory instead of one cell's lanes a grid row apart, which
/// the caches hold badly (a row of 256 cells of 48 lanes is 48 KB).
#[inline(always)]
fn levels_of<const L: usize, const LC: usize>(kernel: Kernel, grid: &LatLong, data: &mut [f32], at: (usize, usize), op: Op) {
    let mut buf: Vec<[f64; L]> = Vec::with_capacity(grid.cols.max(grid.rows));
    // Allocated by its first grouped pass only.
    let mut wide: Vec<[f64; LC]> = Vec::new();
    match op {
        Op::Forward | Op::Transposed => {
            for (h, w) in levels(grid) {
                if w > 1 {
                    rows_pass(kernel, grid, data, at, op, &mut buf, h, w);
                }
                if h > 1 {
                    cols_pass(kernel, grid, data, at, op, (&mut buf, &mut wide), h, w);
                }
            }
        }
        Op::Inverse => {
            for (h, w) in levels(grid).into_iter().rev() {
                if h > 1 {
                    cols_pass(kernel, grid, data, at, op, (&mut buf, &mut wide), h, w);
                }
                if w > 1 {
                    rows_pass(kernel, grid, data, at, op, &mut buf, h, w);
                }
            }
        }
    }
}

/// One level's pass over the first `w` cells of the band's `h` rows (periodic in φ).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn rows_pass<const L: usize>(kernel: Kernel, grid: &LatLong, data: &mut [f32], at: (usize, usize), op: Op, buf: &mut Vec<[f64; L]>, h: usize, w: usize) {
    let cols = grid.cols;
    for r in 0..h {
        pass(data, at, w, |i| r * cols + i, kernel, Boundary::Periodic, op, buf);
    }
}

/// One level's pass down the band's first `w` columns, `h` cells each (symmetric in θ),
/// `LC / L` of them at once where they lie side by side (see [`levels_of`]).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn cols_pass<const L: usize, const LC: usize>(
    kernel: Kernel,
    grid: &LatLong,
    data: &mut [f32],
    at: (usize, usize),
    op: Op,
    (buf, wide): (&mut Vec<[f64; L]>, &mut Vec<[f64; LC]>),
    h: usize,
    w: usize,
) {
    let (cols, group) = (grid.cols, LC / L);
    let mut c = 0;
    if group > 1 && at == (L, 0) {
        while c + group <= w {
            pass(data, at, h, |i| i * cols + c, kernel, Boundary::Symmetric, op, wide);
            c += group;
        }
    }
    for c in c..w {
        pass(data, at, h, |i| i * cols + c, kernel, Boundary::Symmetric, op, buf);
    }
}

/// Every lane of `layout`, in groups of 48 (a tile of 16 pixels), 16, 4, then 1 lanes (fixed widths, so that
/// each group's loops unroll). Compiled for the SIMD widths the CPU may have, chosen at
/// run time; every width gives the same bits (no fused multiply-adds, the same
/// operations per lane).
#[multiversion::multiversion(targets("x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn transform(kernel: Kernel, grid: &LatLong, data: &mut [f32], layout: Lanes, op: Op) {
    let (mut lane, end) = (layout.first, layout.first + layout.lanes);
    while lane < end {
        let at = (layout.stride, lane);
        lane += match end - lane {
            48.. => {
                levels_of::<48, 96>(kernel, grid, data, at, op);
                48
            }
            16.. => {
                levels_of::<16, 16>(kernel, grid, data, at, op);
                16
            }
            4.. => {
                levels_of::<4, 4>(kernel, grid, data, at, op);
                4
            }
            _ => {
                levels_of::<1, 1>(kernel, grid, data, at, op);
                1
            }
        };
    }
}

/// Forward transform in place: grid values → coefficients.
pub fn forward_2d(kernel: Kernel, grid: &LatLong, data: &mut [f32]) {
    transform(kernel, grid, data, Lanes::ONE, Op::Forward);
}

/// [`forward_2d`] of every lane of `layout` at once.
pub fn forward_2d_lanes(kernel: Kernel, grid: &LatLong, data: &mut [f32], layout: Lanes) {
    transform(kernel, grid, data, layout, Op::Forward);
}

/// The transpose of the synthesis in place: lighting (already multiplied by each cell's
/// solid angle) → its coefficients lᵢ, with Σ rᵢ lᵢ = Σ R(cell) L(cell) dω(cell).
pub fn synthesis_transposed_2d(kernel: Kernel, grid: &LatLong, data: &mut [f32]) {
    transform(kernel, grid, data, Lanes::ONE, Op::Transposed);
}

/// Synthesis in place: coefficients → grid values.
pub fn inverse_2d(kernel: Kernel, grid: &LatLong, data: &mut [f32]) {
    transform(kernel, grid, data, Lanes::ONE, Op::Inverse);
}

/// [`inverse_2d`] of every lane of `layout` at once.
pub fn inverse_2d_lanes(kernel: Kernel, grid: &LatLong, data: &mut [f32], layout: Lanes) {
    transform(kernel, grid, data, layout, Op::Inverse);
}

/// ‖ψᵢ‖ of every coefficient's synthesis function in the solid-angle-weighted L2 norm of
/// the grid, so that |cᵢ| ‖ψᵢ‖ is coefficient i's L2 contribution. Functions in one band
/// segment of φ are translates of each other in φ and the weights depend only on θ, so one
/// synthesis per (row, φ segment) gives them all.
pub fn synthesis_norms(kernel: Kernel, grid: &LatLong) -> Vec<f32> {
    // Column segments: [0,1), [1,2), [2,4), …, [cols/2, cols).
    let segment = |c: usize| if c == 0 { 0 } else { c.ilog2() as usize + 1 };
    let first = |s: usize| if s == 0 { 0 } else { 1usize << (s - 1) };
    let segments = segment(grid.cols - 1) + 1;
    let weights: Vec<f64> = (0..grid.rows).map(|r| grid.solid_angle(r)).collect();
    let mut norm = vec![vec![0f32; segments]; grid.rows];
    // One impulse per (row, segment), synthesised 16 at a time side by side.
    let impulses: Vec<(usize, usize)> = (0..grid.rows).flat_map(|r| (0..segments).map(move |s| (r, s))).collect();
    const BATCH: usize = 16;
    for batch in impulses.chunks(BATCH) {
        let lanes = batch.len();
        let mut units = vec![0f32; grid.len() * lanes];
        for (l, &(r, s)) in batch.iter().enumerate() {
            units[(r * grid.cols + first(s)) * lanes + l] = 1.0;
        }
        inverse_2d_lanes(kernel, grid, &mut units, Lanes { stride: lanes, first: 0, lanes });
        for (l, &(r, s)) in batch.iter().enumerate() {
            let e: f64 = (0..grid.len()).map(|i| f64::from(units[i * lanes + l]).powi(2) * weights[i / grid.cols]).sum();
            norm[r][s] = e.sqrt() as f32;
        }
    }
    (0..grid.len()).map(|i| norm[i / grid.cols][segment(i % grid.cols)]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GRIDS: [LatLong; 3] = [LatLong::RIG, LatLong { cols: 8, rows: 2 }, LatLong { cols: 4, rows: 16 }];

    fn patterns(grid: &LatLong) -> Vec<Vec<f32>> {
        let n = grid.len();
        vec![
            vec![0.5; n],
            (0..n).map(|i| if i == n / 3 { 1.0 } else { 0.0 }).collect(),
            (0..n).map(|i| if i % grid.cols < grid.cols / 2 { -1.0 } else { 2.0 }).collect(),
            (0..n).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect(),
        ]
    }

    /// A 2-D transform level by level through the 1-D lifting in f64 (`forward`,
    /// `inverse` or `inverse_transposed` of this module's parent), each line rounded to
    /// f32 as the grid holds it between passes.
    fn lines_in_f64(kernel: Kernel, grid: &LatLong, x: &[f32], op: Op) -> Vec<f32> {
        let cols = grid.cols;
        let mut y = x.to_vec();
        let line = |y: &mut [f32], len: usize, index: &dyn Fn(usize) -> usize, boundary: Boundary| {
            let signal: Vec<f64> = (0..len).map(|i| f64::from(y[index(i)])).collect();
            let out = match op {
                Op::Forward => {
                    let (s, d) = crate::wavelet::forward(kernel, boundary, &signal);
                    [s, d].concat()
                }
                Op::Transposed => {
                    let (s, d) = crate::wavelet::inverse_transposed(kernel, boundary, &signal);
                    [s, d].concat()
                }
                Op::Inverse => crate::wavelet::inverse(kernel, boundary, &signal[..len / 2], &signal[len / 2..]),
            };
            for (i, v) in out.into_iter().enumerate() {
                y[index(i)] = v as f32;
            }
        };
        let rows = |y: &mut [f32], h: usize, w: usize| (0..h).for_each(|r| line(y, w, &|i| r * cols + i, Boundary::Periodic));
        let columns = |y: &mut [f32], h: usize, w: usize| (0..w).for_each(|c| line(y, h, &|i| i * cols + c, Boundary::Symmetric));
        match op {
            Op::Forward | Op::Transposed => {
                for (h, w) in levels(grid) {
                    if w > 1 {
                        rows(&mut y, h, w);
                    }
                    if h > 1 {
                        columns(&mut y, h, w);
                    }
                }
            }
            Op::Inverse => {
                for (h, w) in levels(grid).into_iter().rev() {
                    if h > 1 {
                        columns(&mut y, h, w);
                    }
                    if w > 1 {
                        rows(&mut y, h, w);
                    }
                }
            }
        }
        y
    }

    /// The grid's transforms (forward, synthesis and its transpose, which relighting
    /// projects the lighting with) lift in f64 and round to f32 once a pass, every lane of
    /// a tile alike (48 at once, then one by one). This pins the precision as well as the
    /// arithmetic: the forward lifting in f32, tried, raised `study compression`'s L2 on
    /// sim.toml's capture by up to 2.6e-6 (0.8 %, 9/7 at 4,096 coefficients, f16).
    #[test]
    fn the_2d_transforms_of_many_lanes_give_the_bits_of_the_1d_lifting_in_f64_line_by_line() {
        for grid in GRIDS {
            for kernel in Kernel::ALL {
                let pats = patterns(&grid);
                // A tile's 48 lanes alone (whose column passes lift adjacent columns
                // together), and with one more lane (whose do not): the patterns in turn,
                // every other round of them scaled far from 1.
                for lanes in [48, 49] {
                    let inputs: Vec<Vec<f32>> = (0..lanes)
                        .map(|l| {
                            let scale = if (l / pats.len()) % 2 == 1 { 1e-12 } else { 1.0 };
                            pats[l % pats.len()].iter().map(|v| v * scale).collect()
                        })
                        .collect();
                    // The tile, cell after cell, its lanes side by side.
                    let tile: Vec<f32> = (0..grid.len()).flat_map(|i| inputs.iter().map(move |x| x[i])).collect();
                    for op in [Op::Forward, Op::Inverse, Op::Transposed] {
                        let mut data = tile.clone();
                        transform(kernel, &grid, &mut data, Lanes { stride: lanes, first: 0, lanes }, op);
                        for (l, x) in inputs.iter().enumerate() {
                            let reference = lines_in_f64(kernel, &grid, x, op);
                            for (i, want) in reference.into_iter().enumerate() {
                                let got = data[i * lanes + l];
                                assert_eq!(got.to_bits(), want.to_bits(), "{kernel:?} {grid:?} {op:?} {lanes} lanes, lane {l} cell {i}: {got} against {want}");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_2d_transform_reconstructs_perfectly_within_f32_rounding() {
        for grid in GRIDS {
            for kernel in Kernel::ALL {
                for x in patterns(&grid) {
                    let mut y = x.clone();
                    forward_2d(kernel, &grid, &mut y);
                    inverse_2d(kernel, &grid, &mut y);
                    for (a, b) in x.iter().zip(&y) {
                        assert!((a - b).abs() < 1e-5, "{kernel:?} {grid:?}: {a} vs {b}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_constant_becomes_a_single_coefficient() {
        for kernel in Kernel::ALL {
            let grid = LatLong::RIG;
            let mut y = vec![0.25f32; grid.len()];
            forward_2d(kernel, &grid, &mut y);
            assert!((y[0] - 0.25).abs() < 1e-6, "{kernel:?}: {}", y[0]);
            assert!(y[1..].iter().all(|v| v.abs() < 1e-5), "{kernel:?}");
        }
    }

    #[test]
    fn the_transposed_synthesis_is_the_adjoint_of_the_2d_synthesis() {
        for grid in GRIDS {
            for kernel in Kernel::ALL {
                let pats = patterns(&grid);
                let (c, x) = (&pats[3], &pats[2]);
                let mut sc = c.clone();
                inverse_2d(kernel, &grid, &mut sc);
                let mut tx = x.clone();
                synthesis_transposed_2d(kernel, &grid, &mut tx);
                let a: f64 = sc.iter().zip(x).map(|(p, q)| f64::from(*p) * f64::from(*q)).sum();
                let b: f64 = c.iter().zip(&tx).map(|(p, q)| f64::from(*p) * f64::from(*q)).sum();
                assert!((a - b).abs() < 1e-4 * a.abs().max(1.0), "{kernel:?} {grid:?}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn synthesis_norms_match_a_synthesis_of_each_coefficient() {
        let grid = LatLong::RIG;
        for kernel in Kernel::ALL {
            let norms = synthesis_norms(kernel, &grid);
            for i in [0, 1, 3, 200, 255, 256 + 77, 40 * 256 + 130, grid.len() - 1] {
                let mut unit = vec![0f32; grid.len()];
                unit[i] = 1.0;
                inverse_2d(kernel, &grid, &mut unit);
                let e: f64 = unit.iter().enumerate().map(|(k, &v)| f64::from(v).powi(2) * grid.solid_angle(k / grid.cols)).sum();
                assert!((e.sqrt() as f32 / norms[i] - 1.0).abs() < 1e-4, "{kernel:?} coefficient {i}: {} vs {}", e.sqrt(), norms[i]);
            }
        }
    }
}
