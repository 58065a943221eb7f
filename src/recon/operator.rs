//! The shared linear operators every reconstruction method is built from.
//!
//! With the sample directions fixed, a method is a linear map from a pixel's N sample
//! values to M values of R(ω), the same for every pixel (DESIGN.md). An operator applies
//! that map to many pixels at once: its input holds N rows of `lanes` values (one lane per
//! pixel and colour channel), its output M rows, so that every inner loop runs over lanes
//! with a weight shared by all of them. Weights are f32, as is the bulk data; they are
//! computed in f64 by the methods.

/// A linear map from `inputs()` rows of lanes to `outputs()` rows of lanes.
pub trait Operator: Send + Sync {
    fn inputs(&self) -> usize;
    fn outputs(&self) -> usize;
    /// Overwrites `out` (`outputs() × lanes`) with the map applied to `input`
    /// (`inputs() × lanes`), both row-major.
    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]);
}

/// The operator's gain in the max norm, max over outputs of Σ |weight| (its ∞-norm): the
/// most a sample of magnitude 1 (all of them at once, with the worst signs) can make any
/// output.
pub fn gain(op: &dyn Operator) -> f64 {
    let mut sums = vec![0f64; op.outputs()];
    for_each_weight_batch(op, |out, lanes| {
        for (sum, row) in sums.iter_mut().zip(out.chunks_exact(lanes)) {
            *sum += row.iter().map(|w| f64::from(w.abs())).sum::<f64>();
        }
    });
    sums.into_iter().fold(0.0, f64::max)
}

/// The operator's weights, 48 inputs at a time: `visit(out, lanes)` gets the operator
/// applied to `lanes` unit inputs (`outputs() × lanes`, row-major, lane l the weights of
/// one input), and may change them.
pub fn for_each_weight_batch(op: &dyn Operator, mut visit: impl FnMut(&mut [f32], usize)) {
    const BATCH: usize = 48;
    let (n, m) = (op.inputs(), op.outputs());
    let mut out = vec![0f32; m * BATCH];
    for first in (0..n).step_by(BATCH) {
        let lanes = BATCH.min(n - first);
        let mut unit = vec![0f32; n * lanes];
        for l in 0..lanes {
            unit[(first + l) * lanes + l] = 1.0;
        }
        let out = &mut out[..m * lanes];
        op.apply(&unit, lanes, out);
        visit(out, lanes);
    }
}

/// `out += w · x`, the one inner loop of every operator.
#[inline]
pub fn axpy(out: &mut [f32], w: f32, x: &[f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o += w * v;
    }
}

/// A sparse matrix in compressed rows: each output row is a short weighted sum of inputs
/// (zero-order hold, linear interpolation, IDW, the B-spline steps).
#[derive(Debug, Clone)]
pub struct Sparse {
    inputs: usize,
    offsets: Vec<u32>,
    columns: Vec<u32>,
    weights: Vec<f32>,
}

impl Sparse {
    /// Builds from one list of `(input, weight)` per output row; exact zeros are dropped.
    pub fn from_rows(inputs: usize, rows: impl IntoIterator<Item = Vec<(usize, f64)>>) -> Sparse {
        let mut s = Sparse { inputs, offsets: vec![0], columns: Vec::new(), weights: Vec::new() };
        for row in rows {
            for (c, w) in row {
                debug_assert!(c < inputs && w.is_finite());
                if w != 0.0 {
                    s.columns.push(c as u32);
                    s.weights.push(w as f32);
                }
            }
            s.offsets.push(s.columns.len() as u32);
        }
        s
    }

    pub fn nonzeros(&self) -> usize {
        self.weights.len()
    }

    /// The `(input, weight)` pairs of output row `row`.
    pub fn row(&self, row: usize) -> impl Iterator<Item = (usize, f32)> + '_ {
        let (a, b) = (self.offsets[row] as usize, self.offsets[row + 1] as usize);
        self.columns[a..b].iter().zip(&self.weights[a..b]).map(|(&c, &w)| (c as usize, w))
    }

    /// `out += self · input` without clearing `out` first.
    pub fn accumulate(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        for (row, o) in out.chunks_exact_mut(lanes).enumerate() {
            for (c, w) in self.row(row) {
                axpy(o, w, &input[c * lanes..(c + 1) * lanes]);
            }
        }
    }
}

