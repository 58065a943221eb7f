//! Deliberate crash points and write failures, for the tests that prove a capture
//! survives SIGKILL anywhere and a disk that fails. Only in a build with the
//! `fault-injection` feature (the test script's); any other build writes each file and
//! journal line in one piece and reads no environment variable for it.
//!
//! `REFLECTRIG_KILL_AT=file-write:N` (or `journal-append:N`) makes the process SIGKILL
//! itself halfway through its N-th file write (or journal append), so the tests can hit
//! the two moments that matter exactly, not by luck; `REFLECTRIG_KILL_AT=replace:N`, once
//! its N-th replaced output folder is put aside and the new one is in place.
//! `REFLECTRIG_FAIL_WRITE_AT=N` makes the N-th file write fail as a full disk does
//! (ENOSPC). `REFLECTRIG_PANIC_AT=writer:N` makes the dataset writer panic before its
//! N-th sample, as a bug in the merge would.

use std::io::Write;

/// The moments a crash point can interrupt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    FileWrite,
    JournalAppend,
    /// An output folder replaced (`export --force`), between putting the new one in place
    /// and removing the old one.
    Replace,
}

/// Writes `bytes` to `out`: in one piece, or with the fault-injection feature in two
/// halves with the crash point (and, for files, the injected full disk) between them.
pub fn write_all(out: &mut impl Write, bytes: &[u8], kind: Kind) -> std::io::Result<()> {
    #[cfg(feature = "fault-injection")]
    {
        let half = bytes.len() / 2;
        out.write_all(&bytes[..half])?;
        injected::reached(kind);
        if kind == Kind::FileWrite {
            if let Some(e) = injected::disk_full() {
                return Err(e);
            }
        }
        out.write_all(&bytes[half..])
    }
    #[cfg(not(feature = "fault-injection"))]
    {
        let _ = kind;
        out.write_all(bytes)
    }
}

/// Called once a replaced output folder is put aside and its replacement is in place:
/// the crash point `replace:N`.
pub fn replaced() {
    #[cfg(feature = "fault-injection")]
    injected::reached(Kind::Replace);
}

/// Called by the dataset writer before each sample it merges: panics at the one the
/// fault-injection feature was told to.
pub fn writer_sample() {
    #[cfg(feature = "fault-injection")]
    injected::writer_sample();
}

#[cfg(feature = "fault-injection")]
mod injected {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::OnceLock;

    use super::Kind;

    fn target() -> Option<(Kind, u64)> {
        static TARGET: OnceLock<Option<(Kind, u64)>> = OnceLock::new();
        *TARGET.get_or_init(|| {
            let v = std::env::var("REFLECTRIG_KILL_AT").ok()?;
            let (kind, n) = v.split_once(':')?;
            let kind = match kind {
                "file-write" => Kind::FileWrite,
                "journal-append" => Kind::JournalAppend,
                "replace" => Kind::Replace,
                _ => return None,
            };
            Some((kind, n.parse().ok()?))
        })
    }

    static FILE_WRITES: AtomicU64 = AtomicU64::new(0);
    static JOURNAL_APPENDS: AtomicU64 = AtomicU64::new(0);
    static REPLACES: AtomicU64 = AtomicU64::new(0);

    pub fn reached(kind: Kind) {
        let Some((target_kind, n)) = target() else { return };
        let counter = match kind {
            Kind::FileWrite => &FILE_WRITES,
            Kind::JournalAppend => &JOURNAL_APPENDS,
            Kind::Replace => &REPLACES,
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

    pub fn writer_sample() {
        static AT: OnceLock<Option<u64>> = OnceLock::new();
        static SAMPLES: AtomicU64 = AtomicU64::new(0);
        let at = *AT.get_or_init(|| std::env::var("REFLECTRIG_PANIC_AT").ok()?.strip_prefix("writer:")?.parse().ok());
        let n = SAMPLES.fetch_add(1, Ordering::Relaxed) + 1;
        if at == Some(n) {
            panic!("injected: the dataset writer panics before its sample {n}");
        }
    }
}
