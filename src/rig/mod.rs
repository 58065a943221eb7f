//! The rig model: its validated config, the direction set it lights the object from, and
//! the time its hardware takes.

pub mod calibration;
pub mod config;
pub mod config_error;
pub mod geometry;
pub mod timing;

pub use config::{CameraBackend, ImageFormat, RigConfig};
pub use config_error::ConfigError;
pub use geometry::DirectionSet;