impl Operator for Sparse {
    fn inputs(&self) -> usize {
        self.inputs
    }
    fn outputs(&self) -> usize {
        self.offsets.len() - 1
    }
    /// Each output row is summed in registers, 16 lanes at a time, and written once: the
    /// B-spline evaluation's 16 taps would otherwise read and write the row 16 times.
    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        sparse_apply(&self.offsets, &self.columns, &self.weights, input, lanes, out);
    }
}

/// [`Sparse`]'s product, compiled for the SIMD widths the CPU may have (chosen at run
/// time; the same bits from each: no fused multiply-adds, the same order per lane).
#[multiversion::multiversion(targets("x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn sparse_apply(offsets: &[u32], columns: &[u32], weights: &[f32], input: &[f32], lanes: usize, out: &mut [f32]) {
    // Lanes `start..start + N` of one output row, summed tap by tap in registers.
    #[inline(always)]
    fn chunk<const N: usize>(cols: &[u32], ws: &[f32], input: &[f32], lanes: usize, start: usize, o: &mut [f32]) {
        let mut acc = [0f32; N];
        for (&c, &w) in cols.iter().zip(ws) {
            let at = c as usize * lanes + start;
            let x: &[f32; N] = input[at..at + N].try_into().expect("N lanes");
            for i in 0..N {
                acc[i] += w * x[i];
            }
        }
        o[start..start + N].copy_from_slice(&acc);
    }
    for (row, o) in out.chunks_exact_mut(lanes).enumerate() {
        let (a, b) = (offsets[row] as usize, offsets[row + 1] as usize);
        let (cols, ws) = (&columns[a..b], &weights[a..b]);
        let mut start = 0;
        // A whole tile of 16 pixels (48 lanes) at once, then 16 lanes, then one by one;
        // each lane's sum runs over the taps in the same order whichever way.
        while start + 48 <= lanes {
            chunk::<48>(cols, ws, input, lanes, start, o);
            start += 48;
        }
        while start + 16 <= lanes {
            chunk::<16>(cols, ws, input, lanes, start, o);
            start += 16;
        }
        for (l, v) in o.iter_mut().enumerate().skip(start) {
            *v = cols.iter().zip(ws).map(|(&c, &w)| w * input[c as usize * lanes + l]).sum();
        }
    }
}

/// A dense matrix, rows × columns, row-major: the projections of the least-squares methods
/// and their syntheses at scattered points.
#[derive(Debug, Clone)]
pub struct Dense {
    pub rows: usize,
    pub cols: usize,
    pub values: Vec<f32>,
}

impl Dense {
    pub fn from_fn(rows: usize, cols: usize, f: impl Fn(usize, usize) -> f64) -> Dense {
        let mut values = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            for c in 0..cols {
                values.push(f(r, c) as f32);
            }
        }
        Dense { rows, cols, values }
    }

    pub fn get(&self, r: usize, c: usize) -> f32 {
        self.values[r * self.cols + c]
    }
}

impl Operator for Dense {
    fn inputs(&self) -> usize {
        self.cols
    }
    fn outputs(&self) -> usize {
        self.rows
    }
    /// Four output rows by 16 lanes at a time, summed in registers (see [`dense_apply`]).
    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        dense_apply(&self.values, self.rows, self.cols, input, lanes, out);
    }
}

