//! An ordinary serial client for the tests: opens a pty path as any program would.

#![allow(dead_code)]

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use nix::poll::{poll, PollFd, PollFlags, PollTimeout};

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

pub fn sim_small_text() -> String {
    std::fs::read_to_string(repo().join("rig-configs/sim-small.toml")).unwrap()
}

pub struct Client {
    file: File,
    pending: Vec<u8>,
}

impl Client {
    pub fn open(path: &Path) -> Client {
        let file = std::fs::OpenOptions::new().read(true).write(true).open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        Client { file, pending: Vec::new() }
    }

    pub fn send(&mut self, bytes: &[u8]) {
        self.file.write_all(bytes).unwrap();
    }

    /// Whatever arrives within `timeout`, then nothing more for 50 ms.
    pub fn read_for(&mut self, timeout: Duration) -> Vec<u8> {
        let deadline = Instant::now() + timeout;
        let mut out = std::mem::take(&mut self.pending);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let wait = if out.is_empty() { left } else { left.min(Duration::from_millis(50)) };
            if !self.wait_readable(wait) {
                return out;
            }
            let mut buf = [0u8; 256];
            match self.file.read(&mut buf) {
                Ok(0) | Err(_) => return out,
                Ok(n) => out.extend_from_slice(&buf[..n]),
            }
        }
    }

    fn wait_readable(&self, wait: Duration) -> bool {
        let mut fds = [PollFd::new(self.file.as_fd(), PollFlags::POLLIN)];
        let ms = wait.as_millis().min(60_000) as u16;
        matches!(poll(&mut fds, PollTimeout::from(ms)), Ok(n) if n > 0)
    }

    /// The next line (without its terminator) that arrives within `timeout`.
    pub fn read_line(&mut self, timeout: Duration) -> Option<String> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(p) = self.pending.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = self.pending.drain(..=p).collect();
                return Some(String::from_utf8_lossy(&line).trim_end_matches(['\r', '\n']).to_string());
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || !self.wait_readable(left) {
                return None;
            }
            let mut buf = [0u8; 256];
            match self.file.read(&mut buf) {
                Ok(0) | Err(_) => return None,
                Ok(n) => self.pending.extend_from_slice(&buf[..n]),
            }
        }
    }

    /// Reads lines until one satisfies `pred`, which it returns.
    pub fn expect(&mut self, timeout: Duration, pred: impl Fn(&str) -> bool) -> String {
        let deadline = Instant::now() + timeout;
        let mut seen = Vec::new();
        while let Some(line) = self.read_line(deadline.saturating_duration_since(Instant::now())) {
            if pred(&line) {
                return line;
            }
            seen.push(line);
        }
        panic!("no matching line within {timeout:?}; saw {seen:?}");
    }

    /// Sends a command line and returns the first non-empty reply line.
    pub fn ask(&mut self, line: &str) -> String {
        self.send(line.as_bytes());
        self.expect(Duration::from_secs(5), |l| !l.is_empty())
    }
}
