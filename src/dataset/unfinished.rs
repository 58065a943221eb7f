//! Outputs being written under a temporary name, known to the whole program, so that a
//! signal that ends it (SIGINT; SIGTERM, which Slurm sends at a job's time limit and on
//! `scancel` before it kills) removes them instead of leaving a field-sized temporary
//! behind. A writer holds an [`Unfinished`] for its temporary while it writes; the
//! binary's signal watcher calls [`remove_all`], then exits.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

static IN_PROGRESS: Mutex<BTreeMap<u64, PathBuf>> = Mutex::new(BTreeMap::new());
static NEXT: AtomicU64 = AtomicU64::new(0);

fn in_progress() -> MutexGuard<'static, BTreeMap<u64, PathBuf>> {
    // A panic elsewhere while the map was held leaves it whole: it is only inserted into
    // and removed from.
    IN_PROGRESS.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A temporary file or folder being written; dropping this says it is no longer (renamed
/// into place, or removed by its writer).
#[derive(Debug)]
pub struct Unfinished {
    id: u64,
}

impl Unfinished {
    pub fn register(path: &Path) -> Unfinished {
        let id = NEXT.fetch_add(1, Ordering::Relaxed);
        in_progress().insert(id, path.to_path_buf());
        Unfinished { id }
    }
}

impl Drop for Unfinished {
    fn drop(&mut self) {
        in_progress().remove(&self.id);
    }
}

/// Removes every registered temporary that still exists, and returns those removed. The
/// caller is about to end the process: a writer that renames its temporary meanwhile
/// either did so first (its output is whole) or finds it gone (and fails).
pub fn remove_all() -> Vec<PathBuf> {
    let held = std::mem::take(&mut *in_progress());
    held.into_values().filter(|path| if path.is_dir() { remove_folder(path) } else { std::fs::remove_file(path).is_ok() }).collect()
}

/// Removes a folder that other threads may still be writing into: renamed first, so that
/// they can no longer make files in it (they name it by its path), then removed.
fn remove_folder(path: &Path) -> bool {
    let mut aside = path.as_os_str().to_owned();
    aside.push(".removing");
    let aside = PathBuf::from(aside);
    if std::fs::rename(path, &aside).is_err() {
        return false;
    }
    // A file whose creation was under way at the rename may still appear.
    (0..3).any(|_| std::fs::remove_dir_all(&aside).is_ok())
}
