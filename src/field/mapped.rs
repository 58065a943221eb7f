//! A field file opened for relighting: a version-4 or -5 file mapped into memory, so that a
//! frame pages in only the runs of the coefficients its lighting keeps and memory stays
//! bounded whatever the field's size (the pages are the file's, and the system drops
//! them as it needs). Opening checks every tile's directory against its CRC (about 2 %
//! of the file) and sums each coefficient's energy over the field, which the lighting
//! cut weighs; a run of values is read, and checked against its CRC, only when a frame
//! first needs it. An older file is laid out by coefficient in memory instead.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use super::by_coefficient::{self, Coding, Tile};
use super::file::{FieldError, Header, Precision, Reader};

/// Where a mapped field's bytes are.
enum Bytes {
    Map(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl std::ops::Deref for Bytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Bytes::Map(m) => m,
            Bytes::Owned(v) => v,
        }
    }
}

/// One tile's place: where its bytes are, and how many image pixels it covers (tile t
/// covers pixels from t × the header's `tile_pixels` on).
#[derive(Debug, Clone, Copy)]
pub struct TileAt {
    pub at: usize,
    pub len: usize,
    pub pixels: usize,
}

/// A whole field, laid out by coefficient, ready to relight.
pub struct MappedField {
    bytes: Bytes,
    pub header: Header,
    tiles: Vec<TileAt>,
    /// How the tiles' runs are stored (the file's version's, or this build's for a copy).
    coding: Coding,
    /// Per coefficient index, Σ over the field's pixels of Σ_c value².
    pub energy: Vec<f64>,
    /// Per coefficient index, how many of the field's pixels hold it: what relighting it
    /// reads, in values.
    pub held: Vec<u64>,
    /// Whether the bytes are the file's own pages (version 4 on) rather than a copy.
    pub mapped: bool,
    /// The specular lobes of a field with them (version 6): (image pixel, lobe), by pixel.
    /// Read and checked on opening: a few per cent of the pixels have one, 32 bytes each.
    pub lobes: Vec<(usize, crate::recon::lobe::Lobe)>,
    /// Per tile, the number of its first run among all the field's runs.
    first_run: Vec<usize>,
    /// One bit per run: set once its CRC has been checked.
    checked_runs: Vec<AtomicU64>,
}

impl MappedField {
    /// Maps `reader`'s file (version 4 on), or lays an older one out in memory, and checks
    /// every tile's directory.
    pub fn open(reader: Reader) -> Result<MappedField, FieldError> {
        if let Some(p) = reader.header.part {
            return Err(FieldError::Partial { path: reader.path().to_path_buf(), index: p.index, count: p.count });
        }
        let header = reader.header.clone();
        let path = reader.path().to_path_buf();
        let pixels = header.width * header.height;
        let place = |t: usize, at: usize, len: usize| TileAt { at, len, pixels: header.tile_pixels.min(pixels - t * header.tile_pixels) };
        let mut lobes = Vec::new();
        let (bytes, tiles, coding) = if reader.version >= 4 {
            let io = |source| FieldError::Io { path: reader.path().to_path_buf(), source };
            // The file the reader checked, not the path opened again.
            let file = reader.file();
            // SAFETY: the map is read only and bounds-checked at every read; a field file is
            // written under another name and renamed into place, so a new `process` run
            // replaces the inode rather than changing this one. Only another program
            // truncating the file in place while it is mapped could fault the process.
            let map = unsafe { memmap2::Mmap::map(file) }.map_err(io)?;
            let mut tiles: Vec<TileAt> = reader.table().iter().enumerate().map(|(t, &(at, len, _))| place(t, at as usize, len as usize)).collect();
            if reader.version >= super::lobes::SINCE {
                // The lobes come first in each tile: the runs start after them.
                for (t, tile) in tiles.iter_mut().enumerate() {
                    let invalid = |e: by_coefficient::LayoutError| FieldError::Invalid { path: path.clone(), what: format!("tile {t}: {e}") };
                    let bytes = map.get(tile.at..tile.at + tile.len).unwrap_or_default();
                    let (block, _) = super::lobes::split(bytes).map_err(invalid)?;
                    let first = t * header.tile_pixels;
                    let view = header.lobes.map_or([0.0, 0.0, 1.0], |m| m.view);
                    lobes.extend(super::lobes::decode(block, tile.pixels, view).map_err(invalid)?.into_iter().map(|(p, l)| (first + p, l)));
                    (tile.at, tile.len) = (tile.at + block.len(), tile.len - block.len());
                }
            }
            (Bytes::Map(map), tiles, Coding::of(reader.version, header.precision))
        } else {
            let mut reader = reader;
            let mut encoded = Vec::with_capacity(reader.tiles());
            for t in 0..reader.tiles() {
                let pixels = reader.tile(t)?;
                encoded.push(
                    by_coefficient::encode(&pixels, header.precision)
                        .map_err(|e| FieldError::Invalid { path: path.clone(), what: format!("tile {t}: {e}") })?,
                );
            }
            let (owned, tiles) = lay_out(&header, &encoded);
            (Bytes::Owned(owned), tiles, Coding::current(header.precision))
        };
        let mut field = MappedField::checked(bytes, header, tiles, coding).map_err(|(t, e)| match e {
            by_coefficient::LayoutError::Checksum(part) => FieldError::Corrupted { path: path.to_path_buf(), what: format!("tile {t}: {part}") },
            _ => FieldError::Invalid { path: path.to_path_buf(), what: format!("tile {t}: {e}") },
        })?;
        field.lobes = lobes;
        Ok(field)
    }

