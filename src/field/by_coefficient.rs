//! A field tile laid out by coefficient (field format versions 4 and 5): for each
//! coefficient index that any pixel of the tile keeps, the pixels that keep it and their
//! values, contiguous. Relighting under a cut lighting (Ng, Ramamoorthi and Hanrahan 2003)
//! reads only the runs of the lighting's kept coefficients, and a mapped file pages in
//! only those; a pixel-major tile would have to be read whole.
//!
//! ```text
//! u32 m                     coefficient indices held in the tile
//! u32                       CRC-32 of the directory and the scales (what follows, up to
//!                           the runs)
//! m × u16                   the indices, ascending
//! m × u32                   how many of the tile's pixels hold each (1 to the tile's pixels)
//! m × u32                   where each run starts, in bytes after the scales
//! m × f64                   each run's energy: Σ over its pixels of Σ_c value², of the
//!                           values as stored (f64: the squares of f32 values overflow f32)
//! m × u32                   each run's CRC-32
//! pixels × f32              (f16) each pixel's scale, its largest |value|
//!                           ([`super::file::f16_scaled`]); 1 for a pixel that keeps nothing
//! pixels × 3 f32            (q9, instead) each pixel's scale per channel, the same per
//!                           channel
//! m runs, in index order    the holders, left out when every pixel of the tile holds the
//!                           index, else as a bitmap of the tile's pixels (version 5, when
//!                           smaller) or count × u16 (pixel within the tile, ascending);
//!                           then count × 3 values
//! ```
//! Values, RGB, each divided by its pixel's scale unless f32: f16 or f32 as such, or q9
//! (version 5): one u32 per coefficient, three 9-bit two's-complement mantissas m (red in
//! the low bits) and a shared 5-bit exponent e on top, value = m × 2^−(e+7) × the pixel's
//! scale of the channel. The exponent is the largest that keeps every |m| ≤ 255, so the
//! largest channel has 8 or 9 significant bits whatever its magnitude, down to 2^−38 of
//! the pixel's largest value. Scales per channel make a pixel's channels alike in
//! magnitude (its colour is in the scales), so the shared exponent costs the smaller
//! channels little; with one scale, a pixel's blue DC was quantised against its red.
//! One step per run instead of an exponent per value would cost nothing per value, but
//! it quantises a diffuse pixel's small detail coefficients against a highlight's large
//! ones in the same tile: tried on `sim.toml`'s capture, that was 2.5 % off a sliver's
//! frame at 10 bits.
//!
//! Every part is a whole number of 2-byte units, so a tile that starts on an even byte
//! (the writer starts each at a multiple of 8) has its u16 and f16 arrays aligned, and
//! relighting reads them in place. The CRCs let a mapped field check what it reads and
//! only that: the directory when it is opened, each run the first time it is relit
//! (the file's SHA-256 of the whole tile would have every frame read every byte).

use super::file::{f16_scaled, Precision};
use super::Sparse;

/// The most pixels a tile laid out by coefficient may have: holders are u16.
pub const MAX_TILE_PIXELS: usize = 1 << 16;
/// Bytes of one directory entry: index, count, start, energy, CRC.
const DIRECTORY_ENTRY: usize = 2 + 4 + 4 + 8 + 4;

/// The bytes before a tile's runs: its count and CRC, the directory of `held` runs and the
/// pixels' scales (None past `usize`).
fn head_bytes(held: usize, pixels: usize, precision: Precision) -> Option<usize> {
    held.checked_mul(DIRECTORY_ENTRY)?.checked_add(8)?.checked_add(4usize.checked_mul(scales_per_pixel(precision))?.checked_mul(pixels)?)
}

/// The first field format version whose holders may be bitmaps.
const BITMAPS_SINCE: u32 = 5;

/// How a tile's runs are stored: the precision of their values, and whether their holders
/// may be bitmaps (version 5 on).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Coding {
    pub precision: Precision,
    pub bitmaps: bool,
}

impl Coding {
    /// The coding of a field file of this version and precision.
    pub fn of(version: u32, precision: Precision) -> Coding {
        Coding { precision, bitmaps: version >= BITMAPS_SINCE }
    }

    /// What this build writes.
    pub fn current(precision: Precision) -> Coding {
        Coding::of(super::file::VERSION, precision)
    }

    /// Bytes of the holders of a run of `count` of a tile's `pixels`.
    fn holder_bytes(self, count: usize, pixels: usize) -> usize {
        let bitmap = 2 * pixels.div_ceil(16);
        if count == pixels {
            0
        } else if self.bitmaps && bitmap < 2 * count {
            bitmap
        } else {
            2 * count
        }
    }

    /// Bytes of a run's `count` × 3 values.
    fn value_bytes(self, count: usize) -> usize {
        match self.precision {
            Precision::F16 => 6 * count,
            Precision::F32 => 12 * count,
            Precision::Q9 => 4 * count,
        }
    }

    fn run_bytes(self, count: usize, pixels: usize) -> usize {
        self.holder_bytes(count, pixels) + self.value_bytes(count)
    }
}

/// What is wrong with a tile's bytes, or with pixels that cannot be laid out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LayoutError {
    /// The bytes end before what the directory says, or go on past it.
    #[error("{0}")]
    Size(String),
    /// The directory contradicts itself or the field (an index outside it, a count of 0
    /// or above the tile's pixels, runs out of order).
    #[error("{0}")]
    Directory(String),
    /// A pixel's indices are not strictly ascending, or it has more than the tile can hold.
    #[error("{0}")]
    Pixels(String),
    /// A part's CRC-32 does not match: its bytes changed since they were written.
    #[error("{0}: checksum mismatch")]
    Checksum(String),
}

