//! A capture session (DESIGN.md): the HDR merge, adaptive bracketing, the engine that
//! drives the rig through the dataset's plan, and the dry run on the simulated rig. What
//! the session writes is the `dataset` module's.

pub mod bracketing;
pub mod demosaic;
pub mod develop;
#[cfg(feature = "simulated-rig")]
pub mod dry_run;
pub mod engine;
pub mod hdr;
