//! Linear interpolation over the spherical Delaunay triangulation of the samples, with
//! spherical barycentric coordinates (paper §4): C0, and exact at the samples.
//!
//! The triangulation: a stereographic projection from the nadir, (x, y)/(1 + z), maps
//! circles on the sphere to circles in the plane, so the planar Delaunay triangulation of
//! the projected samples (spade) is the spherical one. The projection is the paraboloid
//! map's formula. Beyond the samples' hull (the last degrees above the horizon) R takes
//! the value on the nearest hull edge.

use spade::handles::FixedVertexHandle;
use spade::{DelaunayTriangulation, Point2, PositionInTriangulation, Triangulation};

use super::operator::{Operator, Sparse};
use super::{ReconError, Reconstruction, Target};
use reflectrig_core::sphere::{dot, paraboloid};

pub struct Linear;

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Spherical barycentric coordinates of `q` in the triangle of unit vectors `t`: the
/// solution of q = Σ wᵢ tᵢ, rescaled to sum to one (the ray through q meets the flat
/// triangle at Σ wᵢ tᵢ). Slightly negative weights from rounding are clamped.
pub fn barycentric(q: [f64; 3], t: [[f64; 3]; 3]) -> [f64; 3] {
    let mut w = [dot(q, cross(t[1], t[2])), dot(q, cross(t[2], t[0])), dot(q, cross(t[0], t[1]))];
    w.iter_mut().for_each(|x| *x = x.max(0.0));
    let total: f64 = w.iter().sum();
    if total <= 0.0 || !total.is_finite() {
        return [1.0 / 3.0; 3];
    }
    w.map(|x| x / total)
}

impl Reconstruction for Linear {
    fn name(&self) -> String {
        "linear".into()
    }

    fn operator(&self, samples: &[[f64; 3]], target: &Target) -> Result<Box<dyn Operator>, ReconError> {
        if samples.len() < 3 {
            return Err(ReconError::TooFewSamples { method: self.name(), needed: 3, got: samples.len() });
        }
        let mut tri = DelaunayTriangulation::<Point2<f64>>::new();
        // Vertex handle → sample; a repeated direction keeps its first sample.
        let mut sample_of: Vec<usize> = Vec::new();
        for (i, s) in samples.iter().enumerate() {
            let [u, v] = paraboloid::to_disk(*s);
            if let Ok(h) = tri.insert(Point2::new(u, v)) {
                if h.index() == sample_of.len() {
                    sample_of.push(i);
                }
            }
        }
        let hull: Vec<[FixedVertexHandle; 2]> = tri.convex_hull().map(|e| [e.from().fix(), e.to().fix()]).collect();
        let face_weights = |q: [f64; 3], vs: [FixedVertexHandle; 3]| -> Vec<(usize, f64)> {
            let idx = vs.map(|v| sample_of[v.index()]);
            let w = barycentric(q, idx.map(|i| samples[i]));
            (0..3).map(|k| (idx[k], w[k])).collect()
        };
        let rows = target.directions().into_iter().map(|q| {
            let [u, v] = paraboloid::to_disk(q);
            let p = Point2::new(u, v);
            match tri.locate(p) {
                PositionInTriangulation::OnVertex(h) => vec![(sample_of[h.index()], 1.0)],
                PositionInTriangulation::OnFace(f) => face_weights(q, tri.face(f).vertices().map(|v| v.fix())),
                PositionInTriangulation::OnEdge(e) => {
                    let e = tri.directed_edge(e);
                    let face = e.face().as_inner().or_else(|| e.rev().face().as_inner());
                    match face {
                        Some(f) => face_weights(q, f.vertices().map(|v| v.fix())),
                        None => vec![(sample_of[e.from().fix().index()], 0.5), (sample_of[e.to().fix().index()], 0.5)],
                    }
                }
                PositionInTriangulation::OutsideOfConvexHull(_) | PositionInTriangulation::NoTriangulation => nearest_on_hull(&tri, &hull, p, &sample_of),
            }
        });
        let rows: Vec<_> = rows.collect();
        Ok(Box::new(Sparse::from_rows(samples.len(), rows)))
    }
}

/// Weights of the point of the hull nearest to `p`, linear along its edge.
fn nearest_on_hull(tri: &DelaunayTriangulation<Point2<f64>>, hull: &[[FixedVertexHandle; 2]], p: Point2<f64>, sample_of: &[usize]) -> Vec<(usize, f64)> {
    let pos = |h: FixedVertexHandle| tri.vertex(h).position();
    let mut best: Option<(f64, Vec<(usize, f64)>)> = None;
    for &[a, b] in hull {
        let (pa, pb) = (pos(a), pos(b));
        let (dx, dy) = (pb.x - pa.x, pb.y - pa.y);
        let len2 = dx * dx + dy * dy;
        let t = if len2 > 0.0 { (((p.x - pa.x) * dx + (p.y - pa.y) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let (cx, cy) = (pa.x + t * dx - p.x, pa.y + t * dy - p.y);
        let d2 = cx * cx + cy * cy;
        if best.as_ref().is_none_or(|(bd, _)| d2 < *bd) {
            best = Some((d2, vec![(sample_of[a.index()], 1.0 - t), (sample_of[b.index()], t)]));
        }
    }
    match best {
        Some((_, row)) => row,
        // No hull: all samples on one point; take the first.
        None => vec![(sample_of.first().copied().unwrap_or(0), 1.0)],
    }
}
