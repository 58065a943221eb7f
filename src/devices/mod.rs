//! The rig's devices as the controller sees them: a serial link with timeouts and line
//! framing, the GRBL turntable, the light brace (line protocol or ENTTEC DMX), and the
//! camera. Drivers take any `AsyncRead + AsyncWrite`, so tests drive them over an
//! in-memory duplex or a pty exactly as the rig drives them over USB.

pub mod brace;
pub mod camera;
pub mod error;
pub mod gphoto2;
pub mod grbl;
pub mod raw;
pub mod serial;

pub use error::{Device, DeviceError};
