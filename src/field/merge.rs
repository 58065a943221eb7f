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
fn identity(h: &Header) -> [(&'static str, String); 7] {
    [
        ("the dataset", format!("{} ({}×{}, directions {})", h.source, h.width, h.height, h.directions)),
        ("the method", h.method.clone()),
        ("the basis", h.basis.clone()),
        ("the rule", format!("{} {}", h.rule, h.value)),
        ("the precision", h.precision.to_string()),
        ("the grid", format!("{}×{} in tiles of {}", h.grid_cols, h.grid_rows, h.tile_pixels)),
        ("the shard count", h.part.map_or(0, |p| p.count).to_string()),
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
