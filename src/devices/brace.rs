//! The light brace drivers: the acknowledged line protocol, and ENTTEC DMX USB Pro.
//!
//! The line protocol answers every command; a reply that does not match the command is a
//! stale one (from a command that timed out) and is skipped. DMX is output only: the
//! widget repeats the last frame forever, so the driver sends a blackout when it starts
//! and whenever it is told to switch off.

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite};

use super::serial::Link;
use super::{Device, DeviceError};

const DEVICE: Device = Device::Brace;

pub struct LineBrace<T> {
    link: Link<T>,
    timeout: Duration,
    lights: u32,
}

impl<T: AsyncRead + AsyncWrite + Unpin> LineBrace<T> {
    pub fn new(io: T, timeout: Duration, lights: u32) -> LineBrace<T> {
        LineBrace { link: Link::new(io, DEVICE), timeout, lights }
    }

    async fn command(&mut self, line: &str, expect: &str) -> Result<(), DeviceError> {
        self.link.send(format!("{line}\n").as_bytes()).await?;
        let deadline = tokio::time::Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let reply = self.link.read_line(left, line).await?;
            if reply == expect {
                return Ok(());
            }
            if reply.starts_with("ERR") {
                return Err(DeviceError::Refused { device: DEVICE, command: line.into(), reply });
            }
        }
    }

    /// Checks that the brace is the one configured, then switches everything off.
    pub async fn start(&mut self) -> Result<(), DeviceError> {
        self.link.drain(Duration::from_millis(10)).await?;
        self.link.send(b"ID?\n").await?;
        let deadline = tokio::time::Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let reply = self.link.read_line(left, "ID?").await?;
            if reply.starts_with("ERR") {
                return Err(DeviceError::Refused { device: DEVICE, command: "ID?".into(), reply });
            }
            if let Some(rest) = reply.strip_prefix("BRACE ") {
                let n: Option<u32> = rest.split_whitespace().next().and_then(|n| n.parse().ok());
                if n != Some(self.lights) {
                    return Err(DeviceError::Mismatch {
                        device: DEVICE,
                        message: format!("it has {} lights ({reply:?}); the config says {}", rest.split_whitespace().next().unwrap_or("?"), self.lights),
                    });
                }
                break;
            }
        }
        self.off().await
    }

    pub async fn set(&mut self, light: u32, level: u8) -> Result<(), DeviceError> {
        self.command(&format!("L {light} {level}"), &format!("OK L {light} {level}")).await
    }

    pub async fn off(&mut self) -> Result<(), DeviceError> {
        self.command("OFF", "OK OFF").await
    }

    pub async fn resync(&mut self) -> Result<(), DeviceError> {
        self.link.drain(Duration::from_millis(50)).await
    }
}

/// An ENTTEC DMX USB Pro "output only send DMX packet" frame (label 6): start code 0,
/// then one channel per light.
pub fn dmx_frame(levels: &[u8]) -> Vec<u8> {
    let len = levels.len() + 1;
    let mut frame = vec![0x7E, 6, (len & 0xFF) as u8, (len >> 8) as u8, 0];
    frame.extend_from_slice(levels);
    frame.push(0xE7);
    frame
}

pub struct DmxBrace<T> {
    link: Link<T>,
    levels: Vec<u8>,
}

impl<T: AsyncRead + AsyncWrite + Unpin> DmxBrace<T> {
    pub fn new(io: T, lights: u32) -> DmxBrace<T> {
        DmxBrace { link: Link::new(io, DEVICE), levels: vec![0; lights as usize] }
    }

    pub async fn start(&mut self) -> Result<(), DeviceError> {
        self.off().await
    }

    pub async fn set(&mut self, light: u32, level: u8) -> Result<(), DeviceError> {
        self.levels[light as usize] = level;
        self.link.send(&dmx_frame(&self.levels)).await
    }

    pub async fn off(&mut self) -> Result<(), DeviceError> {
        self.levels.iter_mut().for_each(|l| *l = 0);
        self.link.send(&dmx_frame(&self.levels)).await
    }
}

/// Either brace, behind one interface.
pub enum Brace<T> {
    Line(LineBrace<T>),
    Dmx(DmxBrace<T>),
}

impl<T: AsyncRead + AsyncWrite + Unpin> Brace<T> {
    pub async fn start(&mut self) -> Result<(), DeviceError> {
        match self {
            Brace::Line(b) => b.start().await,
            Brace::Dmx(b) => b.start().await,
        }
    }

    pub async fn set(&mut self, light: u32, level: u8) -> Result<(), DeviceError> {
        match self {
            Brace::Line(b) => b.set(light, level).await,
            Brace::Dmx(b) => b.set(light, level).await,
        }
    }

    pub async fn off(&mut self) -> Result<(), DeviceError> {
        match self {
            Brace::Line(b) => b.off().await,
            Brace::Dmx(b) => b.off().await,
        }
    }

    pub async fn resync(&mut self) -> Result<(), DeviceError> {
        match self {
            Brace::Line(b) => b.resync().await,
            Brace::Dmx(_) => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};

    #[tokio::test]
    async fn the_line_brace_checks_its_identity_and_skips_stale_replies() {
        let (ours, theirs) = tokio::io::duplex(1024);
        tokio::spawn(async move {
            let (r, mut w) = tokio::io::split(theirs);
            let mut lines = BufReader::new(r).lines();
            while let Ok(Some(l)) = lines.next_line().await {
                let reply = match l.as_str() {
                    "ID?" => "BRACE 40 test".to_string(),
                    "OFF" => "OK OFF".to_string(),
                    // A stale reply first, then the real one.
                    other => format!("OK L 0 0\nOK {}", &other),
                };
                w.write_all(format!("{reply}\n").as_bytes()).await.unwrap();
            }
        });
        let mut brace = LineBrace::new(ours, Duration::from_secs(1), 40);
        brace.start().await.unwrap();
        brace.set(7, 255).await.unwrap();
        brace.off().await.unwrap();
    }

    #[tokio::test]
    async fn a_brace_with_another_light_count_is_refused() {
        let (ours, theirs) = tokio::io::duplex(1024);
        tokio::spawn(async move {
            let (r, mut w) = tokio::io::split(theirs);
            let mut lines = BufReader::new(r).lines();
            while let Ok(Some(_)) = lines.next_line().await {
                w.write_all(b"BRACE 20 test\n").await.unwrap();
            }
        });
        let err = LineBrace::new(ours, Duration::from_secs(1), 40).start().await.unwrap_err();
        assert!(err.to_string().contains("20 lights"), "{err}");
    }

    #[tokio::test]
    async fn the_dmx_brace_sends_a_blackout_first_and_whole_frames_after() {
        let (ours, mut theirs) = tokio::io::duplex(1024);
        let mut brace = DmxBrace::new(ours, 3);
        brace.start().await.unwrap();
        brace.set(1, 200).await.unwrap();
        let mut got = vec![0u8; 18];
        theirs.read_exact(&mut got).await.unwrap();
        assert_eq!(&got[..9], &[0x7E, 6, 4, 0, 0, 0, 0, 0, 0xE7]);
        assert_eq!(&got[9..], &[0x7E, 6, 4, 0, 0, 0, 200, 0, 0xE7]);
    }
}
