//! The firmware of the rig's two serial devices, as pure state machines.

pub mod brace;
pub mod grbl;
