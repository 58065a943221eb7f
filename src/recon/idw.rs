//! Inverse distance weighting (Shepard): R(ω) = Σ wᵢ sᵢ / Σ wᵢ with wᵢ = 1 / d(ω, ωᵢ)², d the
//! angle; over all samples or the k nearest (32 by default, paper §4). A query on a sample
//! takes that sample, so the method interpolates.

use std::num::NonZeroUsize;

use kiddo::SquaredEuclidean;

use super::operator::{Operator, Sparse};
use super::{ReconError, Reconstruction, Target};
use reflectrig_core::sphere::angle_between;

pub const DEFAULT_NEAREST: usize = 32;

/// Angles under this (radians) count as "on the sample".
const ON_SAMPLE: f64 = 1e-9;

pub struct Idw {
    /// `None`: all samples.
    pub nearest: Option<usize>,
}

/// Shepard weights of `candidates` for the query `d`, normalised to sum to one.
fn weights(samples: &[[f64; 3]], candidates: impl Iterator<Item = usize>, d: &[f64; 3]) -> Vec<(usize, f64)> {
    let mut row = Vec::new();
    for i in candidates {
        let a = angle_between(*d, samples[i]);
        if a < ON_SAMPLE {
            return vec![(i, 1.0)];
        }
        row.push((i, 1.0 / (a * a)));
    }
    let total: f64 = row.iter().map(|(_, w)| w).sum();
    row.iter_mut().for_each(|(_, w)| *w /= total);
    row
}

impl Reconstruction for Idw {
    fn name(&self) -> String {
        match self.nearest {
            None => "idw-all".into(),
            Some(DEFAULT_NEAREST) => "idw".into(),
            Some(k) => format!("idw{k}"),
        }
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        if samples.is_empty() {
            return Err(ReconError::TooFewSamples { method: self.name(), needed: 1, got: 0 });
        }
        let queries = target.directions();
        let rows: Vec<Vec<(usize, f64)>> = match self.nearest {
            Some(k) if k < samples.len() => {
                let tree = super::zoh::tree(samples);
                // k ≥ 1 by construction (parse refuses idw0).
                let k = NonZeroUsize::new(k).unwrap_or(NonZeroUsize::MIN);
                queries
                    .iter()
                    .map(|d| {
                        let found = tree.query(d).nearest_n::<SquaredEuclidean<f64>>(k).execute();
                        weights(samples, found.iter().map(|r| r.item as usize), d)
                    })
                    .collect()
            }
            _ => queries.iter().map(|d| weights(samples, 0..samples.len(), d)).collect(),
        };
        Ok(Box::new(Sparse::from_rows(samples.len(), rows)))
    }
}
