//! Zero-order hold: R(ω) is the sample nearest to ω by angle, so each sample holds over its
//! angular Voronoi cell (paper §4). As an operator: a gather, one weight per output.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::operator::{Operator, Sparse};
use super::{ReconError, Reconstruction, Target};

pub struct ZeroOrderHold;

/// A k-d tree over unit vectors: for unit vectors the chord distance grows with the angle,
/// so Euclidean nearest neighbours are angular ones.
pub fn tree(samples: &[[f64; 3]]) -> ImmutableKdTree<f64, 3> {
    // Cannot fail: points come from a slice and are finite.
    ImmutableKdTree::new_from_slice(samples).expect("k-d tree over finite points")
}

/// Index of the sample nearest to `d` by angle.
pub fn nearest(tree: &ImmutableKdTree<f64, 3>, d: &[f64; 3]) -> usize {
    tree.query(d).nearest_one::<SquaredEuclidean<f64>>().execute().item as usize
}

impl Reconstruction for ZeroOrderHold {
    fn name(&self) -> String {
        "zoh".into()
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        if samples.is_empty() {
            return Err(ReconError::TooFewSamples { method: self.name(), needed: 1, got: 0 });
        }
        let tree = tree(samples);
        let rows = target.directions().into_iter().map(|d| vec![(nearest(&tree, &d), 1.0)]);
        Ok(Box::new(Sparse::from_rows(samples.len(), rows)))
    }
}
