//! `field merge`: joins the partial fields of a sharded `process` run (`--shard I/N`) into
//! the field an unsharded run writes, byte for byte: the parts' tiles are copied in order,
//! each checked against its hash, under the whole field's header.
//!
//! Parts must come from one run: the same dataset, method, basis, rule, precision and
//! shard count, every shard once, their tiles back to back. Anything else is refused,
//! naming the part, before the output is created.

use std::path::{Path, PathBuf};

use super::file::{FieldError, Header, Reader, Writer};

#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    /// No parts were given.
    #[error("no parts given; name the partial fields of one `process --shard` run")]
    NoParts,
    /// A part could not be opened, or is truncated or corrupted.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// A file given as a part is a whole field.
    #[error("{}: a whole field, not a part of a sharded run", path.display())]
    NotAPart { path: PathBuf },
    /// Two parts differ in what they were made from or how.
    #[error("{}: {what} is {theirs}, but {} has {ours}; merge the parts of one run only", path.display(), first.display())]
    Mismatch { path: PathBuf, what: &'static str, theirs: String, first: PathBuf, ours: String },
    /// The same shard was given twice.
    #[error("shard {index} of {count} given twice: {} and {}", first.display(), second.display())]
    Overlap { index: usize, count: usize, first: PathBuf, second: PathBuf },
    /// Shards of the run are missing.
    #[error("shard(s) {} of {count} missing; process them with `reflectrig process … --shard I/{count}`", missing.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(", "))]
    Missing { missing: Vec<usize>, count: usize },
    /// A part holds other tiles than its shard's (the parts do not meet end to end).
    #[error("{}: holds tiles {start}..{end}, where its shard continues at tile {expected}", path.display())]
    Gap { path: PathBuf, start: usize, end: usize, expected: usize },
    /// A part in an older format than the whole field would be written in (its tiles
    /// cannot be copied under the current header).
    #[error("{}: a part in field format version {version}, written by an older reflectrig; process the shard again", path.display())]
    OldFormat { path: PathBuf, version: u32 },
    /// The output is one of the parts.
    #[error("{}: the output is one of the parts; write the field under another name", path.display())]
    OutputIsAPart { path: PathBuf },
}

/// What `merge` did.
#[derive(Debug, Clone)]
pub struct Merged {
    pub parts: usize,
    pub tiles: usize,
    pub bytes: u64,
}

