//! The biquadric polynomial of Polynomial Texture Maps (paper §4): six terms in the light's
//! projection (l_u, l_v) = (x, y) on the image plane, fitted by least squares over all
//! samples. Global and smooth, it blurs highlights and shadows and may go negative.

use super::linalg::pseudo_inverse;
use super::operator::{Chain, Dense, Operator};
use super::{ReconError, Reconstruction, Target};

pub struct Ptm;

pub const TERMS: usize = 6;

/// The six basis functions at direction `d`.
pub fn basis(d: [f64; 3]) -> [f64; TERMS] {
    let (u, v) = (d[0], d[1]);
    [u * u, v * v, u * v, u, v, 1.0]
}

impl Reconstruction for Ptm {
    fn name(&self) -> String {
        "ptm".into()
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        if samples.len() < TERMS {
            return Err(ReconError::TooFewSamples { method: self.name(), needed: TERMS, got: samples.len() });
        }
        let a: Vec<f64> = samples.iter().flat_map(|&d| basis(d)).collect();
        let p = pseudo_inverse(&a, samples.len(), TERMS, 0.0).map_err(|what| ReconError::Factorisation { method: self.name(), what })?;
        let n = samples.len();
        super::linalg::check_determined(self, TERMS, n, |k, s| p[k * n + s], |d| basis(d).to_vec())?;
        let project = Dense::from_fn(TERMS, samples.len(), |r, c| p[r * samples.len() + c]);
        let queries = target.directions();
        let synthesise = Dense::from_fn(queries.len(), TERMS, |r, c| basis(queries[r])[c]);
        Ok(Box::new(Chain(vec![Box::new(project), Box::new(synthesise)])))
    }
}
