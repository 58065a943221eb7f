//! A serial link: bytes out, lines in, with timeouts. Reading is cancel-safe (bytes are
//! kept in our own buffer), so a timeout never loses the start of a reply.

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

use super::{Device, DeviceError};

/// Any byte stream a device can sit behind: a serial port, a pty, an in-memory duplex.
pub trait Port: AsyncRead + AsyncWrite + Unpin + Send {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send> Port for T {}

pub type BoxPort = Box<dyn Port>;

/// Opens a serial port (or a pty) for a device.
pub fn open(device: Device, path: &str, baud: u32) -> Result<BoxPort, DeviceError> {
    use std::os::unix::fs::FileTypeExt;
    use tokio_serial::SerialPortBuilderExt;
    // A path that is there but no device will never open: said now, not after retries.
    if let Ok(m) = std::fs::metadata(path) {
        let what = if m.is_dir() {
            Some("a folder")
        } else if m.is_file() {
            Some("a regular file")
        } else if !m.file_type().is_char_device() {
            Some("a special file but no character device")
        } else {
            None
        };
        if let Some(what) = what {
            return Err(DeviceError::NotAPort { device, path: path.to_string(), what });
        }
    }
    let stream = tokio_serial::new(path, baud).timeout(Duration::from_millis(100)).open_native_async().map_err(|e| DeviceError::Open {
        device,
        path: path.to_string(),
        source: std::io::Error::other(e),
    })?;
    Ok(Box::new(stream))
}

/// A port that is not connected: every read and write fails. It stands in for a device's
/// connection while the device is reopened, because a serial port opens exclusively and
/// the old connection must be let go of before the new one can be had.
pub fn disconnected() -> BoxPort {
    Box::new(Disconnected)
}

struct Disconnected;

fn not_connected() -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::NotConnected, "the port is being reopened")
}

impl AsyncRead for Disconnected {
    fn poll_read(self: std::pin::Pin<&mut Self>, _: &mut std::task::Context<'_>, _: &mut tokio::io::ReadBuf<'_>) -> std::task::Poll<std::io::Result<()>> {
        std::task::Poll::Ready(Err(not_connected()))
    }
}

impl AsyncWrite for Disconnected {
    fn poll_write(self: std::pin::Pin<&mut Self>, _: &mut std::task::Context<'_>, _: &[u8]) -> std::task::Poll<std::io::Result<usize>> {
        std::task::Poll::Ready(Err(not_connected()))
    }

    fn poll_flush(self: std::pin::Pin<&mut Self>, _: &mut std::task::Context<'_>) -> std::task::Poll<std::io::Result<()>> {
        std::task::Poll::Ready(Err(not_connected()))
    }

    fn poll_shutdown(self: std::pin::Pin<&mut Self>, _: &mut std::task::Context<'_>) -> std::task::Poll<std::io::Result<()>> {
        std::task::Poll::Ready(Ok(()))
    }
}

pub struct Link<T> {
    io: T,
    buf: Vec<u8>,
    pub device: Device,
}

impl<T: AsyncRead + AsyncWrite + Unpin> Link<T> {
    pub fn new(io: T, device: Device) -> Link<T> {
        Link { io, buf: Vec::new(), device }
    }

    fn lost(&self, source: std::io::Error) -> DeviceError {
        DeviceError::PortLost { device: self.device, source }
    }

    pub async fn send(&mut self, bytes: &[u8]) -> Result<(), DeviceError> {
        self.io.write_all(bytes).await.map_err(|e| self.lost(e))?;
        self.io.flush().await.map_err(|e| self.lost(e))
    }

    /// The next line, without `\r` or `\n`; empty lines are skipped. `command` names
    /// what was waited for in a timeout error.
    pub async fn read_line(&mut self, timeout: Duration, command: &str) -> Result<String, DeviceError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            while let Some(p) = self.buf.iter().position(|&b| b == b'\n') {
                let raw: Vec<u8> = self.buf.drain(..=p).collect();
                let line = String::from_utf8_lossy(&raw).trim_matches(['\r', '\n', '\0']).to_string();
                if !line.is_empty() {
                    return Ok(line);
                }
            }
            let mut chunk = [0u8; 256];
            match tokio::time::timeout_at(deadline, self.io.read(&mut chunk)).await {
                Err(_) => return Err(DeviceError::Timeout { device: self.device, command: command.to_string(), timeout }),
                Ok(Ok(0)) => return Err(self.lost(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "port closed"))),
                Ok(Ok(n)) => self.buf.extend_from_slice(&chunk[..n]),
                Ok(Err(e)) => return Err(self.lost(e)),
            }
        }
    }

    /// Reads and throws away whatever arrives until the line is quiet for `quiet`: stale
    /// replies of an earlier, timed-out command must not answer the next one.
    pub async fn drain(&mut self, quiet: Duration) -> Result<(), DeviceError> {
        self.buf.clear();
        let mut chunk = [0u8; 256];
        loop {
            match tokio::time::timeout(quiet, self.io.read(&mut chunk)).await {
                Err(_) => return Ok(()),
                Ok(Ok(0)) => return Err(self.lost(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "port closed"))),
                Ok(Ok(_)) => {}
                Ok(Err(e)) => return Err(self.lost(e)),
            }
        }
    }
}
