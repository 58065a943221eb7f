//! reflectrig-sim: the simulated rig's physical world and firmware. It depends on nothing
//! of the controller: it reads the parts of a rig config it needs with types of its own.
//!
//! Layers, bottom up: `brdf` and `scene` (what stands on the table), `optics` (light
//! transport), `sensor`, `truth` (noise-free ground truth), `firmware` (pure protocol
//! state machines), `world` (all of it on one clock), `port` and `camera_socket` (the
//! world's wires), `serve` (the running world).

pub mod brdf;
pub mod camera_socket;
pub mod config;
pub mod dng;
pub mod firmware;
pub mod optics;
pub mod output;
pub mod port;
pub mod rng;
pub mod scene;
pub mod sensor;
pub mod serve;
pub mod truth;
pub mod world;
