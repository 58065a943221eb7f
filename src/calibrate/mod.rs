//! `reflectrig calibrate`'s measurements: light directions from a mirror sphere's
//! highlights ([`mirror_sphere`]), the brace and turntable fitted to them ([`brace`]), and
//! the lights' irradiance and colour from a grey target ([`grey_target`]).

pub mod brace;
pub mod grey_target;
pub mod mirror_sphere;
