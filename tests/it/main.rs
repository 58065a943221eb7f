//! The integration tests, one module per area, in one test binary: it links once instead
//! of once per file, and the test threads overlap tests of different areas (a Slurm job's
//! or a browser's wait beside a capture's computing). `tests/fuzz.rs` stays a binary of its
//! own: its counting global allocator must see only its own tests' allocations.
//!
//! One area: `cargo test --release --features reflectrig/fault-injection --test it capture::`.

#[path = "../common/mod.rs"]
mod common;

mod architecture;
mod calibrate;
mod capture;
mod compression;
mod daemon;
mod export;
mod gphoto2;
mod hardening;
mod import;
mod process;
mod raw;
mod recon;
mod rig_configs;
mod slurm;
mod stability;
mod tradeoff;
mod view;
