//! Deliberate crash points and write failures, for the tests that prove a capture
//! survives SIGKILL anywhere and a disk that fails.
//!
//! `REFLECTRIG_KILL_AT=file-write:N` (or `journal-append:N`) makes the process SIGKILL
//! itself halfway through its N-th file write (or journal append), so the tests can hit
//! the two moments that matter exactly, not by luck. `REFLECTRIG_FAIL_WRITE_AT=N` makes
//! the N-th file write fail as a full disk does (ENOSPC). Unset, each costs one load.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    FileWrite,
    JournalAppend,
}

fn target() -> Option<(Kind, u64)> {
    static TARGET: OnceLock<Option<(Kind, u64)>> = OnceLock::new();
    *TARGET.get_or_init(|| {
        let v = std::env::var("REFLECTRIG_KILL_AT").ok()?;
        let (kind, n) = v.split_once(':')?;
        let kind = match kind {
            "file-write" => Kind::FileWrite,
            "journal-append" => Kind::JournalAppend,
            _ => return None,
        };
        Some((kind, n.parse().ok()?))
    })
}

static FILE_WRITES: AtomicU64 = AtomicU64::new(0);
static JOURNAL_APPENDS: AtomicU64 = AtomicU64::new(0);

pub fn reached(kind: Kind) {
    let Some((target_kind, n)) = target() else { return };
    let counter = match kind {
        Kind::FileWrite => &FILE_WRITES,
        Kind::JournalAppend => &JOURNAL_APPENDS,
    };
    let count = counter.fetch_add(1, Ordering::Relaxed) + 1;
    if kind == target_kind && count == n {
        let _ = nix::sys::signal::raise(nix::sys::signal::Signal::SIGKILL);
    }
}

/// Whether this file write is the one that must fail as a full disk does.
pub fn disk_full() -> Option<std::io::Error> {
    static AT: OnceLock<Option<u64>> = OnceLock::new();
    static WRITES: AtomicU64 = AtomicU64::new(0);
    let at = (*AT.get_or_init(|| std::env::var("REFLECTRIG_FAIL_WRITE_AT").ok()?.parse().ok()))?;
    let n = WRITES.fetch_add(1, Ordering::Relaxed) + 1;
    (n == at).then(|| std::io::Error::from_raw_os_error(nix::libc::ENOSPC))
}