fn u16_at(b: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([b[2 * i], b[2 * i + 1]])
}

fn u32_at(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]])
}

/// A tile's bytes, parsed and checked: the directory's arrays and where the runs are.
#[derive(Debug, Clone, Copy)]
pub struct Tile<'a> {
    pub pixels: usize,
    coding: Coding,
    indices: &'a [u8],
    counts: &'a [u8],
    starts: &'a [u8],
    energies: &'a [u8],
    crcs: &'a [u8],
    scales: &'a [u8],
    /// The directory's stored CRC, and the directory and scales it covers.
    head: (u32, &'a [u8]),
    runs: &'a [u8],
}

/// Which of a tile's pixels hold a run's index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Holders<'a> {
    /// Every pixel of the tile.
    All,
    /// A u16 per holder, ascending (little-endian bytes).
    List(&'a [u8]),
    /// Bit p % 16 of u16 p / 16 is set for a holder p (little-endian bytes).
    Bitmap(&'a [u8]),
}

impl Holders<'_> {
    /// The holders' bytes (empty for all).
    pub fn bytes(&self) -> &[u8] {
        match self {
            Holders::All => &[],
            Holders::List(b) | Holders::Bitmap(b) => b,
        }
    }

    /// Calls `f` with each holder, ascending, for `pixels` pixels; stops and says false if
    /// `f` does.
    pub fn each(&self, pixels: usize, mut f: impl FnMut(usize) -> bool) -> bool {
        match self {
            Holders::All => (0..pixels).all(f),
            Holders::List(b) => b.chunks_exact(2).all(|h| f(usize::from(u16::from_le_bytes([h[0], h[1]])))),
            Holders::Bitmap(b) => b.chunks_exact(2).enumerate().all(|(w, h)| {
                let mut bits = u16::from_le_bytes([h[0], h[1]]);
                while bits != 0 {
                    if !f(16 * w + bits.trailing_zeros() as usize) {
                        return false;
                    }
                    bits &= bits - 1;
                }
                true
            }),
        }
    }
}

/// One coefficient's run in a tile.
#[derive(Debug, Clone, Copy)]
pub struct Run<'a> {
    pub index: u16,
    /// How many pixels hold it.
    pub count: usize,
    pub holders: Holders<'a>,
    /// 3 per holder, as the precision stores them.
    pub values: &'a [u8],
}

