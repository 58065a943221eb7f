//! What can go wrong with a device, so that the engine can tell a retry from a re-home
//! from a pause.

use std::time::Duration;

/// The devices of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Device {
    /// The GRBL controller that turns the table.
    Turntable,
    /// The light brace's controller.
    Brace,
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Device::Turntable => "turntable",
            Device::Brace => "brace",
        })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// The port could not be opened (wrong path, unplugged, in use).
    #[error("{device}: cannot open {path}: {source}")]
    Open {
        device: Device,
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// What the config names as the port is a file, a folder or another non-device: no
    /// retry opens it.
    #[error("{device}: {path} is {what}, not a serial port")]
    NotAPort { device: Device, path: String, what: &'static str },
    /// The port failed or closed under us: the device was probably unplugged.
    #[error("{device}: port lost: {source}")]
    PortLost {
        device: Device,
        #[source]
        source: std::io::Error,
    },
    /// No recognisable reply within the timeout (lost, garbled or late bytes).
    #[error("{device}: no reply to {command} within {timeout:?}")]
    Timeout { device: Device, command: String, timeout: Duration },
    /// The device answered with an error.
    #[error("{device}: {command} was refused: {reply}")]
    Refused { device: Device, command: String, reply: String },
    /// The turntable's controller reset (banner seen): its position is lost.
    #[error("turntable: the controller reset; its position is lost")]
    Reset,
    /// GRBL raised an alarm: motion stopped, the position is no longer trusted.
    #[error("turntable: ALARM:{0}")]
    Alarm(u32),
    /// The turntable stopped somewhere other than where it was sent.
    #[error("turntable: at {found:.3}° after a move to {target:.3}°")]
    Position { target: f64, found: f64 },
    /// The device is not the one the config describes.
    #[error("{device}: {message}")]
    Mismatch { device: Device, message: String },
}

impl DeviceError {
    /// Whether the position of the turntable must be re-established before going on.
    pub fn loses_position(&self) -> bool {
        matches!(self, DeviceError::Reset | DeviceError::Alarm(_) | DeviceError::Position { .. })
    }

    /// Whether the port itself must be reopened.
    pub fn needs_reopen(&self) -> bool {
        matches!(self, DeviceError::PortLost { .. } | DeviceError::Open { .. })
    }

    /// The device the error is of.
    pub fn device(&self) -> Device {
        match self {
            DeviceError::Open { device, .. }
            | DeviceError::NotAPort { device, .. }
            | DeviceError::PortLost { device, .. }
            | DeviceError::Timeout { device, .. }
            | DeviceError::Refused { device, .. }
            | DeviceError::Mismatch { device, .. } => *device,
            DeviceError::Reset | DeviceError::Alarm(_) | DeviceError::Position { .. } => Device::Turntable,
        }
    }
}
