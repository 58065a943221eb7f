//! `journal.jsonl`: one line per finished sample, appended and fsync'd only after its file
//! is safely in place. A torn last line (a crash mid-append) is ignored and cut off, so
//! the next append starts on a line of its own.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::fault_injection;
use super::{DatasetError, Lock, Manifest};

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
    /// The HDR merge's noise floor (from the session's dark frame), in DN: with the kept
    /// RAW files, what `remerge` needs to rebuild the sample exactly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_floor_dn: Option<f64>,
}

/// The journal of a dataset, open for appending by its one writer (which holds the lock).
pub struct Journal {
    path: PathBuf,
    file: File,
    lock: Lock,
}

/// What a journal holds: its entries by sample index (the last for an index wins), and the
/// length of its whole lines (a torn last line, from a crash mid-append, is past it).
struct Read {
    entries: BTreeMap<usize, Entry>,
    whole: usize,
}

/// Reads the journal of the dataset in `dir`, checking each whole line against the plan.
fn read(path: &Path, manifest: &Manifest) -> Result<Read, DatasetError> {
    let text = match std::fs::read(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(source) => return Err(DatasetError::Read { path: path.to_path_buf(), source }),
    };
    let planned: BTreeMap<usize, &str> = manifest.sample.iter().map(|s| (s.index, s.file.as_str())).collect();
    let mut entries = BTreeMap::new();
    let mut start = 0;
    for (line, end) in text.iter().enumerate().filter(|(_, &b)| b == b'\n').map(|(i, _)| i).enumerate() {
        let bad = |message: String| DatasetError::Journal { path: path.to_path_buf(), line: line + 1, message };
        let entry: Entry = serde_json::from_slice(&text[start..end]).map_err(|e| bad(format!("not a journal entry ({e})")))?;
        match planned.get(&entry.index) {
            None => return Err(bad(format!("sample {}, which the plan does not have", entry.index))),
            Some(file) if *file != entry.file => return Err(bad(format!("sample {} in `{}`, which the plan keeps in `{file}`", entry.index, entry.file))),
            Some(_) => {}
        }
        entries.insert(entry.index, entry);
        start = end + 1;
    }
    Ok(Read { entries, whole: start })
}

impl Journal {
    /// Resolves once this journal's lock is released: see [`Lock::released`].
    pub fn released(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        self.lock.released()
    }

    /// Opens (or creates) the journal of the dataset in `dir` for its writer, the holder of
    /// `lock`, and returns what it holds by sample index. A torn last line is cut off; any
    /// other line that is not a finished sample of the plan is refused.
    pub fn open(dir: &Path, manifest: &Manifest, lock: Lock) -> Result<(Journal, BTreeMap<usize, Entry>), DatasetError> {
        let path = dir.join(super::JOURNAL);
        let write_err = |source| DatasetError::Write { path: path.clone(), source };
        let Read { entries, whole } = read(&path, manifest)?;
        let file = OpenOptions::new().create(true).append(true).open(&path).map_err(write_err)?;
        if (whole as u64) < file.metadata().map_err(write_err)?.len() {
            // A torn last line: cut it off.
            file.set_len(whole as u64).map_err(write_err)?;
            file.sync_all().map_err(write_err)?;
        }
        Ok((Journal { path, file, lock }, entries))
    }

    /// What the journal of the dataset in `dir` holds, read without writing.
    pub fn entries(dir: &Path, manifest: &Manifest) -> Result<BTreeMap<usize, Entry>, DatasetError> {
        Ok(read(&dir.join(super::JOURNAL), manifest)?.entries)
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
            noise_floor_dn: None,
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

    /// A plan of samples 0, 1 and 2.
    fn plan() -> Manifest {
        let sample = (0..3)
            .map(|i| super::super::PlannedSample {
                index: i,
                step: 0,
                light: i as u32,
                table_deg: 0.0,
                direction: [0.0, 0.0, 1.0],
                irradiance: 1.0,
                colour: None,
                file: super::super::sample_file(i),
            })
            .collect();
        Manifest::imported(BTreeMap::new(), 1, 1, sample)
    }

    #[test]
    fn a_torn_last_line_is_ignored_and_cut_off() {
        let dir = tempfile::tempdir().unwrap();
        let plan = plan();
        {
            let (mut j, e) = Journal::open(dir.path(), &plan, super::super::lock(dir.path()).unwrap()).unwrap();
            assert!(e.is_empty());
            j.append(&entry(0)).unwrap();
            j.append(&entry(1)).unwrap();
        }
        let path = dir.path().join("journal.jsonl");
        let mut text = std::fs::read(&path).unwrap();
        text.extend_from_slice(b"{\"index\":2,\"fi");
        std::fs::write(&path, &text).unwrap();
        let (mut j, e) = Journal::open(dir.path(), &plan, super::super::lock(dir.path()).unwrap()).unwrap();
        assert_eq!(e.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
        j.append(&entry(2)).unwrap();
        let e = Journal::entries(dir.path(), &plan).unwrap();
        assert_eq!(e.keys().copied().collect::<Vec<_>>(), vec![0, 1, 2]);
    }

    #[test]
    fn a_whole_line_that_is_not_an_entry_of_the_plan_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("journal.jsonl");
        let good = serde_json::to_string(&entry(0)).unwrap();
        for (bad, want) in [("garbage".to_string(), ":2: not a journal entry"), (serde_json::to_string(&entry(7)).unwrap(), ":2: sample 7, which the plan")] {
            std::fs::write(&path, format!("{good}\n{bad}\n{good}\n")).unwrap();
            let e = Journal::entries(dir.path(), &plan()).unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
    }

    #[test]
    fn a_second_writer_is_refused_naming_the_first() {
        let dir = tempfile::tempdir().unwrap();
        let _held = super::super::lock(dir.path()).unwrap();
        let e = super::super::lock(dir.path()).unwrap_err().to_string();
        assert!(e.contains(&format!("process {}", std::process::id())), "{e}");
    }
}
