//! The turntable driver for GRBL 1.1 (rotary axis as X, in degrees).
//!
//! Every command waits for its own `ok` or `error:N`; pushed lines (`[MSG:…]`, status
//! reports, anything unknown) are skipped, as GRBL's own senders do. An `ALARM:N` or a
//! banner in the middle of anything is reported as such, because both mean the position
//! can no longer be trusted. A move is done when `G4 P0.01` has answered `ok` and a status
//! report says `Idle` at the target.

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite};

use super::serial::Link;
use super::{Device, DeviceError};
use crate::rig::config::TurntableStartup;

const DEVICE: Device = Device::Turntable;
/// How close the reported position must come to the target, in degrees.
pub const POSITION_TOLERANCE_DEG: f64 = 0.01;

/// GRBL 1.1's machine states, as its status reports name them (a substate such as
/// `Hold:0` reports as its state).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MachineState {
    Idle,
    Run,
    Hold,
    Jog,
    Alarm,
    Door,
    Check,
    Home,
    Sleep,
}

impl std::str::FromStr for MachineState {
    type Err = ();

    fn from_str(s: &str) -> Result<MachineState, ()> {
        Ok(match s {
            "Idle" => MachineState::Idle,
            "Run" => MachineState::Run,
            "Hold" => MachineState::Hold,
            "Jog" => MachineState::Jog,
            "Alarm" => MachineState::Alarm,
            "Door" => MachineState::Door,
            "Check" => MachineState::Check,
            "Home" => MachineState::Home,
            "Sleep" => MachineState::Sleep,
            _ => return Err(()),
        })
    }
}

/// A parsed status report: `<Idle|MPos:90.000,0.000,0.000|FS:0,0>`.
#[derive(Debug, Clone, PartialEq)]
pub struct Status {
    pub state: MachineState,
    pub x: f64,
}

/// Parses a status report; `None` for anything else (or a garbled one).
pub fn parse_status(line: &str) -> Option<Status> {
    let inner = line.strip_prefix('<')?.strip_suffix('>')?;
    let mut fields = inner.split('|');
    let state: MachineState = fields.next()?.split(':').next()?.parse().ok()?;
    let x = fields.find_map(|f| f.strip_prefix("MPos:"))?.split(',').next()?.parse().ok()?;
    Some(Status { state, x })
}

pub struct Grbl<T> {
    link: Link<T>,
    reply_timeout: Duration,
    move_timeout: Duration,
    startup: TurntableStartup,
}

impl<T: AsyncRead + AsyncWrite + Unpin> Grbl<T> {
    pub fn new(io: T, reply_timeout: Duration, move_timeout: Duration, startup: TurntableStartup) -> Grbl<T> {
        Grbl { link: Link::new(io, DEVICE), reply_timeout, move_timeout, startup }
    }

    /// Brings the controller to a known state: soft reset, wait for the banner, then home
    /// (`$H`) or unlock (`$X`) as the config says. After this the position is known.
    pub async fn start(&mut self) -> Result<(), DeviceError> {
        match self.startup {
            TurntableStartup::Home => self.reset_then("$H", self.move_timeout).await,
            TurntableStartup::Unlock => self.reset_then("$X", self.reply_timeout).await,
        }
    }

    /// Re-establishes the position after a reset or an alarm: always homes, whatever the
    /// startup, because a lost position can only be found again from the switches.
    pub async fn rehome(&mut self) -> Result<(), DeviceError> {
        self.reset_then("$H", self.move_timeout).await
    }