/// [`Dense`]'s product: blocks of four output rows by 16 lanes (then 4, then 1 lane), each
/// summed over the inputs in registers, so that an input row is loaded once for four
/// outputs and no output is stored until it is whole (one multiply-add of a weight over a
/// row of lanes at a time read and wrote the row once per weight). Compiled for the SIMD
/// widths the CPU may have; each lane's sum runs over the inputs in order, with no fused
/// multiply-adds, so every width (and every blocking) gives the bits of a lone `Σ w·x`
/// loop, and a field does not depend on the machine that made it.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn dense_apply(values: &[f32], rows: usize, cols: usize, input: &[f32], lanes: usize, out: &mut [f32]) {
    struct Operands<'a> {
        values: &'a [f32],
        cols: usize,
        input: &'a [f32],
        lanes: usize,
    }
    // Rows `first..first + R`, lanes `start..start + N`.
    #[inline(always)]
    fn block<const R: usize, const N: usize>(m: &Operands<'_>, first: usize, start: usize, out: &mut [f32]) {
        let mut acc = [[0f32; N]; R];
        for c in 0..m.cols {
            let x: &[f32; N] = m.input[c * m.lanes + start..c * m.lanes + start + N].try_into().expect("N lanes");
            for (r, acc) in acc.iter_mut().enumerate() {
                let w = m.values[(first + r) * m.cols + c];
                for i in 0..N {
                    acc[i] += w * x[i];
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            out[(first + r) * m.lanes + start..(first + r) * m.lanes + start + N].copy_from_slice(acc);
        }
    }
    // Lanes from `start` on, N at a time, for `take` (4 or 1) rows from `first`.
    #[inline(always)]
    fn groups<const N: usize>(m: &Operands<'_>, first: usize, take: usize, start: &mut usize, out: &mut [f32]) {
        while *start + N <= m.lanes {
            if take == 4 {
                block::<4, N>(m, first, *start, out);
            } else {
                block::<1, N>(m, first, *start, out);
            }
            *start += N;
        }
    }
    let m = Operands { values, cols, input, lanes };
    let mut first = 0;
    while first < rows {
        let take = if first + 4 <= rows { 4 } else { 1 };
        let mut start = 0;
        groups::<16>(&m, first, take, &mut start, out);
        groups::<4>(&m, first, take, &mut start, out);
        groups::<1>(&m, first, take, &mut start, out);
        first += take;
    }
}

/// The same dense matrix applied to each of `blocks` consecutive blocks of rows
/// (I ⊗ M): the azimuthal synthesis of spherical harmonics, row by row of the grid.
pub struct BlockDiagonal {
    pub blocks: usize,
    pub matrix: Dense,
}

impl Operator for BlockDiagonal {
    fn inputs(&self) -> usize {
        self.blocks * self.matrix.cols
    }
    fn outputs(&self) -> usize {
        self.blocks * self.matrix.rows
    }
    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        let (bi, bo) = (self.matrix.cols * lanes, self.matrix.rows * lanes);
        for b in 0..self.blocks {
            self.matrix.apply(&input[b * bi..(b + 1) * bi], lanes, &mut out[b * bo..(b + 1) * bo]);
        }
    }
}

/// A separable map on a 2-D array of inputs (`left.cols` rows × `right.cols` columns,
/// row-major): out = left · X · rightᵀ. The wavelet interpolation on the grid.
pub struct Kronecker {
    pub left: Dense,
    pub right: Dense,
}

impl Operator for Kronecker {
    fn inputs(&self) -> usize {
        self.left.cols * self.right.cols
    }
    fn outputs(&self) -> usize {
        self.left.rows * self.right.rows
    }
    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        let (b, d, c) = (self.left.cols, self.right.cols, self.right.rows);
        // Along the rows first: each input row of d values becomes c values.
        let mut t = vec![0f32; b * c * lanes];
        for j in 0..b {
            let x = &input[j * d * lanes..(j + 1) * d * lanes];
            self.right.apply(x, lanes, &mut t[j * c * lanes..(j + 1) * c * lanes]);
        }
        // Then down the columns: `left` applied to rows of c·lanes lanes.
        self.left.apply(&t, c * lanes, out);
    }
}

/// Operators applied one after the other (a projection, then a synthesis).
pub struct Chain(pub Vec<Box<dyn Operator>>);