/// A run's `count` × 3 stored values as f32 into `out`, before its pixels' scales (f16 in
/// place where aligned, with F16C where the CPU has it).
pub fn widen(values: &[u8], precision: Precision, count: usize, out: &mut Vec<f32>) {
    use half::slice::HalfFloatSliceExt;
    let n = 3 * count;
    match precision {
        Precision::F16 => {
            out.resize(n, 0.0);
            match bytemuck::try_cast_slice::<u8, half::f16>(&values[..2 * n]) {
                Ok(h) if cfg!(target_endian = "little") => h.convert_to_f32_slice(out),
                _ => out.iter_mut().zip(values.chunks_exact(2)).for_each(|(o, b)| *o = half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
            }
        }
        Precision::F32 => {
            out.clear();
            out.extend(values[..4 * n].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
        }
        Precision::Q9 => {
            out.resize(n, 0.0);
            for (o, b) in out.chunks_exact_mut(3).zip(values[..4 * count].chunks_exact(4)) {
                o.copy_from_slice(&q9_values(b));
            }
        }
    }
}

/// The three values of a q9 word (4 little-endian bytes), before its pixel's scales.
#[inline(always)]
pub fn q9_values(b: &[u8]) -> [f32; 3] {
    let word = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    // 2^−(e+7) built as an f32 (e ≤ 31 keeps it normal); each mantissa shifted to the
    // top, then arithmetically back, to extend its sign.
    let unit = f32::from_bits((127 - 7 - (word >> 27)) << 23);
    [((word << 23) as i32 >> 23) as f32 * unit, ((word << 14) as i32 >> 23) as f32 * unit, ((word << 5) as i32 >> 23) as f32 * unit]
}

/// How many scales a pixel has: none (f32), one (f16), one per channel (q9).
fn scales_per_pixel(precision: Precision) -> usize {
    match precision {
        Precision::F32 => 0,
        Precision::F16 => 1,
        Precision::Q9 => 3,
    }
}

/// A pixel's scales, per channel (the same three for f16; ones for f32): its largest
/// |value|, of all channels or of each, or 1 where that is 0.
fn pixel_scales(precision: Precision, values: &[f32]) -> [f32; 3] {
    match scales_per_pixel(precision) {
        0 => [1.0; 3],
        1 => [f16_scaled(values).0; 3],
        _ => {
            let largest = values.chunks_exact(3).fold([0f32; 3], |m, v| [0, 1, 2].map(|c| m[c].max(v[c].abs())));
            largest.map(|l| if l > 0.0 { l } else { 1.0 })
        }
    }
}

/// The q9 word of three values already divided by their pixel's scale (each in [−1, 1]).
#[inline(always)]
fn q9(u: [f32; 3]) -> (u32, [f32; 3]) {
    let largest = u.iter().fold(0f32, |m, v| m.max(v.abs()));
    // The largest e ≤ 31 with every |m| = |u| × 2^(e+7) rounding to at most 255: the
    // first e whose test passes (the test is exact, scaling by a power of two), searched
    // from the exponent of `largest`, which leaves it at most one step away.
    let short = |e: u32| largest * f32::from_bits((127 + 8 + e) << 23) < 255.5;
    let exponent = ((largest.to_bits() >> 23) & 0xff) as i32 - 127;
    let mut e = (-exponent).clamp(0, 31) as u32;
    while e > 0 && !short(e - 1) {
        e -= 1;
    }
    while e < 31 && short(e) {
        e += 1;
    }
    let unit = f32::from_bits((127 + 7 + e) << 23);
    let m = u.map(|v| (v * unit).round().clamp(-255.0, 255.0));
    let field = |c: usize| ((m[c] as i32) as u32 & 0x1ff) << (9 * c);
    (field(0) | field(1) | field(2) | e << 27, m.map(|m| m / unit))
}

impl<'a> Tile<'a> {
    /// Parses a tile of `pixels` pixels whose indices are below `cells`. Checks the
    /// directory (sizes, order, and that the runs fill the tile exactly), not the
    /// holders' or values' content, so that opening a large field reads only its
    /// directories; [`Tile::decode`] checks the rest.
    pub fn parse(bytes: &'a [u8], pixels: usize, coding: Coding, cells: usize) -> Result<Tile<'a>, LayoutError> {
        if coding.precision == Precision::Q9 && !coding.bitmaps {
            return Err(LayoutError::Directory("q9 values in a version-4 tile".into()));
        }
        let tile = Tile::view(bytes, pixels, coding)?;
        let dir = |what: String| LayoutError::Directory(what);
        let m = tile.len();
        if m > cells {
            return Err(dir(format!("{m} indices held, the field has {cells}")));
        }
        if crc32fast::hash(tile.head.1) != tile.head.0 {
            return Err(LayoutError::Checksum("its directory".into()));
        }
        let (indices, counts, starts) = (tile.indices, tile.counts, tile.starts);
        let mut end = 0usize;
        let mut last = None;
        for k in 0..m {
            let index = u16_at(indices, k);
            if usize::from(index) >= cells || last.is_some_and(|l| l >= index) {
                return Err(dir(format!("index {index} after {last:?} (the field has {cells})")));
            }
            last = Some(index);
            let count = u32_at(counts, k) as usize;
            if !(1..=pixels).contains(&count) {
                return Err(dir(format!("index {index} held by {count} of {pixels} pixels")));
            }
            if u32_at(starts, k) as usize != end {
                return Err(dir(format!("index {index}'s run starts at byte {}, not {end}", u32_at(starts, k))));
            }
            end += coding.run_bytes(count, pixels);
        }
        if end != tile.runs.len() {
            return Err(LayoutError::Size(format!("{} bytes of runs where the directory has {end}", tile.runs.len())));
        }
        Ok(tile)
    }

    /// The tile's arrays, without checking the directory's content: for a tile that
    /// [`Tile::parse`] has checked before. [`Tile::run`] still never reads past the bytes.
    pub fn view(bytes: &'a [u8], pixels: usize, coding: Coding) -> Result<Tile<'a>, LayoutError> {
        let size = |what: &str| LayoutError::Size(what.to_string());
        if bytes.len() < 8 {
            return Err(size("ends before its directory"));
        }
        let m = u32_at(bytes, 0) as usize;
        let head = head_bytes(m, pixels, coding.precision).filter(|&h| h <= bytes.len()).ok_or_else(|| size("ends inside its directory"))?;
        let (indices, rest) = bytes[8..head].split_at(2 * m);
        let (counts, rest) = rest.split_at(4 * m);
        let (starts, rest) = rest.split_at(4 * m);
        let (energies, rest) = rest.split_at(8 * m);
        let (crcs, scales) = rest.split_at(4 * m);
        let head_crc = (u32_at(bytes, 1), &bytes[8..head]);
        Ok(Tile { pixels, coding, indices, counts, starts, energies, crcs, scales, head: head_crc, runs: &bytes[head..] })
    }

    fn run_bytes(&self, count: usize) -> usize {
        self.coding.run_bytes(count, self.pixels)
    }

    pub fn precision(&self) -> Precision {
        self.coding.precision
    }

    /// How many indices the tile holds.
    pub fn len(&self) -> usize {
        self.indices.len() / 2
    }

    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    pub fn index(&self, k: usize) -> u16 {
        u16_at(self.indices, k)
    }

    /// How many of the tile's pixels hold run k.
    pub fn count(&self, k: usize) -> usize {
        u32_at(self.counts, k) as usize
    }

    /// Run k's energy, Σ over its pixels of Σ_c value².
    pub fn energy(&self, k: usize) -> f64 {
        f64::from_le_bytes(self.energies[8 * k..8 * k + 8].try_into().unwrap_or_default())
    }

    /// Where `index` is in the directory, if the tile holds it.
    pub fn find(&self, index: u16) -> Option<usize> {
        self.find_from(index, 0)
    }

    /// [`Tile::find`] among the directory's entries from `from` on.
    pub fn find_from(&self, index: u16, from: usize) -> Option<usize> {
        let (mut lo, mut hi) = (from, self.len());
        while lo < hi {
            let mid = (lo + hi) / 2;
            match u16_at(self.indices, mid).cmp(&index) {
                std::cmp::Ordering::Less => lo = mid + 1,
                std::cmp::Ordering::Greater => hi = mid,
                std::cmp::Ordering::Equal => return Some(mid),
            }
        }
        None
    }

    /// Whether run k's bytes are those it was written with (its CRC-32).
    pub fn run_intact(&self, k: usize) -> bool {
        let count = u32_at(self.counts, k) as usize;
        let at = u32_at(self.starts, k) as usize;
        at.checked_add(self.run_bytes(count)).and_then(|end| self.runs.get(at..end)).is_some_and(|b| crc32fast::hash(b) == u32_at(self.crcs, k))
    }

    /// Run k, or `None` if the directory points outside the tile (which [`Tile::parse`]
    /// refuses; a file changed under a map could still do it).
    pub fn run(&self, k: usize) -> Option<Run<'a>> {
        let count = u32_at(self.counts, k) as usize;
        let at = u32_at(self.starts, k) as usize;
        let bytes = self.runs.get(at..at.checked_add(self.run_bytes(count))?)?;
        let (holders, values) = bytes.split_at(self.coding.holder_bytes(count, self.pixels));
        let holders = if count == self.pixels {
            Holders::All
        } else if holders.len() == 2 * count {
            Holders::List(holders)
        } else {
            Holders::Bitmap(holders)
        };
        Some(Run { index: self.index(k), count, holders, values })
    }

    /// Pixel p's scale (1 in an f32 tile).
    pub fn scale(&self, p: usize) -> [f32; 3] {
        let at = |i: usize| f32::from_le_bytes(self.scales[4 * i..4 * i + 4].try_into().unwrap_or_default());
        match scales_per_pixel(self.coding.precision) {
            0 => [1.0; 3],
            1 => [at(p); 3],
            _ => [0, 1, 2].map(|c| at(3 * p + c)),
        }
    }

    /// The tile's pixels, each its indices ascending and values RGB (scales applied),
    /// with every holder, scale and value checked.
    pub fn decode(&self) -> Result<Vec<Sparse>, LayoutError> {
        let bad = |what: String| LayoutError::Directory(what);
        let mut out = vec![Sparse::default(); self.pixels];
        for p in 0..self.pixels {
            let s = self.scale(p);
            if !s.iter().all(|s| s.is_finite() && *s > 0.0) {
                return Err(bad(format!("pixel {p}'s scale is {s:?}")));
            }
        }
        let mut widened = Vec::new();
        for k in 0..self.len() {
            let run = self.run(k).ok_or_else(|| bad(format!("run {k} outside the tile")))?;
            if !self.run_intact(k) {
                return Err(LayoutError::Checksum(format!("index {}'s run", run.index)));
            }
            widen(run.values, self.precision(), run.count, &mut widened);
            let (mut j, mut last) = (0, None);
            let mut failure = None;
            let all_held = run.holders.each(self.pixels, |p| {
                if p >= self.pixels || last.is_some_and(|l| l >= p) || j >= run.count {
                    failure = Some(bad(format!("index {}: holder {p} after {last:?} in a tile of {} pixels", run.index, self.pixels)));
                    return false;
                }
                last = Some(p);
                let factor = self.scale(p);
                let pixel = &mut out[p];
                pixel.indices.push(run.index);
                for c in 0..3 {
                    let v = widened[3 * j + c] * factor[c];
                    if !v.is_finite() {
                        failure = Some(bad(format!("index {}: a value of {v}", run.index)));
                        return false;
                    }
                    pixel.values.push(v);
                }
                j += 1;
                true
            });
            if let Some(e) = failure {
                return Err(e);
            }
            if !all_held || j != run.count {
                return Err(bad(format!("index {}: {j} holders where the directory has {}", run.index, run.count)));
            }
        }
        Ok(out)
    }
}

/// A tile's bytes, laid out by coefficient as this build writes them, from its pixels
/// (each's indices strictly ascending, values finite). Deterministic: the same pixels give
/// the same bytes.
pub fn encode(pixels: &[Sparse], precision: Precision) -> Result<Vec<u8>, LayoutError> {
    encode_as(pixels, Coding::current(precision))
}

/// [`encode`] in another coding: a version-4 tile (lists for holders) for tests and
/// benchmarks. q9 needs version 5.
pub fn encode_as(pixels: &[Sparse], coding: Coding) -> Result<Vec<u8>, LayoutError> {
    let precision = coding.precision;
    if precision == Precision::Q9 && !coding.bitmaps {
        return Err(LayoutError::Pixels("q9 values in a version-4 tile".into()));
    }
    let n = pixels.len();
    if n > MAX_TILE_PIXELS {
        return Err(LayoutError::Pixels(format!("{n} pixels in a tile, at most {MAX_TILE_PIXELS}")));
    }
    let mut counts = vec![0u32; 1 << 16];
    for (p, px) in pixels.iter().enumerate() {
        if px.indices.windows(2).any(|w| w[0] >= w[1]) || px.values.len() != 3 * px.indices.len() {
            return Err(LayoutError::Pixels(format!("pixel {p} of the tile: indices not strictly ascending, or values not 3 per index")));
        }
        for &i in &px.indices {
            counts[usize::from(i)] += 1;
        }
    }
    let held: Vec<u16> = (0..=u16::MAX).filter(|&i| counts[usize::from(i)] > 0).collect();
    let m = held.len();
    let scales: Vec<[f32; 3]> = pixels.iter().map(|p| pixel_scales(precision, &p.values)).collect();
    let mut starts = Vec::with_capacity(m);
    let mut total = 0usize;
    for &i in &held {
        starts.push(total);
        total += coding.run_bytes(counts[usize::from(i)] as usize, n);
    }
    // One buffer: the runs are laid out in place after the directory and the scales, which
    // are filled in after them (they hold the runs' energies and CRCs).
    let head = head_bytes(m, n, precision).ok_or_else(|| LayoutError::Size(format!("{n} pixels' directory overflows")))?;
    let mut bytes = vec![0u8; head + total];
    let (directory, runs) = bytes.split_at_mut(head);
    let mut energies = vec![0f64; m];
    lay_out(&Layout { pixels, held: &held, counts: &counts, starts: &starts, coding }, &scales, runs, &mut energies);
    let mut at = 0;
    let mut put = |b: &[u8]| {
        directory[at..at + b.len()].copy_from_slice(b);
        at += b.len();
    };
    put(&(m as u32).to_le_bytes());
    put(&[0u8; 4]);
    held.iter().for_each(|i| put(&i.to_le_bytes()));
    held.iter().for_each(|&i| put(&counts[usize::from(i)].to_le_bytes()));
    starts.iter().for_each(|&s| put(&(s as u32).to_le_bytes()));
    energies.iter().for_each(|e| put(&e.to_le_bytes()));
    for (k, &start) in starts.iter().enumerate() {
        let end = starts.get(k + 1).copied().unwrap_or(total);
        put(&crc32fast::hash(&runs[start..end]).to_le_bytes());
    }
    for s in &scales {
        s[..scales_per_pixel(precision)].iter().for_each(|s| put(&s.to_le_bytes()));
    }
    debug_assert_eq!(at, head, "the head written is the head laid out");
    let crc = crc32fast::hash(&bytes[8..head]);
    bytes[4..8].copy_from_slice(&crc.to_le_bytes());
    Ok(bytes)
}

/// [`encode_as`]'s runs and their energies: every pixel's entries put in the runs that
/// `starts` (by position in `held`) opens in `runs`. Each precision has its own loop, with
/// the entry's store inlined, compiled for AVX and F16C as well where the CPU has them:
/// there an f16 entry takes one division and one conversion each way for its three values.
fn lay_out(at: &Layout<'_>, scales: &[[f32; 3]], runs: &mut [u8], energies: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx") && is_x86_feature_detected!("f16c") {
        // SAFETY: the CPU has AVX and F16C, as the function needs.
        return unsafe { lay_out_avx(at, scales, runs, energies) };
    }
    lay_out_portable(at, scales, runs, energies)
}

/// [`lay_out`] on any CPU.
fn lay_out_portable(at: &Layout<'_>, scales: &[[f32; 3]], runs: &mut [u8], energies: &mut [f64]) {
    lay_out_with(at, scales, runs, energies, store_f16)
}

/// [`lay_out`] on a CPU with AVX and F16C. The f16 store in SIMD gives [`store_f16`]'s
/// bits: IEEE division rounds each lane as a scalar division does, and the conversions
/// round to nearest even, as `half`'s do.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,f16c")]
fn lay_out_avx(at: &Layout<'_>, scales: &[[f32; 3]], runs: &mut [u8], energies: &mut [f64]) {
    use std::arch::x86_64::*;
    lay_out_with(at, scales, runs, energies, |dst, v, scale| {
        let scale = _mm_set1_ps(scale);
        let h = _mm_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(_mm_div_ps(_mm_set_ps(0.0, v[2], v[1], v[0]), scale));
        dst.copy_from_slice(&(_mm_cvtsi128_si64(h) as u64).to_le_bytes()[..6]);
        let mut stored = [0f32; 4];
        // SAFETY: `stored` holds the four lanes.
        unsafe { _mm_storeu_ps(stored.as_mut_ptr(), _mm_mul_ps(_mm_cvtph_ps(h), scale)) };
        squares(&stored)
    })
}

/// The loop of `at`'s precision, with `f16` storing an f16 entry (its bytes, its three
/// values, its pixel's scale) and returning the squares of the values as stored.
#[inline(always)]
fn lay_out_with(at: &Layout<'_>, scales: &[[f32; 3]], runs: &mut [u8], energies: &mut [f64], f16: impl Fn(&mut [u8], &[f32], f32) -> f64) {
    match at.coding.precision {
        Precision::F16 => at.fill(runs, energies, 6, |dst, v, p| f16(dst, v, scales[p][0])),
        Precision::F32 => at.fill(runs, energies, 12, |dst, v, _| store_f32(dst, v)),
        Precision::Q9 => at.fill(runs, energies, 4, |dst, v, p| store_q9(dst, v, scales[p])),
    }
}

/// Σ_c v_c² in f64 of an entry's three values, channel by channel (each run's energy adds
/// these, entry by entry).
#[inline(always)]
fn squares(v: &[f32]) -> f64 {
    v[..3].iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>()
}

/// An f16 entry: the three values against the pixel's scale; the squares of the values as
/// stored.
#[inline(always)]
fn store_f16(dst: &mut [u8], v: &[f32], scale: f32) -> f64 {
    let h = [0, 1, 2].map(|c| half::f16::from_f32(v[c] / scale));
    for (c, h) in h.iter().enumerate() {
        dst[2 * c..2 * c + 2].copy_from_slice(&h.to_le_bytes());
    }
    squares(&h.map(|h| h.to_f32() * scale))
}

/// An f32 entry, and its squares.
#[inline(always)]
fn store_f32(dst: &mut [u8], v: &[f32]) -> f64 {
    for (c, &v) in v[..3].iter().enumerate() {
        dst[4 * c..4 * c + 4].copy_from_slice(&v.to_le_bytes());
    }
    squares(v)
}

/// A q9 entry against the pixel's scales per channel; the squares of the values as stored.
#[inline(always)]
fn store_q9(dst: &mut [u8], v: &[f32], scale: [f32; 3]) -> f64 {
    let (word, stored) = q9([0, 1, 2].map(|c| v[c] / scale[c]));
    dst.copy_from_slice(&word.to_le_bytes());
    squares(&[0, 1, 2].map(|c| stored[c] * scale[c]))
}

/// What [`lay_out`] lays out, and where.
struct Layout<'a> {
    pixels: &'a [Sparse],
    held: &'a [u16],
    counts: &'a [u32],
    starts: &'a [usize],
    coding: Coding,
}

impl Layout<'_> {
    /// Every pixel's entries into the runs, `store(entry's bytes, its three values, pixel)`
    /// writing each and returning the squares of its values as stored.
    ///
    /// Sixteen pixels at a time (one word of a bitmap), run by run: each run gets the
    /// group's entries side by side and its bitmap word in one store, where pixel by pixel
    /// every entry went to a different run of a buffer far larger than the cache, and a
    /// bitmap's bit was read back to be set. Within a run the pixels still come in order,
    /// so the bytes and the energies' sums are the same.
    #[inline(always)]
    fn fill(&self, runs: &mut [u8], energies: &mut [f64], entry: usize, mut store: impl FnMut(&mut [u8], &[f32], usize) -> f64) {
        let n = self.pixels.len();
        let mut filled = vec![0usize; self.held.len()];
        let mut group_of = vec![0u16; 1 << 16];
        for (group, members) in self.pixels.chunks(16).enumerate() {
            for (g, px) in members.iter().enumerate() {
                for &i in &px.indices {
                    group_of[usize::from(i)] |= 1 << g;
                }
            }
            let mut next = [0usize; 16];
            for (k, &i) in self.held.iter().enumerate() {
                let mut mask = std::mem::take(&mut group_of[usize::from(i)]);
                if mask == 0 {
                    continue;
                }
                let count = self.counts[usize::from(i)] as usize;
                let holder_bytes = self.coding.holder_bytes(count, n);
                let list = holder_bytes == 2 * count;
                let start = self.starts[k];
                if holder_bytes > 0 && !list {
                    runs[start + 2 * group..][..2].copy_from_slice(&mask.to_le_bytes());
                }
                let (mut e, mut energy) = (filled[k], energies[k]);
                while mask != 0 {
                    let g = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    let p = 16 * group + g;
                    let j = next[g];
                    next[g] += 1;
                    if list {
                        runs[start + 2 * e..][..2].copy_from_slice(&(p as u16).to_le_bytes());
                    }
                    let values = &members[g].values[3 * j..3 * j + 3];
                    energy += store(&mut runs[start + holder_bytes + entry * e..][..entry], values, p);
                    e += 1;
                }
                (filled[k], energies[k]) = (e, energy);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixels(n: usize) -> Vec<Sparse> {
        (0..n)
            .map(|p| {
                // Index 0 held by all (a dense run), others by some, one pixel empty.
                let indices: Vec<u16> =
                    if p == 3 { vec![] } else { std::iter::once(0).chain((1..40u16).filter(|i| (usize::from(*i) * 7 + p) % 5 < 2)).collect() };
                let values = indices.iter().flat_map(|&i| [f32::from(i) - 3.5 * p as f32, 0.25, -(p as f32)]).collect();
                Sparse { indices, values }
            })
            .collect()
    }

    /// The most value c of a coefficient may be off: none for f32; half an f16 ulp of the
    /// pixel's scale; for q9, half a unit of the coefficient's largest channel (relative to
    /// its scale) when 255 units hold it.
    fn tolerance(precision: Precision, pixel: &Sparse, j: usize, c: usize) -> f32 {
        let scales = pixel_scales(precision, &pixel.values);
        match precision {
            Precision::F32 => 0.0,
            Precision::F16 => scales[0] * 4.9e-4,
            Precision::Q9 => {
                let largest = (0..3).map(|c| (pixel.values[3 * j + c] / scales[c]).abs()).fold(0f32, f32::max);
                0.5001 * scales[c] * (largest / 127.5).max(2f32.powi(-38))
            }
        }
    }

    #[test]
    fn a_tile_laid_out_by_coefficient_decodes_to_its_pixels_in_every_precision() {
        for n in [1, 2, 7, 64, 100] {
            // Up to 3 pixels, index 0's run is dense; past them pixel 3 keeps nothing.
            let want = pixels(n);
            for precision in Precision::ALL {
                let coding = Coding::current(precision);
                let bytes = encode(&want, precision).unwrap();
                assert_eq!(bytes.len() % 2, 0);
                let tile = Tile::parse(&bytes, want.len(), coding, 16384).unwrap();
                assert_eq!(tile.run(0).unwrap().holders == Holders::All, !want.iter().any(|p| p.indices.is_empty()), "{n}");
                let got = tile.decode().unwrap();
                for (p, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(a.indices, b.indices);
                    for (j, &i) in b.indices.iter().enumerate() {
                        for c in 0..3 {
                            let (x, y) = (a.values[3 * j + c], b.values[3 * j + c]);
                            assert!((x - y).abs() <= tolerance(precision, b, j, c), "{precision} pixel {p} index {i}: {x} for {y}");
                        }
                    }
                }
                // The energies are the stored values'.
                let energy: f64 = got.iter().filter(|p| p.indices.first() == Some(&0)).flat_map(|p| p.values[..3].iter()).map(|&v| f64::from(v).powi(2)).sum();
                assert!((tile.energy(0) / energy - 1.0).abs() < 1e-6, "{precision}");
                assert_eq!(tile.find(0), Some(0));
                assert_eq!(tile.find(40), None);
            }
        }
    }

    #[test]
    fn a_q9_exponent_is_the_first_that_fits_as_counting_up_from_zero_finds_it() {
        // The search from the exponent of the largest against the count from 0 that it
        // replaced, at and around each threshold, for normal, subnormal and zero values.
        let counted = |largest: f32| {
            let mut e = 0u32;
            while e < 31 && largest * f32::from_bits((127 + 8 + e) << 23) < 255.5 {
                e += 1;
            }
            e
        };
        let mut values = vec![0.0, f32::from_bits(1), 1.0, 0.999, 0.5, 1e-30];
        for e in 0..45 {
            let threshold = 255.5 * 2f32.powi(-8 - e);
            for x in [threshold, threshold.next_up(), threshold.next_down(), 2f32.powi(-e), 1.5 * 2f32.powi(-e)] {
                values.push(x);
            }
        }
        for largest in values.into_iter().filter(|x| *x <= 1.0) {
            let (word, _) = q9([largest, -0.5 * largest, 0.0]);
            assert_eq!(word >> 27, counted(largest), "{largest:e}");
        }
    }

    #[test]
    fn a_q9_word_holds_each_channel_to_a_unit_of_its_largest_from_1_down_to_2_to_the_minus_38() {
        for u in [[1.0, -1.0, 0.0], [0.999, 0.5, -0.25], [-3e-5, 1e-7, 2e-5], [2f32.powi(-37), 0.0, -(2f32.powi(-38))], [1e-30, 0.0, 0.0], [0.0; 3]] {
            let (word, stored) = q9(u);
            let mut widened = Vec::new();
            widen(&word.to_le_bytes(), Precision::Q9, 1, &mut widened);
            assert_eq!(widened, stored, "{u:?}");
            let largest = u.iter().fold(0f32, |m, v| m.max(v.abs()));
            for c in 0..3 {
                // Under half a unit: the largest channel needs at most 255 units, the unit
                // is at least 2^−38.
                let unit = (largest / 127.5).max(2f32.powi(-38));
                assert!((stored[c] - u[c]).abs() <= 0.5 * unit, "{u:?} → {stored:?}");
                assert!(stored[c].is_finite());
            }
        }
    }

    /// The layout pixel by pixel, as tiles were written before [`lay_out`] went sixteen
    /// pixels at a time: the files of both must be the same bytes.
    #[allow(clippy::too_many_arguments)]
    fn lay_out_pixel_by_pixel(
        pixels: &[Sparse],
        held: &[u16],
        counts: &[u32],
        starts: &[usize],
        scales: &[[f32; 3]],
        coding: Coding,
        runs: &mut [u8],
        energies: &mut [f64],
    ) {
        let n = pixels.len();
        let mut filled = vec![0usize; held.len()];
        for (p, px) in pixels.iter().enumerate() {
            for (j, &i) in px.indices.iter().enumerate() {
                let k = held.binary_search(&i).unwrap();
                let count = counts[usize::from(i)] as usize;
                let e = filled[k];
                filled[k] += 1;
                let holder_bytes = coding.holder_bytes(count, n);
                if holder_bytes == 2 * count {
                    runs[starts[k] + 2 * e..][..2].copy_from_slice(&(p as u16).to_le_bytes());
                } else if holder_bytes > 0 {
                    runs[starts[k] + 2 * (p / 16) + (p % 16) / 8] |= 1 << (p % 8);
                }
                let at = starts[k] + holder_bytes;
                let (v, scale) = (&px.values[3 * j..3 * j + 3], scales[p]);
                let stored: [f32; 3] = match coding.precision {
                    Precision::F16 => std::array::from_fn(|c| {
                        let h = half::f16::from_f32(v[c] / scale[c]);
                        runs[at + 2 * (3 * e + c)..][..2].copy_from_slice(&h.to_le_bytes());
                        h.to_f32() * scale[c]
                    }),
                    Precision::F32 => std::array::from_fn(|c| {
                        runs[at + 4 * (3 * e + c)..][..4].copy_from_slice(&v[c].to_le_bytes());
                        v[c]
                    }),
                    Precision::Q9 => {
                        let (word, stored) = q9(std::array::from_fn(|c| v[c] / scale[c]));
                        runs[at + 4 * e..][..4].copy_from_slice(&word.to_le_bytes());
                        std::array::from_fn(|c| stored[c] * scale[c])
                    }
                };
                energies[k] += stored.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>();
            }
        }
    }

    proptest::proptest! {
        #[test]
        fn the_layout_sixteen_pixels_at_a_time_writes_the_bytes_of_the_layout_pixel_by_pixel(
            tile in proptest::collection::vec(proptest::collection::btree_map(0u16..300, (-1e3f32..1e3, -1.0f32..1.0, -1e-3f32..1e-3), 0..60), 1..90),
        ) {
            let pixels: Vec<Sparse> = tile
                .iter()
                .map(|held| Sparse { indices: held.keys().copied().collect(), values: held.values().flat_map(|&(a, b, c)| [a, b, c]).collect() })
                .collect();
            for precision in Precision::ALL {
                let coding = Coding::current(precision);
                let mut counts = vec![0u32; 1 << 16];
                pixels.iter().flat_map(|p| &p.indices).for_each(|&i| counts[usize::from(i)] += 1);
                let held: Vec<u16> = (0..=u16::MAX).filter(|&i| counts[usize::from(i)] > 0).collect();
                let scales: Vec<[f32; 3]> = pixels.iter().map(|p| pixel_scales(precision, &p.values)).collect();
                let mut starts = vec![0];
                for &i in &held {
                    starts.push(starts.last().unwrap() + coding.run_bytes(counts[usize::from(i)] as usize, pixels.len()));
                }
                let total = starts.pop().unwrap();
                let (mut runs, mut energies) = (vec![0u8; total], vec![0f64; held.len()]);
                let (mut want, mut want_energies) = (vec![0u8; total], vec![0f64; held.len()]);
                lay_out_pixel_by_pixel(&pixels, &held, &counts, &starts, &scales, coding, &mut want, &mut want_energies);
                let bits = |e: &[f64]| e.iter().map(|e| e.to_bits()).collect::<Vec<_>>();
                // What this CPU runs (AVX and F16C, where it has them), and the portable path.
                let at = Layout { pixels: &pixels, held: &held, counts: &counts, starts: &starts, coding };
                lay_out(&at, &scales, &mut runs, &mut energies);
                proptest::prop_assert!(runs == want, "{}", precision);
                proptest::prop_assert_eq!(bits(&energies), bits(&want_energies));
                let (mut runs, mut energies) = (vec![0u8; total], vec![0f64; held.len()]);
                lay_out_portable(&at, &scales, &mut runs, &mut energies);
                proptest::prop_assert!(runs == want, "{} (portable)", precision);
                proptest::prop_assert_eq!(bits(&energies), bits(&want_energies));
            }
        }
    }

    #[test]
    fn holders_are_a_bitmap_where_it_is_smaller_than_a_list_and_read_back_alike() {
        // 100 pixels: a bitmap is 14 bytes, so a run of 7 or fewer is a list, of 8 to 99
        // a bitmap, of all 100 neither.
        let indices = |p: usize| -> Vec<u16> { [(0, 100), (1, 7), (2, 8), (3, 99)].iter().filter(|&&(_, n)| p < n).map(|&(i, _)| i).collect() };
        let px: Vec<Sparse> = (0..100)
            .map(|p| {
                let i = indices(p);
                let values = i.iter().flat_map(|&i| [1.0 + p as f32, -(f32::from(i)), 0.5]).collect();
                Sparse { indices: i, values }
            })
            .collect();
        let bytes = encode(&px, Precision::F32).unwrap();
        let tile = Tile::parse(&bytes, 100, Coding::current(Precision::F32), 16384).unwrap();
        let kinds: Vec<&str> = (0..4)
            .map(|k| match tile.run(k).unwrap().holders {
                Holders::All => "all",
                Holders::List(_) => "list",
                Holders::Bitmap(_) => "bitmap",
            })
            .collect();
        assert_eq!(kinds, ["all", "list", "bitmap", "bitmap"]);
        assert_eq!(tile.decode().unwrap(), px);
        // Version 4 read the same bytes' runs as lists: a version-4 coding of this tile
        // does not fit its directory.
        assert!(Tile::parse(&bytes, 100, Coding::of(4, Precision::F32), 16384).is_err());
    }

    #[test]
    fn a_scaled_pixel_is_as_precise_relative_to_itself_beside_one_1e20_times_brighter() {
        let px = vec![
            Sparse { indices: vec![0, 5], values: vec![1e20, 5e19, 2e19, -3e19, 1e19, 0.0] },
            Sparse { indices: vec![0, 5], values: vec![1.0, 0.5, 0.2, -0.3, 0.1, 0.0] },
        ];
        for precision in [Precision::F16, Precision::Q9] {
            let bytes = encode(&px, precision).unwrap();
            let got = Tile::parse(&bytes, 2, Coding::current(precision), 16384).unwrap().decode().unwrap();
            let (a, b) = (&got[0].values, &got[1].values);
            for c in 0..6 {
                assert!((a[c] / 1e20 - b[c]).abs() <= 1e-6 * b[c].abs().max(1.0), "{precision}: {a:?} against {b:?}");
                assert!((b[c] - px[1].values[c]).abs() <= 0.5 / 127.0, "{precision}: {b:?}");
                assert_eq!(b[c] == 0.0, px[1].values[c] == 0.0);
            }
        }
    }

    #[test]
    fn a_damaged_directory_or_pixel_list_is_refused() {
        let px = pixels(9);
        let bytes = encode(&px, Precision::F16).unwrap();
        let f16 = Coding::current(Precision::F16);
        assert!(Tile::parse(&bytes[..bytes.len() - 2], 9, f16, 16384).is_err());
        assert!(Tile::parse(&bytes, 9, f16, 20).is_err(), "an index outside the field");
        assert!(Tile::parse(&bytes, 8, f16, 16384).is_err(), "the wrong pixel count");
        let mut swapped = bytes.clone();
        swapped.swap(8, 10);
        swapped.swap(9, 11);
        let e = Tile::parse(&swapped, 9, f16, 16384).unwrap_err().to_string();
        assert!(e.contains("directory: checksum mismatch"), "indices out of order: {e}");
        let mut nan = bytes.clone();
        let last = nan.len() - 2;
        nan[last..].copy_from_slice(&half::f16::NAN.to_le_bytes());
        let tile = Tile::parse(&nan, 9, f16, 16384).unwrap();
        assert!(!tile.run_intact(tile.len() - 1) && tile.run_intact(0));
        let e = tile.decode().unwrap_err().to_string();
        assert!(e.contains("checksum mismatch"), "{e}");
        let unsorted = [Sparse { indices: vec![5, 2], values: vec![0.0; 6] }];
        assert!(matches!(encode(&unsorted, Precision::F32), Err(LayoutError::Pixels(_))));
    }
}
