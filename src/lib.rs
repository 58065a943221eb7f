//! reflectrig: the controller of an image-based-relighting acquisition rig and the
//! processing that turns its captures into relightable objects (DESIGN.md).

pub mod capture;
pub mod cli;
pub mod daemon;
pub mod devices;
pub mod eval;
pub mod export;
pub mod field;
pub mod rig;
pub mod recon;
pub mod relight;
pub mod sphere;
pub mod wavelet;