    /// Soft reset, banner, then `line`. Opening a port can reboot the controller too (an
    /// Arduino resets on DTR), so a banner that interrupts `line` only means it is sent again.
    async fn reset_then(&mut self, line: &str, timeout: Duration) -> Result<(), DeviceError> {
        self.link.drain(Duration::from_millis(20)).await?;
        self.link.send(&[0x18]).await?;
        let deadline = tokio::time::Instant::now() + self.reply_timeout * 2;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            if self.link.read_line(left, "soft reset (waiting for the GRBL banner)").await?.starts_with("Grbl 1.1") {
                break;
            }
        }
        let mut result = Err(DeviceError::Reset);
        for _ in 0..3 {
            result = self.command(line, timeout).await;
            if !matches!(result, Err(DeviceError::Reset)) {
                break;
            }
        }
        result
    }

    /// Sends one line and waits for its `ok`.
    pub async fn command(&mut self, line: &str, timeout: Duration) -> Result<(), DeviceError> {
        self.link.send(format!("{line}\n").as_bytes()).await?;
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let reply = self.link.read_line(left, line).await?;
            if reply == "ok" {
                return Ok(());
            }
            if let Some(code) = reply.strip_prefix("error:") {
                return Err(DeviceError::Refused { device: DEVICE, command: line.into(), reply: format!("error:{code}") });
            }
            check_push(&reply)?;
        }
    }

    /// Asks for a status report.
    pub async fn status(&mut self) -> Result<Status, DeviceError> {
        self.link.send(b"?").await?;
        let deadline = tokio::time::Instant::now() + self.reply_timeout;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let line = self.link.read_line(left, "? (status report)").await?;
            if let Some(status) = parse_status(&line) {
                return Ok(status);
            }
            check_push(&line)?;
        }
    }

    /// Moves to an absolute angle and returns once the table stands there.
    pub async fn move_to(&mut self, deg: f64) -> Result<(), DeviceError> {
        self.command(&format!("G90 G0 X{deg:.3}"), self.reply_timeout).await?;
        self.command("G4 P0.01", self.move_timeout).await?;
        let deadline = tokio::time::Instant::now() + self.move_timeout;
        loop {
            let status = self.status().await?;
            if status.state == MachineState::Alarm {
                return Err(DeviceError::Alarm(0));
            }
            if status.state == MachineState::Idle {
                if (status.x - deg).abs() <= POSITION_TOLERANCE_DEG {
                    return Ok(());
                }
                return Err(DeviceError::Position { target: deg, found: status.x });
            }
            if tokio::time::Instant::now() >= deadline {
                return Err(DeviceError::Timeout { device: DEVICE, command: format!("move to {deg}°"), timeout: self.move_timeout });
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Drops whatever stale bytes wait on the line (after a timeout).
    pub async fn resync(&mut self) -> Result<(), DeviceError> {
        self.link.drain(Duration::from_millis(50)).await
    }
}

/// A line GRBL pushes on its own: alarms and banners mean the position is gone; anything
/// else (messages, reports, unknown lines) is skipped.
fn check_push(line: &str) -> Result<(), DeviceError> {
    if let Some(code) = line.strip_prefix("ALARM:") {
        return Err(DeviceError::Alarm(code.trim().parse().unwrap_or(0)));
    }
    if line.starts_with("Grbl ") {
        return Err(DeviceError::Reset);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    #[test]
    fn status_reports_parse_whatever_optional_fields_they_carry() {
        let s = parse_status("<Idle|MPos:90.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>").unwrap();
        assert_eq!((s.state, s.x), (MachineState::Idle, 90.0));
        let s = parse_status("<Hold:0|MPos:-1.500,0.000,0.000|Bf:15,128|FS:0,0|Pn:X|Ov:100,100,100>").unwrap();
        assert_eq!((s.state, s.x), (MachineState::Hold, -1.5));
        assert!(parse_status("<Idle|MPos:9x.000,0,0>").is_none());
        assert!(parse_status("<Idl|MPos:1,0,0>").is_none());
        assert!(parse_status("ok").is_none());
    }

    /// A scripted GRBL on the far end of a duplex: answers each line from a script.
    async fn scripted(script: Vec<(&'static str, &'static str)>) -> Grbl<tokio::io::DuplexStream> {
        let (ours, mut theirs) = tokio::io::duplex(4096);
        tokio::spawn(async move {
            let mut buf = Vec::new();
            let mut script = script.into_iter();
            let mut byte = [0u8; 1];
            while theirs.read_exact(&mut byte).await.is_ok() {
                buf.push(byte[0]);
                let complete = byte[0] == b'\n' || byte[0] == b'?' || byte[0] == 0x18;
                if !complete {
                    continue;
                }
                let got = String::from_utf8_lossy(&buf).to_string();
                buf.clear();
                let Some((expect, reply)) = script.next() else { return };
                assert_eq!(got.trim_end_matches('\n'), expect);
                theirs.write_all(reply.as_bytes()).await.unwrap();
            }
        });
        Grbl::new(ours, Duration::from_millis(500), Duration::from_secs(2), TurntableStartup::Home)
    }

    #[tokio::test]
    async fn start_resets_waits_for_the_banner_and_homes() {
        let mut g = scripted(vec![("\u{18}", "junk\r\n\r\nGrbl 1.1h ['$' for help]\r\n"), ("$H", "[MSG:Homing]\r\nok\r\n")]).await;
        g.start().await.unwrap();
    }

    #[tokio::test]
    async fn a_move_waits_for_g4_and_an_idle_report_at_the_target() {
        let mut g = scripted(vec![
            ("G90 G0 X5.625", "ok\r\n"),
            ("G4 P0.01", "<Run|MPos:3.000,0.000,0.000|FS:1800,0>\r\nok\r\n"),
            ("?", "<Idle|MPos:5.625,0.000,0.000|FS:0,0|Ov:100,100,100>\r\n"),
        ])
        .await;
        g.move_to(5.625).await.unwrap();
    }

    #[tokio::test]
    async fn an_alarm_or_a_banner_mid_move_means_the_position_is_lost() {
        let mut g = scripted(vec![("G90 G0 X10.000", "ok\r\n"), ("G4 P0.01", "ALARM:1\r\n")]).await;
        assert!(matches!(g.move_to(10.0).await, Err(DeviceError::Alarm(1))));
        let mut g = scripted(vec![("G90 G0 X10.000", "\r\nGrbl 1.1h ['$' for help]\r\n")]).await;
        let err = g.move_to(10.0).await.unwrap_err();
        assert!(matches!(err, DeviceError::Reset) && err.loses_position());
    }

    #[tokio::test]
    async fn a_wrong_position_and_an_error_reply_are_reported() {
        let mut g = scripted(vec![("G90 G0 X10.000", "ok\r\n"), ("G4 P0.01", "ok\r\n"), ("?", "<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n")]).await;
        assert!(matches!(g.move_to(10.0).await, Err(DeviceError::Position { .. })));
        let mut g = scripted(vec![("G90 G0 X10.000", "error:9\r\n")]).await;
        assert!(matches!(g.move_to(10.0).await, Err(DeviceError::Refused { .. })));
    }

    #[tokio::test(start_paused = true)]
    async fn silence_is_a_timeout() {
        let mut g = scripted(vec![("G90 G0 X10.000", "o")]).await;
        assert!(matches!(g.move_to(10.0).await, Err(DeviceError::Timeout { .. })));
    }
}