/// What the parts must agree on, by name, as text for the message.
fn identity(h: &Header) -> [(&'static str, String); 8] {
    [
        ("the dataset", format!("{} ({}×{}, directions {})", h.source, h.width, h.height, h.directions)),
        ("the method", h.method.clone()),
        ("the basis", h.basis.clone()),
        ("the rule", format!("{} {}{}", h.rule, h.value, h.denoise.map(|s| format!(" denoised at {s}")).unwrap_or_default())),
        ("the precision", h.precision.to_string()),
        ("the grid", format!("{}×{} in tiles of {}", h.grid_cols, h.grid_rows, h.tile_pixels)),
        ("the shard count", h.part.map_or(0, |p| p.count).to_string()),
        ("the lattices", h.lattice.map_or("none".into(), |l| format!("{l:?}"))),
    ]
}

/// Joins `parts` (in any order) into the whole field `out`, written atomically.
pub fn merge(parts: &[PathBuf], out: &Path) -> Result<Merged, MergeError> {
    if parts.is_empty() {
        return Err(MergeError::NoParts);
    }
    let canonical = |p: &Path| std::fs::canonicalize(p).ok();
    if let Some(target) = canonical(out) {
        if parts.iter().any(|p| canonical(p).as_ref() == Some(&target)) {
            return Err(MergeError::OutputIsAPart { path: out.to_path_buf() });
        }
    }
    let mut readers = Vec::with_capacity(parts.len());
    for path in parts {
        let reader = Reader::open(path)?;
        if reader.header.part.is_none() {
            return Err(MergeError::NotAPart { path: path.clone() });
        }
        if reader.version != super::file::version_for(&reader.header) {
            return Err(MergeError::OldFormat { path: path.clone(), version: reader.version });
        }
        readers.push(reader);
    }
    let first = identity(&readers[0].header);
    for r in &readers[1..] {
        for ((what, ours), (_, theirs)) in first.iter().zip(identity(&r.header)) {
            if *ours != theirs {
                return Err(MergeError::Mismatch { path: r.path().to_path_buf(), what, theirs, first: readers[0].path().to_path_buf(), ours: ours.clone() });
            }
        }
    }
    let part = |r: &Reader| r.header.part.expect("checked: every reader is a part");
    let count = part(&readers[0]).count;
    readers.sort_by_key(|r| part(r).index);
    for pair in readers.windows(2) {
        if part(&pair[0]).index == part(&pair[1]).index {
            return Err(MergeError::Overlap { index: part(&pair[0]).index, count, first: pair[0].path().to_path_buf(), second: pair[1].path().to_path_buf() });
        }
    }
    let missing: Vec<usize> = (1..=count).filter(|i| !readers.iter().any(|r| part(r).index == *i)).collect();
    if !missing.is_empty() {
        return Err(MergeError::Missing { missing, count });
    }
    let mut expected = 0;
    for r in &readers {
        let held = r.header.tiles_held();
        if held.start != expected {
            return Err(MergeError::Gap { path: r.path().to_path_buf(), start: held.start, end: held.end, expected });
        }
        expected = held.end;
    }
    let all = readers[0].header.all_tiles();
    if expected != all {
        let last = &readers[readers.len() - 1];
        return Err(MergeError::Gap { path: last.path().to_path_buf(), start: last.header.tiles_held().start, end: expected, expected: all });
    }
    let header = Header { part: None, ..readers[0].header.clone() };
    let mut writer = Writer::create(out, header)?;
    let mut tiles = 0;
    for r in &mut readers {
        for k in 0..r.tiles() {
            writer.append(r.tile_bytes(k)?)?;
            tiles += 1;
        }
    }
    writer.finish()?;
    let bytes = std::fs::metadata(out).map(|m| m.len()).unwrap_or(0);
    Ok(Merged { parts: readers.len(), tiles, bytes })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::file::{Part, Precision};
    use crate::field::Sparse;
    use sha2::{Digest, Sha256};

    #[test]
    fn a_part_in_the_older_format_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let header = |index| Header {
            width: 4,
            height: 1,
            grid_cols: 256,
            grid_rows: 64,
            basis: "cdf97".into(),
            method: "mba".into(),
            rule: "coeffs".into(),
            value: 1.0,
            precision: Precision::F16,
            directions: "d".into(),
            source: "s".into(),
            tile_pixels: 2,
            part: Some(Part { index, count: 2, first_tile: index - 1, tiles: 1 }),
            lattice: None,
            denoise: None,
            lobes: None,
        };
        let paths: Vec<PathBuf> = (1..=2).map(|i| dir.path().join(format!("part{i}.field"))).collect();
        for (i, path) in paths.iter().enumerate() {
            let mut w = Writer::create(path, header(i + 1)).unwrap();
            w.tile(&[Sparse { indices: vec![3], values: vec![1.0, 2.0, 3.0] }, Sparse::default()]).unwrap();
            w.finish().unwrap();
        }
        // Part 2 made a version-1 file, its header checksum made to match again.
        let mut bytes = std::fs::read(&paths[1]).unwrap();
        bytes[8..12].copy_from_slice(&1u32.to_le_bytes());
        let n = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
        let end = 20 + n + 24;
        let check = Sha256::digest(&bytes[..end]);
        bytes[end..end + 32].copy_from_slice(&check);
        std::fs::write(&paths[1], bytes).unwrap();
        let out = dir.path().join("whole.field");
        let e = merge(&paths, &out).unwrap_err().to_string();
        assert!(e.contains("part2.field") && e.contains("version 1") && e.contains("process the shard again"), "{e}");
        assert!(!out.exists());
    }
}
