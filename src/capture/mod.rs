//! A capture session and the dataset it writes (DESIGN.md, dataset): the plan, the HDR
//! merge, crash-safe files and journal, the engine that drives the rig, and the dry run
//! on the simulated rig.

pub mod bracketing;
pub mod dataset;
pub mod dry_run;
pub mod engine;
pub mod hdr;
pub mod import;
pub mod journal;
pub mod kill_point;
pub mod plan;
pub mod read;
