//! The fit every RTI export shares: per pixel and channel, the coefficients of a basis in
//! the camera's frame (PTM's biquadratic or the hemispherical harmonics), by least squares
//! over the lights in front of the image plane, on display values (the samples scaled so
//! that `exposure` is white, clipped, sRGB-encoded to 0..1), as the RTI viewers show them.
//! Band by band of the samples, so that memory holds one band whatever the image size.

use rayon::prelude::*;
use reflectrig_core::sphere::CameraFrame;

use super::ExportError;
use crate::dataset::read::{Bands, Captured, BAND_BUDGET, TILE_PIXELS};
use crate::recon::linalg::pseudo_inverse;
use crate::recon::{hsh, ptm};

/// The basis a file stores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Basis {
    /// PTM's six biquadratic terms in the `.ptm` file's order (a², b², ab, a, b, 1) of the
    /// light's projection (a, b) on the image plane.
    Ptm,
    /// The hemispherical harmonics H0…H(terms − 1).
    Hsh { terms: usize },
}

/// The most terms a basis has.
pub const MAX_TERMS: usize = hsh::MAX_TERMS;

impl Basis {
    pub fn terms(&self) -> usize {
        match *self {
            Basis::Ptm => ptm::TERMS,
            Basis::Hsh { terms } => terms,
        }
    }

    /// The basis at `l`, a unit direction in the camera's frame; terms past
    /// [`Basis::terms`] are 0.
    pub fn eval(&self, l: [f64; 3]) -> [f64; MAX_TERMS] {
        match *self {
            Basis::Ptm => {
                let mut out = [0.0; MAX_TERMS];
                out[..ptm::TERMS].copy_from_slice(&ptm::basis(l));
                out
            }
            Basis::Hsh { terms } => {
                let mut out = hsh::basis(l);
                out[terms..].fill(0.0);
                out
            }
        }
    }
}

/// One pixel's fit: `[channel][term]`, in display units (0..1 is black to white).
pub type PixelFit = [[f64; MAX_TERMS]; 3];

/// The lights an RTI file can hold: the samples in front of the image plane, turned into
/// the camera's frame.
#[derive(Debug, Clone)]
pub struct Lights {
    /// Sample indices, in the manifest's order.
    pub samples: Vec<usize>,
    /// Their directions in the camera's frame.
    pub directions: Vec<[f64; 3]>,
    /// Samples left out because their light is behind the image plane.
    pub behind: usize,
}

impl Lights {
    /// The lights of `samples` (indices into the manifest) seen by `camera`.
    pub fn in_front(captured: &Captured, camera: &CameraFrame, samples: &[usize]) -> Lights {
        let mut lights = Lights { samples: Vec::new(), directions: Vec::new(), behind: 0 };
        for &s in samples {
            let l = camera.camera_from_object(captured.manifest.sample[s].direction);
            if hsh::in_front(l) {
                lights.samples.push(s);
                lights.directions.push(l);
            } else {
                lights.behind += 1;
            }
        }
        lights
    }
}

/// How well a fit matches the display values it was fitted to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitReport {
    /// Object pixels fitted.
    pub pixels: usize,
    /// Lights fitted to, and lights left out behind the image plane.
    pub lights: usize,
    pub behind: usize,
    /// Root mean square of the residuals over every fitted value, in display units
    /// (1 = white).
    pub rms: f64,
    /// Object pixels with fewer valid samples than the basis has terms (the rest clipped
    /// or dropped), each fitted as the smallest fit through the samples it has (black
    /// with none), and the first of them.
    pub underdetermined: usize,
    pub first_underdetermined: Option<usize>,
}

/// At most this many object pixels are read for the exposure's percentile.
const EXPOSURE_PIXELS: usize = 8192;

/// The exposure that maps the 99.5th percentile of the object's sample values to white:
/// of every 8th sample, over at most [`EXPOSURE_PIXELS`] object pixels evenly spread (all
/// of them in a small image), so that memory does not grow with the image.
pub fn auto_exposure(captured: &Captured, pixels: &[usize]) -> Result<f64, ExportError> {
    let every: Vec<usize> = (0..captured.manifest.sample.len()).step_by(8).collect();
    let spread: Vec<usize> = pixels.iter().step_by(pixels.len().div_ceil(EXPOSURE_PIXELS).max(1)).copied().collect();
    let stack = captured.stack(&spread)?.select(&every);
    let mut values: Vec<f32> = stack.values.iter().copied().filter(|v| v.is_finite()).collect();
    values.sort_by(f32::total_cmp);
    let white = values.get(values.len() * 995 / 1000).copied().unwrap_or(0.0);
    Ok(if white > 0.0 { f64::from(white) } else { 1.0 })
}

