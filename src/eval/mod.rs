//! Measuring the processing against what was captured: E_avg of each reconstruction
//! method (paper eq. 3) per pixel class, the reports and charts of `eval`, and the
//! reconstructed functions of single pixels that `inspect` draws.

pub mod chart;
pub mod compression;
pub mod e_avg;
pub mod inspect;
