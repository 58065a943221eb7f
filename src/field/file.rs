//! The field file: a compressed reflectance field on disk.
//!
//! ```text
//! "RRFIELD\0"            magic, 8 bytes
//! u32                    format version (5, or 6 for a field with specular lobes;
//!                        1 to 4 are still read)
//! u32 n, n bytes         header: JSON (image size, grid, basis, method, rule, value,
//!                        precision, direction-set hash, source dataset, pixels per tile)
//! u32 t                  number of tiles
//! t × (u64, u64, [u8;8]) each tile's offset and length in bytes, and the first 8 bytes
//!                        of its SHA-256
//! [u8; 32]               SHA-256 of everything above
//! tiles                  each starting at a multiple of 8 bytes, laid out by
//!                        coefficient (versions 4 on, [`super::by_coefficient`]): per
//!                        index held, the pixels that hold it and their values, contiguous;
//!                        in version 6, after the tile's lobes ([`super::lobes`])
//! ```
//! Versions 2 and 3 (still read) laid tiles out by pixel: per pixel of the tile, in image
//! order, u16 count, count × u16 index, then for f16 (if count > 0) an f32 scale, then
//! count × 3 values (f16 or f32, RGB).
//! An index below the grid's cell count is a wavelet coefficient; in a field with
//! lattices (`--method auto`, version 3 on) the indices after them are MBA
//! control-lattice controls, level after level as the header's `lattice` lays them out,
//! and a pixel holds one or the other.
//! An f16 value is stored divided by its pixel's scale, the pixel's largest |value|, and
//! read back multiplied by it: f16's own range (6e-8 to 65504) would otherwise flush a
//! dim pixel's coefficients to zero or refuse a bright one, and a field must scale with
//! its samples from 1e-20 to 1e20. Version 1 had no scale (read as 1).
//! All integers little-endian. A tile can be read alone (seek to its offset) and is
//! checked against its hash; the header and table against theirs. A truncated, corrupted
//! or foreign file is refused with an error saying which, never read as data.

use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{by_coefficient, Field, Sparse};
use crate::recon::mba::Lattices;

pub(crate) const MAGIC: &[u8; 8] = b"RRFIELD\0";
/// The newest version this build writes: a field with lobes; one without is version 5
/// ([`version_for`]).
pub const VERSION: u32 = super::lobes::SINCE;
/// The versions this build reads: 1 (f16 without a scale), 2, 3 (lattices), 4 (by
/// coefficient), 5 (quantised values, bitmaps of holders) and 6 (specular lobes).
const READS: std::ops::RangeInclusive<u32> = 1..=VERSION;

/// The version a field of this header is written in: 6 with lobes, else 5, so that a
/// field without them reads in a build that knows no lobes.
pub fn version_for(header: &Header) -> u32 {
    if header.lobes.is_some() {
        super::lobes::SINCE
    } else {
        5
    }
}
/// Tiles start at multiples of this, so that their 2-byte arrays are aligned in a map.
const TILE_ALIGN: u64 = 8;
const TABLE_ENTRY: usize = 24;
/// The most pixels a field may have (a 400-megapixel image), and per tile.
const MAX_PIXELS: usize = 400 << 20;
const MAX_TILE_PIXELS: usize = 1 << 20;

/// Value precision in the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    F16,
    F32,
    /// Three 9-bit mantissas and a shared exponent in a u32, against each pixel's scale
    /// (version 5 on; [`super::by_coefficient`]).
    Q9,
}

impl std::str::FromStr for Precision {
    type Err = String;

    fn from_str(s: &str) -> Result<Precision, String> {
        match s {
            "f16" => Ok(Precision::F16),
            "f32" => Ok(Precision::F32),
            "q9" => Ok(Precision::Q9),
            _ => Err(format!("`{s}`: the precisions are f32, f16 and q9")),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F16 => "f16",
            Precision::F32 => "f32",
            Precision::Q9 => "q9",
        })
    }
}

impl Precision {
    /// Every precision, in the order reports list them.
    pub const ALL: [Precision; 3] = [Precision::F32, Precision::F16, Precision::Q9];

    /// Bytes of a value in a version-2 or -3 tile (which held only f16 and f32).
    fn bytes(self) -> usize {
        match self {
            Precision::F16 => 2,
            Precision::F32 | Precision::Q9 => 4,
        }
    }

    /// Whether values are stored against each pixel's scale.
    pub fn is_scaled(self) -> bool {
        self != Precision::F32
    }
}

/// A pixel's values as f16 stores them: the scale they are stored against, its largest
/// |value| (1 for a pixel of zeros), and each value divided by it, so that every stored
/// value is in [−1, 1] and scaling the pixel by any factor scales only the scale. The
/// file and the in-memory [`Field`] both store them so.
pub fn f16_scaled(values: &[f32]) -> (f32, impl Iterator<Item = half::f16> + '_) {
    let largest = values.iter().fold(0f32, |m, v| m.max(v.abs()));
    let scale = if largest > 0.0 { largest } else { 1.0 };
    (scale, values.iter().map(move |&v| half::f16::from_f32(v / scale)))
}

