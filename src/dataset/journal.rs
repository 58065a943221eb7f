//! `journal.jsonl`: one line per finished sample, appended and fsync'd only after its file
//! is safely in place. A torn last line (a crash mid-append) is ignored and cut off, so
//! the next append starts on a line of its own.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::fault_injection;
use super::DatasetError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    pub index: usize,
    pub file: String,
    pub size: u64,
    pub sha256: String,
    pub exposures_s: Vec<f64>,
    /// Pixels clipped in every exposure.
    pub clipped_pixels: usize,
    /// Seconds since the Unix epoch.
    pub started: f64,
    pub finished: f64,
    pub retries: u32,
    #[serde(default)]
    pub warnings: Vec<String>,
}

pub struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Opens (or creates) the journal and returns what it holds, by sample index; the last
    /// entry for an index wins.
    pub fn open(dir: &Path) -> Result<(Journal, BTreeMap<usize, Entry>), DatasetError> {
        let path = dir.join(super::JOURNAL);
        let read_err = |source| DatasetError::Read { path: path.clone(), source };
        let write_err = |source| DatasetError::Write { path: path.clone(), source };
        let text = match std::fs::read(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(read_err(e)),
        };
        let mut entries = BTreeMap::new();
        let mut good_len = 0;
        let mut start = 0;
        for (i, &b) in text.iter().enumerate() {
            if b != b'\n' {
                continue;
            }
            if let Ok(entry) = serde_json::from_slice::<Entry>(&text[start..i]) {
                entries.insert(entry.index, entry);
            }
            start = i + 1;
            good_len = start;
        }
        let file = OpenOptions::new().create(true).append(true).open(&path).map_err(write_err)?;
        if good_len < text.len() {
            // A torn last line: cut it off.
            file.set_len(good_len as u64).map_err(write_err)?;
            file.sync_all().map_err(write_err)?;
        }
        Ok((Journal { path, file }, entries))
    }

    pub fn append(&mut self, entry: &Entry) -> Result<(), DatasetError> {
        let mut line = serde_json::to_vec(entry).map_err(|e| DatasetError::Write { path: self.path.clone(), source: std::io::Error::other(e) })?;
        line.push(b'\n');
        let result = (|| {
            fault_injection::write_all(&mut self.file, &line, fault_injection::Kind::JournalAppend)?;
            self.file.sync_data()
        })();
        result.map_err(|source| DatasetError::Write { path: self.path.clone(), source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(index: usize) -> Entry {
        Entry {
            index,
            file: format!("samples/{index:04}.exr"),
            size: 10,
            sha256: "ab".into(),
            exposures_s: vec![0.1],
            clipped_pixels: 0,
            started: 1.0,
            finished: 2.0,
            retries: 0,
            warnings: vec![],
        }
    }

    #[test]
    fn a_torn_last_line_is_ignored_and_cut_off() {
        let dir = tempfile::tempdir().unwrap();
        {
            let (mut j, e) = Journal::open(dir.path()).unwrap();
            assert!(e.is_empty());
            j.append(&entry(0)).unwrap();
            j.append(&entry(1)).unwrap();
        }
        let path = dir.path().join("journal.jsonl");
        let mut text = std::fs::read(&path).unwrap();
        text.extend_from_slice(b"{\"index\":2,\"fi");
        std::fs::write(&path, &text).unwrap();
        let (mut j, e) = Journal::open(dir.path()).unwrap();
        assert_eq!(e.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
        j.append(&entry(2)).unwrap();
        let (_, e) = Journal::open(dir.path()).unwrap();
        assert_eq!(e.keys().copied().collect::<Vec<_>>(), vec![0, 1, 2]);
    }
}