impl Operator for Chain {
    fn inputs(&self) -> usize {
        self.0[0].inputs()
    }
    fn outputs(&self) -> usize {
        self.0[self.0.len() - 1].outputs()
    }
    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        let Some((last, first)) = self.0.split_last() else { return };
        let mut current: Option<Vec<f32>> = None;
        for op in first {
            let mut next = vec![0f32; op.outputs() * lanes];
            op.apply(current.as_deref().unwrap_or(input), lanes, &mut next);
            current = Some(next);
        }
        last.apply(current.as_deref().unwrap_or(input), lanes, out);
    }
}

/// Picks input rows by index: the reordering of samples into a lattice.
pub struct Gather(pub Vec<usize>, pub usize);

impl Operator for Gather {
    fn inputs(&self) -> usize {
        self.1
    }
    fn outputs(&self) -> usize {
        self.0.len()
    }
    fn apply(&self, input: &[f32], lanes: usize, out: &mut [f32]) {
        for (o, &i) in out.chunks_exact_mut(lanes).zip(&self.0) {
            o.copy_from_slice(&input[i * lanes..(i + 1) * lanes]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: &Dense, x: &[f32], lanes: usize) -> Vec<f32> {
        let mut out = vec![0f32; m.rows * lanes];
        for r in 0..m.rows {
            for l in 0..lanes {
                out[r * lanes + l] = (0..m.cols).map(|c| m.get(r, c) * x[c * lanes + l]).fold(0.0, |sum, v| sum + v);
            }
        }
        out
    }

    #[test]
    fn the_dense_product_gives_the_bits_of_a_lone_sum_for_every_shape_and_lane_count() {
        // Rows around the blocks of four, lanes around the groups of 16 and 4.
        for (rows, cols) in [(1, 1), (3, 7), (4, 5), (9, 13), (12, 2)] {
            let m = Dense::from_fn(rows, cols, |r, c| ((r * 31 + c * 17) % 23) as f64 / 7.0 - 1.5);
            for lanes in [1, 3, 4, 15, 16, 17, 36, 48, 50] {
                let x: Vec<f32> = (0..cols * lanes).map(|i| (i as f32 * 0.731).sin() * 1e3_f32.powi(i as i32 % 3 - 1)).collect();
                let mut out = vec![f32::NAN; rows * lanes];
                m.apply(&x, lanes, &mut out);
                let want: Vec<u32> = naive(&m, &x, lanes).iter().map(|v| v.to_bits()).collect();
                assert_eq!(out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want, "{rows} × {cols}, {lanes} lanes");
            }
        }
    }

    #[test]
    fn kronecker_equals_the_dense_product_it_factors() {
        let left = Dense::from_fn(3, 2, |r, c| (r * 2 + c) as f64 * 0.5 - 1.0);
        let right = Dense::from_fn(4, 3, |r, c| ((r + 1) * (c + 2)) as f64 * 0.1);
        let full = Dense::from_fn(12, 6, |r, c| f64::from(left.get(r / 4, c / 3)) * f64::from(right.get(r % 4, c % 3)));
        let lanes = 5;
        let x: Vec<f32> = (0..6 * lanes).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut out = vec![0f32; 12 * lanes];
        Kronecker { left, right }.apply(&x, lanes, &mut out);
        for (a, b) in out.iter().zip(naive(&full, &x, lanes)) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    #[test]
    fn sparse_and_chain_agree_with_dense() {
        let a = Dense::from_fn(3, 4, |r, c| if (r + c) % 2 == 0 { (r + c) as f64 } else { 0.0 });
        let s = Sparse::from_rows(4, (0..3).map(|r| (0..4).map(|c| (c, f64::from(a.get(r, c)))).collect()));
        assert_eq!(s.nonzeros(), 5);
        let lanes = 2;
        let x: Vec<f32> = (0..4 * lanes).map(|i| i as f32).collect();
        let mut out = vec![0f32; 3 * lanes];
        s.apply(&x, lanes, &mut out);
        assert_eq!(out, naive(&a, &x, lanes));
        let b = Dense::from_fn(2, 3, |r, c| (r as f64) - (c as f64));
        let mut chained = vec![0f32; 2 * lanes];
        Chain(vec![Box::new(s), Box::new(b.clone())]).apply(&x, lanes, &mut chained);
        assert_eq!(chained, naive(&b, &out, lanes));
    }
}