/// What a field file says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    pub width: usize,
    pub height: usize,
    pub grid_cols: usize,
    pub grid_rows: usize,
    /// `haar`, `legall53` or `cdf97`.
    pub basis: String,
    /// The reconstruction method (`mba`, …).
    pub method: String,
    /// `coeffs` or `threshold`.
    pub rule: String,
    /// K, or T as a fraction.
    pub value: f64,
    pub precision: Precision,
    /// The direction set's hash, as in the dataset's manifest.
    pub directions: String,
    /// The dataset it was made from.
    pub source: String,
    pub tile_pixels: usize,
    /// Set in a partial field: the part of a sharded run it holds (`process --shard`).
    /// A whole field has none, and its header then reads as it always has.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<Part>,
    /// Set in a field of `--method auto`: the MBA control lattices that its pixels which
    /// stop short of the full depth keep instead of wavelet coefficients. Their controls
    /// are indexed after the grid's cells, level after level (version 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lattice: Option<Lattices>,
    /// Set in a field of the noise-aware rule (`--denoise S`): S.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub denoise: Option<f64>,
    /// Set in a field with specular lobes (`process --lobes`, version 6): the camera's
    /// direction they are seen from and the rule that detected them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lobes: Option<crate::recon::lobe::Model>,
}

/// The tiles a partial field holds: part `index` of `count` (1-based), tiles
/// `first_tile..first_tile + tiles` of the whole field's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Part {
    pub index: usize,
    pub count: usize,
    pub first_tile: usize,
    pub tiles: usize,
}

impl Header {
    /// How many coefficient indices there are: the grid's cells, then the lattices'
    /// controls.
    pub fn indices(&self) -> usize {
        self.grid_cols * self.grid_rows + self.lattice.map_or(0, |l| l.total())
    }

    /// Tiles of the whole field.
    pub fn all_tiles(&self) -> usize {
        (self.width * self.height).div_ceil(self.tile_pixels.max(1))
    }

