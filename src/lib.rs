//! reflectrig: the controller of an image-based-relighting acquisition rig and the
//! processing that turns its captures into relightable objects. docs/ARCHITECTURE.md
//! describes the layers; in short, bottom up:
//!
//! - `reflectrig-core` (its own crate): directions, the lat-long grid, lighting, images.
//! - `rig` (the validated config and its geometry), `devices` (serial drivers, cameras),
//!   `dataset` (the files a capture writes and processing reads).
//! - `capture` (the engine that drives the rig), `calibrate`, `recon`, `wavelet`, `field`, `relight`,
//!   `eval`, `export`: the capabilities, each knowing only the layers below.
//! - `jobs`: what a user asks for, as typed specs and reports; `daemon`: the control API,
//!   which runs the capture job.
//!
//! The command line lives in the binary (`src/main.rs`, `src/cli/`), not here.

pub mod calibrate;
pub mod capture;
pub mod daemon;
pub mod dataset;
pub mod devices;
pub mod eval;
pub mod export;
pub mod field;
pub mod jobs;
pub mod recon;
pub mod relight;
pub mod rig;
pub mod view;
pub mod wavelet;
