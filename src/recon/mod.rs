//! Reconstruction of each pixel's reflectance function R(ω) from its samples, by every
//! method of the paper (§4), one file each.
//!
//! A method is a [`Reconstruction`]: given the sample directions and where R is wanted
//! (the lat-long grid, or scattered directions such as the captured ones for E_avg), it
//! builds an [`Operator`], the same linear map for every pixel. [`tile`] applies it to
//! many pixels at once and falls back to a per-pixel operator only for pixels that have
//! samples of their own to leave out.

pub mod auto;
pub mod hsh;
pub mod idw;
pub mod linalg;
pub mod linear;
pub mod lobe;
pub mod mba;
pub mod operator;
pub mod ptm;
pub mod sh;
pub mod tile;
pub mod wavelet;
pub mod zoh;

pub use operator::Operator;

use reflectrig_core::sphere::{CameraFrame, LatLong};

/// Where R is evaluated.
#[derive(Debug, Clone)]
pub enum Target {
    /// Every cell centre of a lat-long grid, row-major (the grid of compression and
    /// relighting).
    Grid(LatLong),
    /// Scattered unit directions, in order.
    Points(Vec<[f64; 3]>),
}

impl Target {
    pub fn len(&self) -> usize {
        match self {
            Target::Grid(g) => g.len(),
            Target::Points(p) => p.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The target's directions, in output order.
    pub fn directions(&self) -> Vec<[f64; 3]> {
        match self {
            Target::Grid(g) => (0..g.rows).flat_map(|r| (0..g.cols).map(move |c| g.direction(r, c))).collect(),
            Target::Points(p) => p.clone(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReconError {
    /// The method name is none of the known ones.
    #[error("unknown method `{name}`; the methods are {}", METHOD_NAMES.join(", "))]
    UnknownMethod { name: String },
    /// A known method's parameter (`sh<BANDS>`, `idw<K>`, `auto:<TARGET>`, …) is out of
    /// its range or not a number.
    #[error("method `{name}`: {why}")]
    Parameter { name: String, why: String },
    /// The method needs the rig's regular lattice of directions and this set is not one.
    #[error("{method} needs the rig's regular lattice of directions (evenly spaced azimuths × evenly spaced elevations, every pair present): {why}; use linear or mba for irregular directions")]
    Irregular { method: String, why: String },
    /// Too few samples for the method.
    #[error("{method} needs at least {needed} samples, got {got}")]
    TooFewSamples { method: String, needed: usize, got: usize },
    /// A global fit whose terms the sample directions do not determine: it would amplify
    /// a sample more than [`linalg::MAX_GAIN`] times somewhere on the hemisphere.
    #[error("{method}: these {samples} directions do not determine its terms (the fit would make up to {gain:.0} times a sample's value elsewhere on the hemisphere); use linear or mba, a method with fewer terms, or a regularised one (shN with its default Tikhonov)")]
    Undetermined { method: String, samples: usize, gain: f64 },
    /// A factorisation failed to converge (should not happen on finite input).
    #[error("{method}: {what} did not converge")]
    Factorisation { method: String, what: String },
}

impl ReconError {
    /// Whether the method cannot take these directions (their layout, their number, or
    /// what they determine), as opposed to a failure that would hit any directions: a
    /// caller may fall back to another method or skip this one.
    pub fn cannot_take_directions(&self) -> bool {
        matches!(self, ReconError::Irregular { .. } | ReconError::TooFewSamples { .. } | ReconError::Undetermined { .. })
    }
}

/// The method names `parse` accepts, for help and errors.
pub const METHOD_NAMES: &[&str] = &[
    "zoh",
    "linear",
    "idw",
    "idw<K>",
    "idw-all",
    "ptm",
    "sh<BANDS>",
    "sh<BANDS>:<TIKHONOV>",
    "wavelet53",
    "wavelet97",
    "mba",
    "hsh4",
    "hsh9",
    "auto",
    "auto:<TARGET>",
];

/// The methods `--methods all` runs: the paper's, in its order, then the hemispherical
/// harmonics of the RTI viewers.
pub const ALL: &[&str] = &["zoh", "linear", "idw", "ptm", "sh5", "sh15", "sh25", "wavelet53", "wavelet97", "mba", "hsh4", "hsh9"];

/// One reconstruction method.
pub trait Reconstruction: Send + Sync {
    /// The name it is selected by and reported under (`sh15`, `idw`, …).
    fn name(&self) -> String;
    /// The operator from samples taken at `samples` (unit vectors) to R at `target`.
    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError>;
}

/// A reconstruction method as named on the command line, in `[processing]` and in files
/// (see [`METHOD_NAMES`]): parsed and validated once, then built with
/// [`Method::reconstruction`] wherever it is used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    Zoh,
    Linear,
    /// Inverse distance weighting over the `nearest` samples, or all of them.
    Idw {
        nearest: Option<usize>,
    },
    Ptm,
    /// Spherical harmonics of `bands` bands, Tikhonov-regularised.
    Sh {
        bands: usize,
        tikhonov: f64,
    },
    /// Wavelet interpolation on the rig's lattice with this kernel.
    Wavelet(crate::wavelet::Kernel),
    Mba,
    /// The RTI viewers' hemispherical harmonics, 4 or 9 terms, in the camera's frame.
    Hsh {
        terms: usize,
    },
    /// MBA stopped, per pixel, at the level its held-out error calls for ([`auto`]):
    /// `target` is the relative growth of that error a pixel may take for fewer levels.
    Auto {
        target: f64,
    },
}

impl std::str::FromStr for Method {
    type Err = ReconError;

    fn from_str(name: &str) -> Result<Method, ReconError> {
        let unknown = || ReconError::UnknownMethod { name: name.to_string() };
        Ok(match name {
            "zoh" => Method::Zoh,
            "linear" => Method::Linear,
            "idw" => Method::Idw { nearest: Some(idw::DEFAULT_NEAREST) },
            "idw-all" => Method::Idw { nearest: None },
            "ptm" => Method::Ptm,
            "wavelet53" => Method::Wavelet(crate::wavelet::Kernel::LeGall53),
            "wavelet97" => Method::Wavelet(crate::wavelet::Kernel::Cdf97),
            "mba" => Method::Mba,
            "hsh4" => Method::Hsh { terms: 4 },
            "hsh9" => Method::Hsh { terms: 9 },
            "auto" => Method::Auto { target: auto::DEFAULT_TARGET },
            _ => {
                let bad = |why: &str| ReconError::Parameter { name: name.to_string(), why: why.to_string() };
                if let Some(t) = name.strip_prefix("auto:") {
                    let target = t.parse::<f64>().ok().filter(|t| t.is_finite() && *t >= 0.0 && *t <= 10.0);
                    let target = target.ok_or_else(|| bad("TARGET is the held-out error's relative growth a pixel may take, from 0 to 10 (0.02 is 2 %)"))?;
                    return Ok(Method::Auto { target });
                }
                let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
                if let Some(k) = name.strip_prefix("idw").filter(|k| digits(k)) {
                    let k = k.parse::<usize>().ok().filter(|&k| k > 0).ok_or_else(|| bad("K, the nearest samples, is a whole number from 1 up"))?;
                    Method::Idw { nearest: Some(k) }
                } else if let Some(spec) = name.strip_prefix("sh").filter(|s| digits(s.split(':').next().unwrap_or(""))) {
                    let (bands, tikhonov) = match spec.split_once(':') {
                        Some((b, t)) => {
                            (b, t.parse::<f64>().ok().filter(|t| t.is_finite() && *t >= 0.0).ok_or_else(|| bad("TIKHONOV is a weight of 0 or more"))?)
                        }
                        None => (spec, sh::DEFAULT_TIKHONOV),
                    };
                    let bands = bands
                        .parse::<usize>()
                        .ok()
                        .filter(|b| (1..=sh::MAX_BANDS).contains(b))
                        .ok_or_else(|| bad(&format!("BANDS is a whole number from 1 to {}", sh::MAX_BANDS)))?;
                    Method::Sh { bands, tikhonov }
                } else {
                    return Err(unknown());
                }
            }
        })
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.reconstruction(&CameraFrame::IDENTITY).name())
    }
}

impl Method {
    /// The method's reconstruction, ready to build operators, for samples taken by a
    /// camera with this frame (only the camera-frame bases, `hsh4` and `hsh9`, use it;
    /// `Captured::camera_frame` gives a dataset's).
    pub fn reconstruction(&self, camera: &CameraFrame) -> Box<dyn Reconstruction> {
        match *self {
            Method::Hsh { terms } => Box::new(hsh::Hsh { terms, camera: *camera }),
            Method::Zoh => Box::new(zoh::ZeroOrderHold),
            Method::Linear => Box::new(linear::Linear),
            Method::Idw { nearest } => Box::new(idw::Idw { nearest }),
            Method::Ptm => Box::new(ptm::Ptm),
            Method::Sh { bands, tikhonov } => Box::new(sh::SphericalHarmonics { bands, tikhonov }),
            Method::Wavelet(kernel) => Box::new(wavelet::WaveletInterpolation { kernel }),
            Method::Mba => Box::new(mba::Multilevel::PAPER),
            Method::Auto { target } => Box::new(auto::Auto { target, mba: mba::Multilevel::PAPER }),
        }
    }

    /// The methods of a `--methods` list: names separated by commas, or `all` (the
    /// paper's order, [`ALL`]).
    pub fn parse_list(list: &str) -> Result<Vec<Method>, ReconError> {
        if list.trim() == "all" {
            return ALL.iter().map(|n| n.parse()).collect();
        }
        list.split(',').map(|n| n.trim().parse()).collect()
    }
}

/// The method named `name` (see [`METHOD_NAMES`]), built for directions already in the
/// camera's frame.
pub fn parse(name: &str) -> Result<Box<dyn Reconstruction>, ReconError> {
    Ok(name.parse::<Method>()?.reconstruction(&CameraFrame::IDENTITY))
}

/// The methods of a `--methods` list, built as [`parse`] builds them.
pub fn parse_list(list: &str) -> Result<Vec<Box<dyn Reconstruction>>, ReconError> {
    Ok(Method::parse_list(list)?.iter().map(|m| m.reconstruction(&CameraFrame::IDENTITY)).collect())
}

#[cfg(test)]
mod tests;
