//! A field tile laid out by coefficient (field format version 4): for each coefficient
//! index that any pixel of the tile keeps, the pixels that keep it and their values,
//! contiguous. Relighting under a cut lighting (Ng, Ramamoorthi and Hanrahan 2003) reads
//! only the runs of the lighting's kept coefficients, and a mapped file pages in only
//! those; a pixel-major tile would have to be read whole.
//!
//! ```text
//! u32 m                     coefficient indices held in the tile
//! u32                       CRC-32 of the directory and the scales (what follows, up to
//!                           the runs)
//! m × u16                   the indices, ascending
//! m × u32                   how many of the tile's pixels hold each (1 to the tile's pixels)
//! m × u32                   where each run starts, in bytes after the scales
//! m × f64                   each run's energy: Σ over its pixels of Σ_c value² (f64:
//!                           the squares of f32 values overflow f32)
//! m × u32                   each run's CRC-32
//! pixels × f32              (f16 only) each pixel's scale ([`super::file::f16_scaled`]);
//!                           1 for a pixel that keeps nothing
//! m runs, in index order    the holders (count × u16: pixel within the tile, ascending),
//!                           left out when every pixel of the tile holds it; then
//!                           count × 3 values (f16 or f32, RGB)
//! ```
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
    precision: Precision,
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

/// One coefficient's run in a tile.
#[derive(Debug, Clone, Copy)]
pub struct Run<'a> {
    pub index: u16,
    /// The pixels (within the tile) that hold it, as u16 bytes; `None` when all do.
    pub holders: Option<&'a [u8]>,
    /// 3 per holder, as the precision stores them.
    pub values: &'a [u8],
}

impl<'a> Tile<'a> {
    /// Parses a tile of `pixels` pixels whose indices are below `cells`. Checks the
    /// directory (sizes, order, and that the runs fill the tile exactly), not the
    /// holders' or values' content, so that opening a large field reads only its
    /// directories; [`Tile::decode`] checks the rest.
    pub fn parse(bytes: &'a [u8], pixels: usize, precision: Precision, cells: usize) -> Result<Tile<'a>, LayoutError> {
        let tile = Tile::view(bytes, pixels, precision)?;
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
            end += tile.run_bytes(count);
        }
        if end != tile.runs.len() {
            return Err(LayoutError::Size(format!("{} bytes of runs where the directory has {end}", tile.runs.len())));
        }
        Ok(tile)
    }

