//! The studies: measurements that compare the project's choices against each other and
//! against ground truth, each returning its figures as a typed report.
//!
//! - `bracketing`: adaptive against full bracketing on the simulated rig.
//! - `compression`: errors, sizes and relighting time per basis and selection rule.
//! - `tradeoff`: the whole chain, capture subset × method × basis × rule, with its fronts.
//! - `auto`: `--method auto` against `--method mba`, each through `process` itself.
//! - `lobes`: the relit sliver with and without specular lobes, against the ground truth.

pub mod auto;
#[cfg(feature = "simulated-rig")]
pub mod bracketing;
pub mod compression;
pub mod lobes;
pub mod tradeoff;

/// Object pixels that `study tradeoff` and `study lobes` reconstruct, compress and relight
/// at a time by default: one field tile, whose R on the grid is 0.2 GB. (`study
/// compression` takes two, [`crate::eval::compression::CHUNK_PIXELS`], since it relights
/// from a mapped field a tile per core.)
pub const CHUNK_PIXELS: usize = crate::dataset::read::TILE_PIXELS;