/// The display value (0..1) of a sample value, white at `exposure`.
pub fn display(value: f32, exposure: f64) -> f64 {
    f64::from(reflectrig_core::image_io::srgb_encode((f64::from(value) / exposure) as f32))
}

/// Fits every object pixel of `captured` to `lights` in `basis`, white at `exposure`,
/// handing each pixel's fit to `sink` (image index, fit), band after band.
pub fn fit_each(
    captured: &Captured,
    lights: &Lights,
    basis: Basis,
    exposure: f64,
    progress: &dyn crate::jobs::ProgressSink,
    mut sink: impl FnMut(usize, &PixelFit) -> Result<(), ExportError>,
) -> Result<FitReport, ExportError> {
    let t = basis.terms();
    let n = lights.samples.len();
    if n < t {
        return Err(ExportError::TooFewLights { terms: t, lights: n, behind: lights.behind });
    }
    let rows: Vec<[f64; MAX_TERMS]> = lights.directions.iter().map(|&l| basis.eval(l)).collect();
    let design = |used: &[usize]| -> Vec<f64> { used.iter().flat_map(|&j| rows[j][..t].to_vec()).collect() };
    let all: Vec<usize> = (0..n).collect();
    let shared = pseudo_inverse(&design(&all), n, t, 0.0).map_err(|what| ExportError::Fit { pixel: 0, what })?;
    let pixels = captured.object_pixels();
    let image = captured.width * captured.height;
    let bands = Bands::new(&pixels, image, TILE_PIXELS, 0..image.div_ceil(TILE_PIXELS), captured.manifest.sample.len(), BAND_BUDGET);
    let (mut squares, mut values) = (0f64, 0usize);
    let (mut underdetermined, mut first_underdetermined) = (0usize, None);
    progress.start(pixels.len() as u64, "pixels");
    for b in 0..bands.bands.len() {
        let stack = captured.stack(bands.band_pixels(b))?;
        let fitted: Vec<(usize, PixelFit, f64, usize)> = bands
            .band_pixels(b)
            .par_iter()
            .enumerate()
            .map(|(i, &p)| {
                let used: Vec<usize> = (0..n).filter(|&j| stack.valid[lights.samples[j] * stack.pixels + i]).collect();
                // A pixel with samples dropped gets its own fit over the rest.
                let own;
                let inverse: &[f64] = if used.len() == n {
                    &shared
                } else if !used.is_empty() {
                    // Fewer left than terms (a highlight clipped under most lights): the
                    // smallest fit through them, said in the report, rather than no
                    // export at all.
                    own = pseudo_inverse(&design(&used), used.len(), t, 0.0).map_err(|what| ExportError::Fit { pixel: p, what })?;
                    &own
                } else {
                    &[]
                };
                let m = used.len();
                let mut fit = [[0f64; MAX_TERMS]; 3];
                let mut squares = 0f64;
                for (c, coefficients) in fit.iter_mut().enumerate() {
                    let b: Vec<f64> = used.iter().map(|&j| display(stack.values[(lights.samples[j] * stack.pixels + i) * 3 + c], exposure)).collect();
                    for (k, coefficient) in coefficients[..t].iter_mut().enumerate() {
                        *coefficient = (0..m).map(|r| inverse[k * m + r] * b[r]).sum();
                    }
                    for (r, &j) in used.iter().enumerate() {
                        let model: f64 = (0..t).map(|k| rows[j][k] * coefficients[k]).sum();
                        squares += (model - b[r]).powi(2);
                    }
                }
                Ok((p, fit, squares, 3 * m))
            })
            .collect::<Result<_, ExportError>>()?;
        for (p, fit, s, count) in &fitted {
            squares += s;
            values += count;
            if *count < 3 * t {
                underdetermined += 1;
                first_underdetermined.get_or_insert(*p);
            }
            sink(*p, fit)?;
        }
        progress.advance(fitted.len() as u64);
    }
    progress.finish();
    let rms = if values > 0 { (squares / values as f64).sqrt() } else { 0.0 };
    Ok(FitReport { pixels: pixels.len(), lights: n, behind: lights.behind, rms, underdetermined, first_underdetermined })
}