    /// The tile's arrays, without checking the directory's content: for a tile that
    /// [`Tile::parse`] has checked before. [`Tile::run`] still never reads past the bytes.
    pub fn view(bytes: &'a [u8], pixels: usize, precision: Precision) -> Result<Tile<'a>, LayoutError> {
        let size = |what: &str| LayoutError::Size(what.to_string());
        if bytes.len() < 8 {
            return Err(size("ends before its directory"));
        }
        let m = u32_at(bytes, 0) as usize;
        let scales_len = if precision == Precision::F16 { 4 * pixels } else { 0 };
        let head = m
            .checked_mul(DIRECTORY_ENTRY)
            .and_then(|d| d.checked_add(8 + scales_len))
            .filter(|&h| h <= bytes.len())
            .ok_or_else(|| size("ends inside its directory"))?;
        let (indices, rest) = bytes[8..head].split_at(2 * m);
        let (counts, rest) = rest.split_at(4 * m);
        let (starts, rest) = rest.split_at(4 * m);
        let (energies, rest) = rest.split_at(8 * m);
        let (crcs, scales) = rest.split_at(4 * m);
        let head_crc = (u32_at(bytes, 1), &bytes[8..head]);
        Ok(Tile { pixels, precision, indices, counts, starts, energies, crcs, scales, head: head_crc, runs: &bytes[head..] })
    }

    fn run_bytes(&self, count: usize) -> usize {
        let holders = if count < self.pixels { 2 * count } else { 0 };
        holders + 3 * count * self.value_bytes()
    }

    pub fn value_bytes(&self) -> usize {
        match self.precision {
            Precision::F16 => 2,
            Precision::F32 => 4,
        }
    }

    pub fn precision(&self) -> Precision {
        self.precision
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
        let (holders, values) = if count < self.pixels { bytes.split_at(2 * count) } else { (&bytes[..0], bytes) };
        Some(Run { index: self.index(k), holders: (count < self.pixels).then_some(holders), values })
    }

    /// Pixel p's scale (1 in an f32 tile).
    pub fn scale(&self, p: usize) -> f32 {
        if self.scales.is_empty() {
            1.0
        } else {
            f32::from_le_bytes(self.scales[4 * p..4 * p + 4].try_into().unwrap_or_default())
        }
    }

    /// The tile's pixels, each its indices ascending and values RGB (scales applied),
    /// with every holder, scale and value checked.
    pub fn decode(&self) -> Result<Vec<Sparse>, LayoutError> {
        let bad = |what: String| LayoutError::Directory(what);
        let mut out = vec![Sparse::default(); self.pixels];
        for p in 0..self.pixels {
            let s = self.scale(p);
            if !(s.is_finite() && s > 0.0) {
                return Err(bad(format!("pixel {p}'s scale is {s}")));
            }
        }
        for k in 0..self.len() {
            let run = self.run(k).ok_or_else(|| bad(format!("run {k} outside the tile")))?;
            if !self.run_intact(k) {
                return Err(LayoutError::Checksum(format!("index {}'s run", run.index)));
            }
            let count = run.values.len() / (3 * self.value_bytes());
            let mut last = None;
            for j in 0..count {
                let p = match run.holders {
                    Some(h) => usize::from(u16_at(h, j)),
                    None => j,
                };
                if p >= self.pixels || last.is_some_and(|l| l >= p) {
                    return Err(bad(format!("index {}: holder {p} after {last:?} in a tile of {} pixels", run.index, self.pixels)));
                }
                last = Some(p);
                let s = self.scale(p);
                let pixel = &mut out[p];
                pixel.indices.push(run.index);
                for c in 0..3 {
                    let e = 3 * j + c;
                    let v = match self.precision {
                        Precision::F16 => half::f16::from_bits(u16_at(run.values, e)).to_f32() * s,
                        Precision::F32 => f32::from_le_bytes(run.values[4 * e..4 * e + 4].try_into().unwrap_or_default()),
                    };
                    if !v.is_finite() {
                        return Err(bad(format!("index {}: a value of {v}", run.index)));
                    }
                    pixel.values.push(v);
                }
            }
        }
        Ok(out)
    }
}

/// A tile's bytes, laid out by coefficient, from its pixels (each's indices strictly
/// ascending, values finite). Deterministic: the same pixels give the same bytes.
pub fn encode(pixels: &[Sparse], precision: Precision) -> Result<Vec<u8>, LayoutError> {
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
    let value_bytes = if precision == Precision::F16 { 2 } else { 4 };
    let run_bytes = |count: usize| if count < n { 2 * count } else { 0 } + 3 * count * value_bytes;
    // Each held index's run: its position among the runs, and cursors while filling.
    let mut starts = Vec::with_capacity(m);
    let mut run_of = vec![0u32; 1 << 16];
    let mut total = 0usize;
    for (k, &i) in held.iter().enumerate() {
        starts.push(total);
        run_of[usize::from(i)] = k as u32;
        total += run_bytes(counts[usize::from(i)] as usize);
    }
    let scales: Vec<f32> = pixels.iter().map(|p| f16_scaled(&p.values).0).collect();
    let mut runs = vec![0u8; total];
    let mut filled = vec![0usize; m];
    let mut energies = vec![0f64; m];
    for (p, px) in pixels.iter().enumerate() {
        for (j, &i) in px.indices.iter().enumerate() {
            let k = run_of[usize::from(i)] as usize;
            let count = counts[usize::from(i)] as usize;
            let e = filled[k];
            filled[k] += 1;
            let mut at = starts[k];
            if count < n {
                runs[at + 2 * e..at + 2 * e + 2].copy_from_slice(&(p as u16).to_le_bytes());
                at += 2 * count;
            }
            for c in 0..3 {
                let v = px.values[3 * j + c];
                energies[k] += f64::from(v) * f64::from(v);
                let o = at + (3 * e + c) * value_bytes;
                match precision {
                    Precision::F16 => runs[o..o + 2].copy_from_slice(&half::f16::from_f32(v / scales[p]).to_le_bytes()),
                    Precision::F32 => runs[o..o + 4].copy_from_slice(&v.to_le_bytes()),
                }
            }
        }
    }
    let mut bytes = Vec::with_capacity(8 + DIRECTORY_ENTRY * m + 4 * n + total);
    bytes.extend_from_slice(&(m as u32).to_le_bytes());
    bytes.extend_from_slice(&[0u8; 4]);
    held.iter().for_each(|i| bytes.extend_from_slice(&i.to_le_bytes()));
    held.iter().for_each(|&i| bytes.extend_from_slice(&counts[usize::from(i)].to_le_bytes()));
    starts.iter().for_each(|&s| bytes.extend_from_slice(&(s as u32).to_le_bytes()));
    energies.iter().for_each(|e| bytes.extend_from_slice(&e.to_le_bytes()));
    for (k, &start) in starts.iter().enumerate() {
        let end = starts.get(k + 1).copied().unwrap_or(total);
        bytes.extend_from_slice(&crc32fast::hash(&runs[start..end]).to_le_bytes());
    }
    if precision == Precision::F16 {
        scales.iter().for_each(|s| bytes.extend_from_slice(&s.to_le_bytes()));
    }
    let crc = crc32fast::hash(&bytes[8..]);
    bytes[4..8].copy_from_slice(&crc.to_le_bytes());
    bytes.extend_from_slice(&runs);
    Ok(bytes)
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

    #[test]
    fn a_tile_laid_out_by_coefficient_decodes_to_its_pixels() {
        for n in [1, 2, 7, 64] {
            // Up to 3 pixels, index 0's run is dense; past them pixel 3 keeps nothing.
            let want = pixels(n);
            for precision in [Precision::F32, Precision::F16] {
                let bytes = encode(&want, precision).unwrap();
                assert_eq!(bytes.len() % 2, 0);
                let tile = Tile::parse(&bytes, want.len(), precision, 16384).unwrap();
                assert_eq!(tile.run(0).unwrap().holders.is_none(), !want.iter().any(|p| p.indices.is_empty()), "{n}");
                let got = tile.decode().unwrap();
                for (a, b) in got.iter().zip(&want) {
                    assert_eq!(a.indices, b.indices);
                    let scale = f16_scaled(&b.values).0;
                    let tolerance = if precision == Precision::F32 { 0.0 } else { scale * 4.9e-4 };
                    assert!(a.values.iter().zip(&b.values).all(|(x, y)| (x - y).abs() <= tolerance), "{a:?} vs {b:?}");
                }
                let energy: f64 = want.iter().filter(|p| p.indices.first() == Some(&0)).flat_map(|p| p.values[..3].iter()).map(|&v| f64::from(v).powi(2)).sum();
                assert!((tile.energy(0) / energy - 1.0).abs() < 1e-12);
                assert_eq!(tile.find(0), Some(0));
                assert_eq!(tile.find(40), None);
            }
        }
    }

    #[test]
    fn a_damaged_directory_or_pixel_list_is_refused() {
        let px = pixels(9);
        let bytes = encode(&px, Precision::F16).unwrap();
        assert!(Tile::parse(&bytes[..bytes.len() - 2], 9, Precision::F16, 16384).is_err());
        assert!(Tile::parse(&bytes, 9, Precision::F16, 20).is_err(), "an index outside the field");
        assert!(Tile::parse(&bytes, 8, Precision::F16, 16384).is_err(), "the wrong pixel count");
        let mut swapped = bytes.clone();
        swapped.swap(8, 10);
        swapped.swap(9, 11);
        let e = Tile::parse(&swapped, 9, Precision::F16, 16384).unwrap_err().to_string();
        assert!(e.contains("directory: checksum mismatch"), "indices out of order: {e}");
        let mut nan = bytes.clone();
        let last = nan.len() - 2;
        nan[last..].copy_from_slice(&half::f16::NAN.to_le_bytes());
        let tile = Tile::parse(&nan, 9, Precision::F16, 16384).unwrap();
        assert!(!tile.run_intact(tile.len() - 1) && tile.run_intact(0));
        let e = tile.decode().unwrap_err().to_string();
        assert!(e.contains("checksum mismatch"), "{e}");
        let unsorted = [Sparse { indices: vec![5, 2], values: vec![0.0; 6] }];
        assert!(matches!(encode(&unsorted, Precision::F32), Err(LayoutError::Pixels(_))));
    }
}
