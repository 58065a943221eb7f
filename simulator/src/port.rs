//! The devices' serial ports: real pseudo-terminals, so that the controller opens
//! `/dev/pts/N` with its ordinary serial code, exactly as it opens a USB adapter.
//!
//! Each port runs a thread that moves bytes between the pty's master side and the world,
//! and injects the wire's faults: bytes dropped or garbled, replies held back, and a port
//! that vanishes (its pty closed) and comes back as a new one. A stable symlink always
//! points at the port's current pty, as a `/dev/serial/by-id/…` path does.

use std::io;
use std::os::fd::{AsFd, AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use nix::pty::openpty;
use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};

use crate::rng::{key, Rng};
use crate::world::World;

/// Which device a port belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Device {
    Turntable,
    Brace,
}

impl Device {
    pub fn name(self) -> &'static str {
        match self {
            Device::Turntable => "turntable",
            Device::Brace => "brace",
        }
    }
}

struct Pty {
    master: OwnedFd,
    // Held open so the master never sees a hang-up between the controller's opens.
    _slave: OwnedFd,
    path: PathBuf,
}

fn open_pty() -> io::Result<Pty> {
    let pair = openpty(None, None).map_err(io::Error::from)?;
    let mut attrs = tcgetattr(&pair.slave).map_err(io::Error::from)?;
    cfmakeraw(&mut attrs);
    tcsetattr(&pair.slave, SetArg::TCSANOW, &attrs).map_err(io::Error::from)?;
    let path = std::fs::read_link(format!("/proc/self/fd/{}", pair.slave.as_raw_fd()))?;
    Ok(Pty { master: pair.master, _slave: pair.slave, path })
}

/// Points `link` at `target`, replacing what was there in one step.
fn relink(link: &Path, target: &Path) -> io::Result<()> {
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)?;
    std::fs::rename(&tmp, link)
}

/// A running port: its thread, its stable link, and the pty it started on.
pub struct Port {
    pub device: Device,
    /// The pty it opened first (`/dev/pts/N`).
    pub first_path: PathBuf,
    /// A symlink that always points at the current pty.
    pub link: PathBuf,
    thread: Option<JoinHandle<()>>,
}

impl Port {
    pub fn spawn(world: Arc<World>, device: Device, link: PathBuf, stop: Arc<AtomicBool>) -> io::Result<Port> {
        let pty = open_pty()?;
        relink(&link, &pty.path)?;
        let first_path = pty.path.clone();
        let thread_link = link.clone();
        let thread = std::thread::Builder::new().name(format!("sim-{}", device.name())).spawn(move || Wire::new(world, device, thread_link, stop).run(pty))?;
        Ok(Port { device, first_path, link, thread: Some(thread) })
    }

    pub fn join(&mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct Wire {
    world: Arc<World>,
    device: Device,
    link: PathBuf,
    stop: Arc<AtomicBool>,
    bytes_out: u64,
    writes: u64,
    lines_in: u64,
}

impl Wire {
    fn new(world: Arc<World>, device: Device, link: PathBuf, stop: Arc<AtomicBool>) -> Wire {
        Wire { world, device, link, stop, bytes_out: 0, writes: 0, lines_in: 0 }
    }

    fn run(mut self, mut pty: Pty) {
        while !self.stop.load(Ordering::Relaxed) {
            match self.serve(&pty) {
                Ok(()) => return,
                Err(Vanish) => {
                    // Unplugged: the pty and its link go away, then a new one appears.
                    drop(pty);
                    let _ = std::fs::remove_file(&self.link);
                    self.sleep(self.world.config.faults.vanish_s);
                    match self.device {
                        Device::Turntable => self.world.turntable_power_cycle(),
                        Device::Brace => self.world.brace_power_cycle(),
                    }
                    match open_pty().and_then(|p| relink(&self.link, &p.path).map(|()| p)) {
                        Ok(p) => pty = p,
                        Err(_) => return,
                    }
                }
            }
        }
    }

    fn sleep(&self, seconds: f64) {
        let mut left = seconds;
        while left > 0.0 && !self.stop.load(Ordering::Relaxed) {
            let step = left.min(0.02);
            std::thread::sleep(Duration::from_secs_f64(step));
            left -= step;
        }
    }

    /// Moves bytes until told to stop (`Ok`) or until the port vanishes.
    fn serve(&mut self, pty: &Pty) -> Result<(), Vanish> {
        let mut buf = [0u8; 512];
        while !self.stop.load(Ordering::Relaxed) {
            let wait_ms = match self.device {
                Device::Turntable => {
                    let (out, next) = self.world.turntable_poll();
                    self.write(pty, &out);
                    next.map(|t| ((t - self.world.now()) * 1000.0).ceil().clamp(0.0, 20.0) as u16).unwrap_or(20)
                }
                Device::Brace => 20,
            };
            let mut fds = [PollFd::new(pty.master.as_fd(), PollFlags::POLLIN)];
            match poll(&mut fds, PollTimeout::from(wait_ms.max(1))) {
                Ok(0) => continue,
                Ok(_) => {}
                Err(nix::errno::Errno::EINTR) => continue,
                Err(_) => return Ok(()),
            }
            let n = match nix::unistd::read(&pty.master, &mut buf) {
                Ok(n) => n,
                Err(nix::errno::Errno::EAGAIN | nix::errno::Errno::EINTR | nix::errno::Errno::EIO) => {
                    std::thread::sleep(Duration::from_millis(2));
                    continue;
                }
                Err(_) => return Ok(()),
            };
            for &b in &buf[..n] {
                if b == b'\n' {
                    self.lines_in += 1;
                    let faults = &self.world.config.faults;
                    let mine = match faults.vanish_port {
                        crate::config::VanishPort::Turntable => Device::Turntable,
                        crate::config::VanishPort::Brace => Device::Brace,
                    };
                    if self.device == mine && faults.vanish_at_command.contains(&self.lines_in) {
                        return Err(Vanish);
                    }
                }
                let out = match self.device {
                    Device::Turntable => self.world.turntable_feed(&[b]),
                    Device::Brace => self.world.brace_feed(&[b]),
                };
                self.write(pty, &out);
            }
        }
        Ok(())
    }

    /// Writes the firmware's bytes through the wire's faults.
    fn write(&mut self, pty: &Pty, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        let f = &self.world.config.faults;
        let port_id = self.device as u64;
        self.writes += 1;
        if f.delay_rate > 0.0 && Rng::new(key(&[f.seed, port_id, 0xDE1A, self.writes])).uniform() < f.delay_rate {
            self.sleep(f.delay_s);
        }
        let mut out = Vec::with_capacity(bytes.len());
        for &b in bytes {
            self.bytes_out += 1;
            let mut rng = Rng::new(key(&[f.seed, port_id, self.bytes_out]));
            let r = rng.uniform();
            if r < f.drop_rate {
                continue;
            }
            if r < f.drop_rate + f.garble_rate {
                out.push(b ^ (1 + (rng.next_u64() % 255) as u8));
                continue;
            }
            out.push(b);
        }
        let mut rest = &out[..];
        while !rest.is_empty() {
            match nix::unistd::write(&pty.master, rest) {
                Ok(n) => rest = &rest[n..],
                Err(nix::errno::Errno::EAGAIN | nix::errno::Errno::EINTR) => std::thread::sleep(Duration::from_millis(1)),
                Err(_) => return,
            }
        }
    }
}

struct Vanish;
