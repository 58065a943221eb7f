//! reflectrig-sim: the simulated rig's physical world and firmware. It depends on nothing
//! of the controller: it reads the parts of a rig config it needs with types of its own.

pub mod config;