    /// The tiles this file holds (absolute numbers).
    pub fn tiles_held(&self) -> std::ops::Range<usize> {
        match self.part {
            Some(p) => p.first_tile..p.first_tile + p.tiles,
            None => 0..self.all_tiles(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FieldError {
    /// The file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    /// Not a field file (wrong magic) or a version this build does not read.
    #[error("{}: not a reflectrig field file ({what})", path.display())]
    Foreign { path: PathBuf, what: String },
    /// The file ends early, or a length or offset points outside it.
    #[error("{}: truncated ({what}); write it again with `reflectrig process`", path.display())]
    Truncated { path: PathBuf, what: String },
    /// A checksum does not match: the bytes changed since they were written.
    #[error("{}: corrupted ({what}: checksum mismatch); write it again with `reflectrig process`", path.display())]
    Corrupted { path: PathBuf, what: String },
    /// The path is a folder, a device or a pipe.
    #[error("{}: not a regular file; give the path of a field file written by `reflectrig process`", path.display())]
    NotAFile { path: PathBuf },
    /// The content contradicts the header (an index outside the grid, a wrong count).
    #[error("{}: invalid ({what})", path.display())]
    Invalid { path: PathBuf, what: String },
    /// A partial field (one shard of `process --shard`) where a whole one is needed.
    #[error("{}: part {index} of {count} of a sharded run, not a whole field; join the parts with `reflectrig field merge PART… --out FIELD`", path.display())]
    Partial { path: PathBuf, index: usize, count: usize },
}

fn sha8(bytes: &[u8]) -> [u8; 8] {
    let h = Sha256::digest(bytes);
    let mut out = [0u8; 8];
    out.copy_from_slice(&h[..8]);
    out
}

/// Writes a field file tile by tile: tiles are appended as they come, the table is filled
/// in at the end, and the file appears under its name only when complete.
pub struct Writer {
    path: PathBuf,
    temp: tempfile::NamedTempFile,
    /// The temporary, for a signal that ends the program to remove.
    _unfinished: crate::dataset::unfinished::Unfinished,
    /// Held on the temporary while it is written: one without it was left by a writer
    /// that a SIGKILL (or a crash) ended, and the next writer of the field removes it.
    _writing: nix::fcntl::Flock<File>,
    out: BufWriter<File>,
    header: Header,
    table_at: u64,
    tiles: Vec<(u64, u64, [u8; 8])>,
    position: u64,
    expected_tiles: usize,
    /// Bytes appended since the file was last synced.
    unsynced: u64,
}

/// Appended bytes the writer lets the kernel hold before it syncs them: the page cache
/// would otherwise keep a whole field (Linux writes back after 10 % of memory or minutes),
/// and the sync in [`Writer::finish`] would then wait for all of it while nothing else
/// runs. Synced on the way, the writing overlaps the processing.
const SYNC_EVERY: u64 = 16 << 20;

impl Writer {
    pub fn create(path: &Path, header: Header) -> Result<Writer, FieldError> {
        let io = |source| FieldError::Io { path: path.to_path_buf(), source };
        if !(1..=by_coefficient::MAX_TILE_PIXELS).contains(&header.tile_pixels) {
            return Err(FieldError::Invalid {
                path: path.to_path_buf(),
                what: format!("{} pixels per tile, at most {}", header.tile_pixels, by_coefficient::MAX_TILE_PIXELS),
            });
        }
        let dir = crate::dataset::folder_of(path);
        crate::dataset::remove_abandoned_of(path, "the unfinished field of a writer that was killed");
        let temp = crate::dataset::output_temporary(dir, &crate::dataset::temporary_prefix(path), ".partial").map_err(io)?;
        let unfinished = crate::dataset::unfinished::Unfinished::register(temp.path());
        let writing = crate::dataset::held(temp.reopen().map_err(io)?).map_err(io)?;
        let mut out = BufWriter::new(temp.reopen().map_err(io)?);
        let json = serde_json::to_vec(&header).map_err(|e| io(std::io::Error::other(e)))?;
        let expected_tiles = header.tiles_held().len();
        out.write_all(MAGIC).map_err(io)?;
        out.write_all(&version_for(&header).to_le_bytes()).map_err(io)?;
        out.write_all(&(json.len() as u32).to_le_bytes()).map_err(io)?;
        out.write_all(&json).map_err(io)?;
        out.write_all(&(expected_tiles as u32).to_le_bytes()).map_err(io)?;
        let table_at = (8 + 4 + 4 + json.len() + 4) as u64;
        out.write_all(&vec![0u8; expected_tiles * TABLE_ENTRY + 32]).map_err(io)?;
        let position = table_at + (expected_tiles * TABLE_ENTRY + 32) as u64;
        Ok(Writer {
            path: path.to_path_buf(),
            temp,
            _unfinished: unfinished,
            _writing: writing,
            out,
            header,
            table_at,
            tiles: Vec::new(),
            position,
            expected_tiles,
            unsynced: 0,
        })
    }

    /// Appends the next tile: its pixels' kept coefficients, in image order.
    pub fn tile(&mut self, pixels: &[Sparse]) -> Result<(), FieldError> {
        let bytes = self.encoder().encode(pixels)?;
        self.append(bytes)
    }

    /// What encodes tiles for this file, on any thread.
    pub fn encoder(&self) -> Encoder {
        Encoder { path: self.path.clone(), precision: self.header.precision, lobes: self.header.lobes.is_some() }
    }
}

/// Makes a tile's bytes as a field file stores them (its precision; errors name its path).
#[derive(Debug, Clone)]
pub struct Encoder {
    path: PathBuf,
    precision: Precision,
    /// Whether the file holds lobes (version 6): each tile's bytes start with them.
    lobes: bool,
}

impl Encoder {
    /// A tile's bytes, laid out by coefficient. A value that is not finite is refused: no
    /// file holds one.
    pub fn encode(&self, pixels: &[Sparse]) -> Result<Vec<u8>, FieldError> {
        self.encode_with_lobes(pixels, &[])
    }

    /// [`Encoder::encode`] with each pixel's lobes (`lobes` empty, or one list per pixel).
    /// Lobes in a file without them are refused.
    pub fn encode_with_lobes(&self, pixels: &[Sparse], lobes: &[Vec<crate::recon::lobe::Lobe>]) -> Result<Vec<u8>, FieldError> {
        let invalid = |what: String| FieldError::Invalid { path: self.path.clone(), what };
        if !lobes.is_empty() && (!self.lobes || lobes.len() != pixels.len()) {
            return Err(invalid(format!(
                "lobes for {} of {} pixels in a field {} lobes",
                lobes.len(),
                pixels.len(),
                if self.lobes { "with" } else { "without" }
            )));
        }
        let coefficients = self.coefficients(pixels)?;
        if !self.lobes {
            return Ok(coefficients);
        }
        let mut bytes = super::lobes::encode(if lobes.is_empty() { &[] } else { lobes }).map_err(|e| invalid(e.to_string()))?;
        bytes.extend_from_slice(&coefficients);
        Ok(bytes)
    }

    fn coefficients(&self, pixels: &[Sparse]) -> Result<Vec<u8>, FieldError> {
        if let Some(v) = pixels.iter().flat_map(|p| p.values.iter()).find(|v| !v.is_finite()) {
            return Err(FieldError::Invalid { path: self.path.clone(), what: format!("a coefficient of {v}, which no field stores") });
        }
        by_coefficient::encode(pixels, self.precision).map_err(|e| FieldError::Invalid { path: self.path.clone(), what: e.to_string() })
    }
}

impl Writer {
    /// Appends the next tile's bytes, as an [`Encoder`] made them or a part holds them.
    pub fn append(&mut self, bytes: Vec<u8>) -> Result<(), FieldError> {
        let io = |source| FieldError::Io { path: self.path.clone(), source };
        let pad = (TILE_ALIGN - self.position % TILE_ALIGN) % TILE_ALIGN;
        self.out.write_all(&[0u8; TILE_ALIGN as usize][..pad as usize]).map_err(io)?;
        self.position += pad;
        self.out.write_all(&bytes).map_err(io)?;
        self.tiles.push((self.position, bytes.len() as u64, sha8(&bytes)));
        self.position += bytes.len() as u64;
        self.unsynced += pad + bytes.len() as u64;
        if self.unsynced >= SYNC_EVERY {
            self.out.flush().map_err(io)?;
            self.out.get_ref().sync_data().map_err(io)?;
            self.unsynced = 0;
        }
        Ok(())
    }

    /// Fills in the table and its checksum, syncs, and puts the file in place.
    pub fn finish(mut self) -> Result<(), FieldError> {
        let io = |source| FieldError::Io { path: self.path.clone(), source };
        if self.tiles.len() != self.expected_tiles {
            return Err(FieldError::Invalid { path: self.path.clone(), what: format!("{} tiles written of {}", self.tiles.len(), self.expected_tiles) });
        }
        self.out.flush().map_err(io)?;
        let mut file = self.out.into_inner().map_err(|e| io(e.into_error()))?;
        let mut table = Vec::with_capacity(self.tiles.len() * TABLE_ENTRY);
        for (offset, len, hash) in &self.tiles {
            table.extend_from_slice(&offset.to_le_bytes());
            table.extend_from_slice(&len.to_le_bytes());
            table.extend_from_slice(hash);
        }
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        let mut head = vec![0u8; self.table_at as usize];
        file.read_exact(&mut head).map_err(io)?;
        let mut h = Sha256::new();
        h.update(&head);
        h.update(&table);
        file.seek(SeekFrom::Start(self.table_at)).map_err(io)?;
        file.write_all(&table).map_err(io)?;
        file.write_all(&h.finalize()).map_err(io)?;
        file.sync_all().map_err(io)?;
        self.temp.persist(&self.path).map_err(|e| io(e.error))?;
        Ok(())
    }
}

/// An open field file: its header and tile table, checked.
pub struct Reader {
    path: PathBuf,
    file: File,
    /// The file's format version (one of [`READS`]).
    pub version: u32,
    pub header: Header,
    tiles: Vec<(u64, u64, [u8; 8])>,
}

impl Reader {
    pub fn open(path: &Path) -> Result<Reader, FieldError> {
        let io = |source| FieldError::Io { path: path.to_path_buf(), source };
        let truncated = |what: &str| FieldError::Truncated { path: path.to_path_buf(), what: what.to_string() };
        let meta = std::fs::metadata(path).map_err(io)?;
        if !meta.is_file() {
            return Err(FieldError::NotAFile { path: path.to_path_buf() });
        }
        let mut file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let mut read = |n: usize, what: &str| -> Result<Vec<u8>, FieldError> {
            let mut buf = vec![0u8; n];
            file.read_exact(&mut buf).map_err(|_| truncated(what))?;
            Ok(buf)
        };
        let magic = read(8, "magic")?;
        if magic != MAGIC {
            return Err(FieldError::Foreign { path: path.to_path_buf(), what: "no RRFIELD magic".into() });
        }
        let u32_of = |b: &[u8]| u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        let version = u32_of(&read(4, "version")?);
        if !READS.contains(&version) {
            return Err(FieldError::Foreign {
                path: path.to_path_buf(),
                what: format!("version {version}, this build reads versions {} to {}; a newer reflectrig wrote it", READS.start(), READS.end()),
            });
        }
        let n = u32_of(&read(4, "header length")?) as u64;
        if n > len {
            return Err(truncated("header"));
        }
        let json = read(n as usize, "header")?;
        let tiles_count = u32_of(&read(4, "tile count")?) as u64;
        if tiles_count * TABLE_ENTRY as u64 > len {
            return Err(truncated("tile table"));
        }
        let table = read(tiles_count as usize * TABLE_ENTRY, "tile table")?;
        let check = read(32, "table checksum")?;
        let table_end = 8 + 4 + 4 + n + 4 + tiles_count * TABLE_ENTRY as u64 + 32;
        let mut h = Sha256::new();
        h.update(MAGIC);
        h.update(version.to_le_bytes());
        h.update((n as u32).to_le_bytes());
        h.update(&json);
        h.update((tiles_count as u32).to_le_bytes());
        h.update(&table);
        if h.finalize().as_slice() != check.as_slice() {
            return Err(FieldError::Corrupted { path: path.to_path_buf(), what: "header and tile table".into() });
        }
        let header: Header = serde_json::from_slice(&json).map_err(|e| FieldError::Invalid { path: path.to_path_buf(), what: format!("header: {e}") })?;
        let tiles: Vec<(u64, u64, [u8; 8])> = table
            .chunks_exact(TABLE_ENTRY)
            .map(|e| {
                let mut hash = [0u8; 8];
                hash.copy_from_slice(&e[16..24]);
                (u64::from_le_bytes(e[0..8].try_into().unwrap_or_default()), u64::from_le_bytes(e[8..16].try_into().unwrap_or_default()), hash)
            })
            .collect();
        let invalid = |what: String| FieldError::Invalid { path: path.to_path_buf(), what };
        // Sizes first, with checked arithmetic: nothing is allocated for what the file
        // cannot hold.
        let pixels = header.width.checked_mul(header.height).filter(|&p| p <= MAX_PIXELS);
        let cells = header.grid_cols.checked_mul(header.grid_rows).filter(|&c| (1..=usize::from(u16::MAX) + 1).contains(&c));
        let (Some(pixels), Some(_)) = (pixels, cells) else {
            return Err(invalid(format!("{} × {} pixels on a {} × {} grid", header.width, header.height, header.grid_cols, header.grid_rows)));
        };
        if let Some(l) = header.lattice {
            if version < 3 || !l.is_valid() || header.indices() > usize::from(u16::MAX) + 1 {
                return Err(invalid(format!("lattices {l:?} in a version-{version} field of {} × {} cells", header.grid_cols, header.grid_rows)));
            }
        }
        if header.lobes.is_some() != (version >= super::lobes::SINCE) || header.lobes.is_some_and(|m| !m.is_valid()) {
            return Err(invalid(format!("a version-{version} field with lobes {:?}", header.lobes)));
        }
        if header.precision == Precision::Q9 && version < 5 {
            return Err(invalid(format!("{} values in a version-{version} field (q9 came with version 5)", header.precision)));
        }
        let most = if version >= 4 { by_coefficient::MAX_TILE_PIXELS } else { MAX_TILE_PIXELS };
        if !(1..=most).contains(&header.tile_pixels) {
            return Err(invalid(format!("{} pixels per tile", header.tile_pixels)));
        }
        let all = pixels.div_ceil(header.tile_pixels);
        if let Some(p) = header.part {
            if !(1..=p.count).contains(&p.index) || p.first_tile.checked_add(p.tiles).is_none_or(|end| end > all) {
                return Err(invalid(format!("part {} of {} holding tiles {}+{} of {all}", p.index, p.count, p.first_tile, p.tiles)));
            }
        }
        let expected = header.tiles_held().len();
        if tiles.len() != expected {
            return Err(invalid(format!("{} tiles for {expected}", tiles.len())));
        }
        let first = header.tiles_held().start;
        let mut end = table_end;
        for (t, (o, l, _)) in tiles.iter().enumerate() {
            let t = first + t;
            match o.checked_add(*l) {
                Some(e) if e <= len && *o >= table_end => end = end.max(e),
                _ => return Err(truncated(&format!("tile {t} at byte {o} of {l} bytes, the file has {len} bytes"))),
            }
            // A pixel-major tile takes at least each pixel's 2-byte count; one by
            // coefficient, its 4-byte directory length.
            let in_tile = header.tile_pixels.min(pixels - t * header.tile_pixels) as u64;
            if (version < 4 && *l < 2 * in_tile) || (version >= 4 && (*l < 4 || o % 2 != 0)) {
                return Err(invalid(format!("tile {t} of {l} bytes for {in_tile} pixels")));
            }
        }
        if end != len {
            return Err(invalid(format!("{} bytes after its last tile", len - end)));
        }
        Ok(Reader { path: path.to_path_buf(), file, version, header, tiles })
    }

    pub fn tiles(&self) -> usize {
        self.tiles.len()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The open file (to map it).
    pub fn file(&self) -> &File {
        &self.file
    }

    /// Each tile's offset and length in bytes, and the first 8 bytes of its SHA-256.
    pub fn table(&self) -> &[(u64, u64, [u8; 8])] {
        &self.tiles
    }

    /// The bytes of the `k`-th tile this file holds, checked against its hash.
    pub fn tile_bytes(&mut self, k: usize) -> Result<Vec<u8>, FieldError> {
        let (offset, len, hash) = self.tiles[k];
        let t = self.header.tiles_held().start + k;
        let mut bytes = vec![0u8; len as usize];
        self.file.seek(SeekFrom::Start(offset)).map_err(|source| FieldError::Io { path: self.path.clone(), source })?;
        self.file.read_exact(&mut bytes).map_err(|_| FieldError::Truncated { path: self.path.clone(), what: format!("tile {t}") })?;
        if sha8(&bytes) != hash {
            return Err(FieldError::Corrupted { path: self.path.clone(), what: format!("tile {t}") });
        }
        Ok(bytes)
    }

    /// The pixels of tile `t`, checked against the tile's hash and the grid.
    pub fn tile(&mut self, t: usize) -> Result<Vec<Sparse>, FieldError> {
        Ok(self.tile_with_lobes(t)?.0)
    }

    /// [`Reader::tile`] and the tile's lobes, as (pixel within the tile, lobe).
    #[allow(clippy::type_complexity)]
    pub fn tile_with_lobes(&mut self, t: usize) -> Result<(Vec<Sparse>, Vec<(usize, crate::recon::lobe::Lobe)>), FieldError> {
        if let Some(p) = self.header.part {
            return Err(FieldError::Partial { path: self.path.clone(), index: p.index, count: p.count });
        }
        let bytes = self.tile_bytes(t)?;
        let invalid = |what: String| FieldError::Invalid { path: self.path.clone(), what };
        let pixels = self.header.tile_pixels.min(self.header.width * self.header.height - t * self.header.tile_pixels);
        if self.version >= 4 {
            let layout = |e: by_coefficient::LayoutError| invalid(format!("tile {t}: {e}"));
            let (lobes, coefficients) = if self.version >= super::lobes::SINCE {
                let (block, rest) = super::lobes::split(&bytes).map_err(layout)?;
                (super::lobes::decode(block, pixels, self.header.lobes.map_or([0.0, 0.0, 1.0], |m| m.view)).map_err(layout)?, rest)
            } else {
                (Vec::new(), &bytes[..])
            };
            let decoded =
                by_coefficient::Tile::parse(coefficients, pixels, by_coefficient::Coding::of(self.version, self.header.precision), self.header.indices())
                    .and_then(|tile| tile.decode())
                    .map_err(layout)?;
            return Ok((decoded, lobes));
        }
        let size = self.header.precision.bytes();
        let cells = self.header.indices();
        let mut at = 0usize;
        let mut take = |n: usize| -> Result<&[u8], FieldError> {
            let s = bytes.get(at..at + n).ok_or_else(|| invalid(format!("tile {t} ends inside a pixel")))?;
            at += n;
            Ok(s)
        };
        let mut out = Vec::with_capacity(pixels);
        let scaled = self.header.precision == Precision::F16 && self.version >= 2;
        for _ in 0..pixels {
            let count = u16::from_le_bytes(take(2)?.try_into().unwrap_or_default()) as usize;
            let indices: Vec<u16> = take(2 * count)?.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect();
            if let Some(i) = indices.iter().find(|&&i| i as usize >= cells) {
                return Err(invalid(format!("tile {t}: index {i} outside the field's {cells} coefficients")));
            }
            let scale = if scaled && count > 0 { f32::from_le_bytes(take(4)?.try_into().unwrap_or_default()) } else { 1.0 };
            if !(scale.is_finite() && scale > 0.0) {
                return Err(invalid(format!("tile {t}: a pixel's scale is {scale}")));
            }
            let values: Vec<f32> = take(3 * count * size)?
                .chunks_exact(size)
                .map(|b| if size == 2 { half::f16::from_le_bytes([b[0], b[1]]).to_f32() * scale } else { f32::from_le_bytes([b[0], b[1], b[2], b[3]]) })
                .collect();
            if values.iter().any(|v| !v.is_finite()) {
                return Err(invalid(format!("tile {t}: a coefficient is not a finite number")));
            }
            out.push(Sparse { indices, values });
        }
        if at != bytes.len() {
            return Err(invalid(format!("tile {t} has {} bytes past its last pixel", bytes.len() - at)));
        }
        Ok((out, Vec::new()))
    }

    /// The whole field in memory.
    pub fn read_all(&mut self) -> Result<Field, FieldError> {
        if let Some(p) = self.header.part {
            return Err(FieldError::Partial { path: self.path.clone(), index: p.index, count: p.count });
        }
        let mut field = Field::new(self.header.width, self.header.height, self.header.precision);
        for t in 0..self.tiles() {
            let (pixels, lobes) = self.tile_with_lobes(t)?;
            field.lobes.extend(lobes.into_iter().map(|(p, l)| (t * self.header.tile_pixels + p, l)));
            for p in pixels {
                field.push(&p);
            }
        }
        Ok(field)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(precision: Precision) -> Header {
        Header {
            width: 5,
            height: 3,
            grid_cols: 256,
            grid_rows: 64,
            basis: "cdf97".into(),
            method: "mba".into(),
            rule: "coeffs".into(),
            value: 3.0,
            precision,
            directions: "574801cc053cfe29".into(),
            source: "somewhere".into(),
            tile_pixels: 4,
            part: None,
            lattice: None,
            denoise: None,
            lobes: None,
        }
    }

    #[test]
    fn a_new_writer_removes_the_temporaries_a_killed_writer_of_the_same_field_left_and_no_other() {
        let dir = tempfile::tempdir().unwrap();
        let left = |name: &str, age_s: u64| {
            let path = dir.path().join(name);
            let file = File::create(&path).unwrap();
            file.set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(age_s)).unwrap();
            path
        };
        let killed = left(".x.field.AbC123.partial", 3600);
        let live = left(".x.field.DeF456.partial", 3600);
        let _held = nix::fcntl::Flock::lock(File::open(&live).unwrap(), nix::fcntl::FlockArg::LockExclusiveNonblock).unwrap();
        let just_made = left(".x.field.GhI789.partial", 0);
        let other_field = left(".y.field.JkL012.partial", 3600);
        let not_a_temporary = left(".x.field.notes", 3600);
        let mut w = Writer::create(&dir.path().join("x.field"), header(Precision::F32)).unwrap();
        assert!(!killed.exists());
        for kept in [&live, &just_made, &other_field, &not_a_temporary] {
            assert!(kept.exists(), "{} was removed", kept.display());
        }
        // Its own temporary is held while it writes: the next writer leaves it alone.
        let own: Vec<PathBuf> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| ![&live, &just_made, &other_field, &not_a_temporary].contains(&p))
            .collect();
        assert_eq!(own.len(), 1, "{own:?}");
        File::open(&own[0]).unwrap().set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(3600)).unwrap();
        let second = Writer::create(&dir.path().join("x.field"), header(Precision::F32)).unwrap();
        assert!(own[0].exists());
        drop(second);
        for tile in pixels().chunks(4) {
            w.tile(tile).unwrap();
        }
        w.finish().unwrap();
        Reader::open(&dir.path().join("x.field")).unwrap();
    }

    fn pixels() -> Vec<Sparse> {
        (0..15)
            .map(|p| {
                let n = p % 4;
                Sparse { indices: (0..n).map(|i| (i * 1000 + p) as u16).collect(), values: (0..3 * n).map(|v| v as f32 * 0.5 - p as f32).collect() }
            })
            .collect()
    }

    fn write(path: &Path, precision: Precision) {
        let mut w = Writer::create(path, header(precision)).unwrap();
        for chunk in pixels().chunks(4) {
            w.tile(chunk).unwrap();
        }
        w.finish().unwrap();
    }

    #[test]
    fn a_field_with_lobes_is_version_6_and_its_lobes_come_back_by_pixel_in_both_readers() {
        use crate::recon::lobe::{Lobe, Model, Rule};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lobes.field");
        let model = Model { view: [0.0, 0.0, 1.0], rule: Rule::DEFAULT };
        let lobe = |alpha: f64| Lobe { centre: [0.0, 0.6, 0.8], view: model.view, alpha, rgb: [2.0, 1.0, 0.5] };
        let mut w = Writer::create(&path, Header { lobes: Some(model), ..header(Precision::F16) }).unwrap();
        let encoder = w.encoder();
        for (t, chunk) in pixels().chunks(4).enumerate() {
            // Pixel 1 of tile 0 and pixel 2 of tile 3 (image pixel 14) have lobes.
            let lobes: Vec<Vec<Lobe>> = (0..chunk.len())
                .map(|p| match (t, p) {
                    (0, 1) => vec![lobe(0.02), lobe(0.05)],
                    (3, 2) => vec![lobe(0.1)],
                    _ => vec![],
                })
                .collect();
            w.append(encoder.encode_with_lobes(chunk, &lobes).unwrap()).unwrap();
        }
        w.finish().unwrap();
        let mut r = Reader::open(&path).unwrap();
        assert_eq!((r.version, r.header.lobes), (6, Some(model)));
        let field = r.read_all().unwrap();
        let at: Vec<(usize, f64)> = field.lobes.iter().map(|(p, l)| (*p, (l.alpha * 1e6).round() / 1e6)).collect();
        assert_eq!(at, [(1, 0.02), (1, 0.05), (14, 0.1)]);
        for (p, want) in pixels().iter().enumerate() {
            assert_eq!(field.pixel(p).indices, want.indices, "pixel {p}");
        }
        let mapped = super::super::mapped::MappedField::open(Reader::open(&path).unwrap()).unwrap();
        assert_eq!(mapped.lobes.iter().map(|(p, _)| *p).collect::<Vec<_>>(), [1, 1, 14]);
        // The same pixels without lobes are version 5, and refuse lobes.
        let plain = dir.path().join("plain.field");
        write(&plain, Precision::F16);
        assert_eq!(Reader::open(&plain).unwrap().version, 5);
        let w = Writer::create(&plain, header(Precision::F16)).unwrap();
        assert!(w.encoder().encode_with_lobes(&pixels()[..1], &[vec![lobe(0.02)]]).is_err());
    }

    #[test]
    fn a_field_file_round_trips_in_f32_and_f16_and_tiles_read_alone() {
        let dir = tempfile::tempdir().unwrap();
        for precision in [Precision::F32, Precision::F16] {
            let path = dir.path().join("f.field");
            write(&path, precision);
            let mut r = Reader::open(&path).unwrap();
            assert_eq!(r.header, header(precision));
            assert_eq!(r.tiles(), 4);
            let (tile, want) = (r.tile(2).unwrap(), pixels()[8..12].to_vec());
            // f32 exactly; f16 to half an f16 ulp of each pixel's scale.
            let tolerance = if precision == Precision::F32 { 0.0 } else { 14.0 * 4.9e-4 };
            for (a, b) in tile.iter().zip(&want) {
                assert_eq!(a.indices, b.indices);
                assert!(a.values.iter().zip(&b.values).all(|(x, y)| (x - y).abs() <= tolerance), "{a:?} vs {b:?}");
            }
            let field = r.read_all().unwrap();
            assert_eq!(field.pixels(), 15);
            assert_eq!(field.indices.len(), pixels().iter().map(|p| p.indices.len()).sum::<usize>());
        }
    }

    #[test]
    fn an_f16_file_keeps_values_far_beyond_f16s_range_to_f16_precision() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.field");
        let header = Header { width: 3, height: 1, tile_pixels: 3, ..header(Precision::F16) };
        let mut w = Writer::create(&path, header).unwrap();
        let bright = Sparse { indices: vec![0, 9], values: vec![1e20, -7e4, 3.5e19, 0.0, 1e18, -2e20] };
        let dim = Sparse { indices: vec![4], values: vec![1e-20, -3e-21, 5e-25] };
        w.tile(&[bright.clone(), Sparse::default(), dim.clone()]).unwrap();
        w.finish().unwrap();
        let back = Reader::open(&path).unwrap().tile(0).unwrap();
        for (want, got) in [&bright, &Sparse::default(), &dim].into_iter().zip(&back) {
            assert_eq!(want.indices, got.indices);
            let scale = f16_scaled(&want.values).0;
            for (a, b) in want.values.iter().zip(&got.values) {
                // f16's half ulp of the pixel's scale, or of the value where it is normal.
                assert!((a - b).abs() <= (a.abs() * 4.9e-4).max(scale * 6e-8), "{a} read back as {b}");
            }
        }
    }

    #[test]
    fn a_value_that_is_not_finite_is_refused_and_nothing_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.field");
        for (precision, v) in [(Precision::F16, f32::NAN), (Precision::F32, f32::INFINITY)] {
            let mut w = Writer::create(&path, Header { width: 1, height: 1, tile_pixels: 1, ..header(precision) }).unwrap();
            let e = w.tile(&[Sparse { indices: vec![0], values: vec![1.0, v, 0.0] }]).unwrap_err().to_string();
            assert!(e.contains("no field stores"), "{e}");
            drop(w);
            assert!(!path.exists(), "nothing is left under the file's name");
        }
    }

    /// A file of an earlier version holding one tile, as earlier builds wrote it.
    fn old_file(version: u32, precision: Precision, pixels: usize, tile: &[u8]) -> Vec<u8> {
        let json = serde_json::to_vec(&Header { width: pixels, height: 1, tile_pixels: pixels, ..header(precision) }).unwrap();
        let mut head = MAGIC.to_vec();
        head.extend(version.to_le_bytes());
        head.extend((json.len() as u32).to_le_bytes());
        head.extend(&json);
        head.extend(1u32.to_le_bytes());
        let offset = ((head.len() + TABLE_ENTRY + 32) as u64).next_multiple_of(TILE_ALIGN);
        head.extend(offset.to_le_bytes());
        head.extend((tile.len() as u64).to_le_bytes());
        head.extend(sha8(tile));
        let check = Sha256::digest(&head);
        head.extend(check);
        head.resize(offset as usize, 0);
        head.extend(tile);
        head
    }

    /// A version-1 file (f16 without scales).
    fn version_1(pixels: &[Sparse]) -> Vec<u8> {
        let mut tile = Vec::new();
        for p in pixels {
            tile.extend((p.indices.len() as u16).to_le_bytes());
            p.indices.iter().for_each(|i| tile.extend(i.to_le_bytes()));
            p.values.iter().for_each(|&v| tile.extend(half::f16::from_f32(v).to_le_bytes()));
        }
        old_file(1, Precision::F16, pixels.len(), &tile)
    }

    #[test]
    fn a_version_4_file_is_mapped_and_read_with_its_holders_as_lists() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v4.field");
        // 40 pixels, index 7 held by 30: version 5 would make its holders a bitmap.
        let pixels: Vec<Sparse> = (0..40)
            .map(|p| {
                if p < 30 {
                    Sparse { indices: vec![0, 7], values: vec![1.0, 2.0, 3.0, p as f32, 0.5, -0.5] }
                } else {
                    Sparse { indices: vec![0], values: vec![1.0; 3] }
                }
            })
            .collect();
        // A version-4 tile: the current layout with lists for holders.
        let mut tile = by_coefficient::encode(&pixels, Precision::F16).unwrap();
        let lists = {
            let v5 = by_coefficient::Tile::parse(&tile, 40, by_coefficient::Coding::current(Precision::F16), 16384).unwrap();
            assert!(matches!(v5.run(1).unwrap().holders, by_coefficient::Holders::Bitmap(_)));
            let mut v4 = Vec::new();
            let (count, head) = (30usize, 8 + 2 * 22 + 4 * 40);
            // Run 0 (all 40) as it was, then run 1 with its 30 holders listed.
            let run0 = 6 * 40;
            v4.extend_from_slice(&tile[..head + run0]);
            (0..count as u16).for_each(|p| v4.extend(p.to_le_bytes()));
            let values_at = head + run0 + 2 * 40usize.div_ceil(16);
            v4.extend_from_slice(&tile[values_at..]);
            v4[8 + 2 * 2 + 4 * 2 + 4..][..4].copy_from_slice(&(run0 as u32).to_le_bytes());
            let crc = crc32fast::hash(&v4[head + run0..]);
            v4[8 + 2 * 2 + 4 * 2 * 2 + 8 * 2 + 4..][..4].copy_from_slice(&crc.to_le_bytes());
            let dir_crc = crc32fast::hash(&v4[8..head]);
            v4[4..8].copy_from_slice(&dir_crc.to_le_bytes());
            v4
        };
        tile.clone_from(&lists);
        std::fs::write(&path, old_file(4, Precision::F16, 40, &tile)).unwrap();
        let mut r = Reader::open(&path).unwrap();
        assert_eq!(r.version, 4);
        let got = r.tile(0).unwrap();
        assert_eq!(got.iter().map(|p| p.indices.clone()).collect::<Vec<_>>(), pixels.iter().map(|p| p.indices.clone()).collect::<Vec<_>>());
        assert!(got.iter().zip(&pixels).all(|(a, b)| a.values.iter().zip(&b.values).all(|(x, y)| (x - y).abs() <= 30.0 * 4.9e-4)));
        let mapped = super::super::mapped::MappedField::open(Reader::open(&path).unwrap()).unwrap();
        assert!(mapped.mapped, "a version-4 file is mapped, not copied");
        assert!(matches!(mapped.tile(0).unwrap().run(1).unwrap().holders, by_coefficient::Holders::List(_)));
        // q9 in a version-4 header is refused.
        let file = old_file(4, Precision::Q9, 40, &tile);
        std::fs::write(&path, &file).unwrap();
        let e = Reader::open(&path).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("q9 values in a version-4 field"), "{e}");
    }

    #[test]
    fn a_version_1_file_is_still_read_and_an_unknown_version_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.field");
        let pixels = vec![Sparse { indices: vec![3, 8], values: vec![0.5, -2.0, 100.0, 0.25, 0.0, -1.0] }, Sparse::default()];
        std::fs::write(&path, version_1(&pixels)).unwrap();
        let mut r = Reader::open(&path).unwrap();
        assert_eq!(r.version, 1);
        assert_eq!(r.tile(0).unwrap(), pixels, "these values are exact in f16");
        // Relighting lays an older file out by coefficient in memory, the same pixels.
        let mapped = super::super::mapped::MappedField::open(Reader::open(&path).unwrap()).unwrap();
        assert!(!mapped.mapped);
        let laid_out = super::super::by_coefficient::Tile::parse(mapped.tile_bytes(0), 2, super::super::by_coefficient::Coding::current(Precision::F16), 16384)
            .unwrap()
            .decode()
            .unwrap();
        for (a, b) in laid_out.iter().zip(&pixels) {
            // Now against the pixel's scale (100): half an f16 ulp of it.
            assert_eq!(a.indices, b.indices);
            assert!(a.values.iter().zip(&b.values).all(|(x, y)| (x - y).abs() <= 100.0 * 4.9e-4), "{a:?} vs {b:?}");
        }
        let mut newer = version_1(&pixels);
        newer[8] = 7;
        std::fs::write(&path, newer).unwrap();
        let e = Reader::open(&path).err().expect("version 7 opened").to_string();
        assert!(e.contains("version 7") && e.contains("newer reflectrig"), "{e}");
    }

    #[test]
    fn truncated_corrupted_and_foreign_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.field");
        write(&path, Precision::F32);
        let good = std::fs::read(&path).unwrap();
        let bad = dir.path().join("bad.field");
        let check = |bytes: &[u8], want: &str| {
            std::fs::write(&bad, bytes).unwrap();
            let r = Reader::open(&bad).and_then(|mut r| r.read_all());
            let e = r.err().map(|e| e.to_string()).unwrap_or_default();
            assert!(e.contains(want), "want `{want}`, got `{e}`");
        };
        check(&good[..good.len() - 5], "truncated");
        check(&good[..20], "truncated");
        let mut flipped = good.clone();
        let last = flipped.len() - 3;
        flipped[last] ^= 0x40;
        check(&flipped, "corrupted (tile 3");
        let mut flipped = good.clone();
        flipped[30] ^= 1;
        check(&flipped, "corrupted (header and tile table");
        check(b"P6 not a field at all", "not a reflectrig field file");
        check(&[], "truncated");
    }
}
