//! Measuring the processing against what was captured: E_avg of each reconstruction
//! method (paper eq. 3) per pixel class, the reports and charts of `eval`, and the
//! reconstructed functions of single pixels that `inspect` draws, and the arithmetic of
//! the compression and trade-off studies.

pub mod chart;
pub mod compression;
pub mod e_avg;
pub mod inspect;
pub mod lobes;
pub mod model_map;
pub mod tradeoff;
