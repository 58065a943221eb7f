//! reflectrig-core: what the controller and the simulated rig both need, and nothing of
//! either. Directions and their parameterisations (`sphere`), incident lighting and the
//! rules that integrate it over a grid (`lighting`), linear image files (`image_io`),
//! colour spaces (`colour`: the camera's matrices meet the scene's linear RGB there), and
//! bounded reading of the text files users name (`text`).
//!
//! The controller depends on this crate and, for dry runs only, on the simulator; the
//! simulator depends on this crate alone. So a rule that both sides must apply alike (a
//! sliver's edge, a cell's solid angle, an environment map's lookup) is written once, here.

pub mod colour;
pub mod image_io;
pub mod lighting;
pub mod sphere;
pub mod text;