    /// Checks every tile's directory and sums the energies and the holders.
    fn checked(bytes: Bytes, header: Header, tiles: Vec<TileAt>, coding: Coding) -> Result<MappedField, (usize, by_coefficient::LayoutError)> {
        let mapped = matches!(bytes, Bytes::Map(_));
        let mut field = MappedField {
            bytes,
            energy: Vec::new(),
            held: Vec::new(),
            header,
            tiles,
            coding,
            mapped,
            lobes: Vec::new(),
            first_run: Vec::new(),
            checked_runs: Vec::new(),
        };
        let (mut energy, mut held) = (vec![0f64; field.header.indices()], vec![0u64; field.header.indices()]);
        let (mut runs, mut first_run) = (0, Vec::with_capacity(field.tiles.len()));
        for t in 0..field.tiles.len() {
            let tile = Tile::parse(field.tile_bytes(t), field.tiles[t].pixels, coding, field.header.indices()).map_err(|e| (t, e))?;
            for k in 0..tile.len() {
                energy[usize::from(tile.index(k))] += tile.energy(k);
                held[usize::from(tile.index(k))] += tile.count(k) as u64;
            }
            first_run.push(runs);
            runs += tile.len();
        }
        (field.energy, field.held, field.first_run) = (energy, held, first_run);
        field.checked_runs = (0..runs.div_ceil(64)).map(|_| AtomicU64::new(0)).collect();
        Ok(field)
    }

    /// Whether run k of tile t is intact: its CRC is checked the first time it is asked
    /// for, and remembered.
    pub fn run_intact(&self, t: usize, tile: &Tile<'_>, k: usize) -> bool {
        let bit = self.first_run[t] + k;
        let (word, mask) = (&self.checked_runs[bit / 64], 1u64 << (bit % 64));
        if word.load(Ordering::Relaxed) & mask != 0 {
            return true;
        }
        let intact = tile.run_intact(k);
        if intact {
            word.fetch_or(mask, Ordering::Relaxed);
        }
        intact
    }

    /// A whole field's tiles, encoded ([`by_coefficient::encode`]), laid out in memory as
    /// a mapped field holds them: for benchmarks.
    pub fn from_tiles(header: Header, encoded: &[Vec<u8>]) -> Result<MappedField, by_coefficient::LayoutError> {
        let coding = Coding::current(header.precision);
        MappedField::from_coded_tiles(header, encoded, coding)
    }

    /// [`MappedField::from_tiles`] of tiles in another coding ([`by_coefficient::encode_as`]).
    pub fn from_coded_tiles(header: Header, encoded: &[Vec<u8>], coding: Coding) -> Result<MappedField, by_coefficient::LayoutError> {
        let pixels = header.width * header.height;
        if encoded.len() != header.all_tiles() {
            return Err(by_coefficient::LayoutError::Size(format!("{} tiles for {pixels} pixels of {} a tile", encoded.len(), header.tile_pixels)));
        }
        let (owned, tiles) = lay_out(&header, encoded);
        MappedField::checked(Bytes::Owned(owned), header, tiles, coding).map_err(|(_, e)| e)
    }

    pub fn tiles(&self) -> &[TileAt] {
        &self.tiles
    }

    /// Tile t's bytes (none past the last tile).
    pub fn tile_bytes(&self, t: usize) -> &[u8] {
        self.tiles.get(t).and_then(|&TileAt { at, len, .. }| self.bytes.get(at..at + len)).unwrap_or_default()
    }

    /// Tile t's arrays (its directory was checked on opening).
    pub fn tile(&self, t: usize) -> Option<Tile<'_>> {
        Tile::view(self.tile_bytes(t), self.tiles.get(t)?.pixels, self.coding).ok()
    }

    pub fn precision(&self) -> Precision {
        self.header.precision
    }

    /// Bytes the field's tiles take.
    pub fn bytes(&self) -> usize {
        self.tiles.iter().map(|t| t.len).sum()
    }
}

/// Encoded tiles one after another in memory, each starting at a multiple of 8 bytes as
/// in a file, and their places.
fn lay_out(header: &Header, encoded: &[Vec<u8>]) -> (Vec<u8>, Vec<TileAt>) {
    let pixels = header.width * header.height;
    let mut owned = Vec::new();
    let mut tiles = Vec::with_capacity(encoded.len());
    for (t, bytes) in encoded.iter().enumerate() {
        owned.resize(owned.len().next_multiple_of(8), 0);
        tiles.push(TileAt { at: owned.len(), len: bytes.len(), pixels: header.tile_pixels.min(pixels - t * header.tile_pixels) });
        owned.extend_from_slice(bytes);
    }
    (owned, tiles)
}

/// Opens the field file at `path` for relighting.
pub fn open(path: &Path) -> Result<MappedField, FieldError> {
    MappedField::open(Reader::open(path)?)
}
