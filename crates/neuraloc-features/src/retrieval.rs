//! The geometric ground truth that retrieval (of reference frames for a query, by global
//! descriptor) is judged against: the share of a query's measured surface that a reference
//! frame sees (query depth back-projected with the depth intrinsics and pose, reprojected into
//! the reference frame's depth camera, kept where the reference frame's own depth agrees, i.e.
//! not occluded and inside its view), and the score of top-1 retrievals against it.

use nalgebra::Point3;
use neuraloc_data::{back_project_world, FrameInfo};
use rayon::prelude::*;

/// Settings of the surface-overlap ground truth.
#[derive(Debug, Clone, Copy)]
pub struct OverlapOptions {
    /// Use every `stride`-th query depth pixel in both directions.
    pub stride: u32,
    /// A reprojected point counts as seen when the reference depth there is within this
    /// fraction of the point's depth (scale-free, so it suits any room size).
    pub relative_depth_tolerance: f32,
}

impl Default for OverlapOptions {
    fn default() -> Self {
        Self {
            stride: 8,
            relative_depth_tolerance: 0.05,
        }
    }
}

/// A query's measured surface points, back-projected once and reprojected into many frames.
#[derive(Debug, Clone)]
pub struct QuerySurface {
    points: Vec<[f32; 3]>,
}

impl QuerySurface {
    pub fn new(info: &FrameInfo, depth: &[f32], opts: OverlapOptions) -> Self {
        Self {
            points: back_project_world(info, depth, opts.stride),
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Share (0-1) of the query's surface points that the reference frame sees: they project
    /// inside its depth image, in front of it, and its depth there agrees.
    pub fn seen_by(&self, reference: &FrameInfo, ref_depth: &[f32], opts: OverlapOptions) -> f64 {
        if self.points.is_empty() {
            return 0.0;
        }
        let k = &reference.k_depth;
        let (w, h) = (k.width as usize, k.height as usize);
        if ref_depth.len() != w * h {
            return 0.0;
        }
        let t_cam_world = reference.pose_depth().inverse();
        let seen = self
            .points
            .iter()
            .filter(|p| {
                let pc = t_cam_world * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                if pc.z <= 1e-6 {
                    return false;
                }
                let u = k.fx * pc.x / pc.z + k.cx;
                let v = k.fy * pc.y / pc.z + k.cy;
                let (ui, vi) = (u.round(), v.round());
                if ui < 0.0 || vi < 0.0 || ui >= w as f64 || vi >= h as f64 {
                    return false;
                }
                let zr = ref_depth[vi as usize * w + ui as usize];
                zr > 0.0
                    && ((zr as f64 - pc.z).abs() as f32)
                        <= opts.relative_depth_tolerance * pc.z as f32
            })
            .count();
        seen as f64 / self.points.len() as f64
    }
}

/// Overlap of each query with each reference: `[query][reference]`.
pub fn overlap_matrix(
    queries: &[(FrameInfo, Vec<f32>)],
    references: &[(FrameInfo, Vec<f32>)],
    opts: OverlapOptions,
) -> Vec<Vec<f64>> {
    queries
        .par_iter()
        .map(|(qi, qd)| {
            let s = QuerySurface::new(qi, qd, opts);
            references
                .iter()
                .map(|(ri, rd)| s.seen_by(ri, rd, opts))
                .collect()
        })
        .collect()
}

/// How well a retrieval did against the overlap ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct RetrievalScore {
    pub queries: usize,
    /// Share of queries whose top-1 reference sees some (> `min_overlap`) of their surface.
    pub shares_surface: f64,
    /// Share of queries whose top-1 is the reference with the largest overlap.
    pub best_found: f64,
    /// Mean over queries of overlap(top-1) / overlap(best).
    pub mean_relative_overlap: f64,
}

/// Scores top-1 retrievals (`retrieved[q]` = reference index) against `overlap[q][r]`.
pub fn score_retrieval(
    retrieved: &[usize],
    overlap: &[Vec<f64>],
    min_overlap: f64,
) -> RetrievalScore {
    let n = retrieved.len().min(overlap.len());
    let mut shares = 0usize;
    let mut best = 0usize;
    let mut rel = 0.0;
    for q in 0..n {
        let row = &overlap[q];
        let got = row[retrieved[q]];
        let (bi, bv) =
            row.iter().enumerate().fold(
                (0, f64::MIN),
                |acc, (i, &v)| if v > acc.1 { (i, v) } else { acc },
            );
        shares += (got > min_overlap) as usize;
        best += (bi == retrieved[q] || got >= bv) as usize;
        rel += if bv > 0.0 { got / bv } else { 1.0 };
    }
    let d = n.max(1) as f64;
    RetrievalScore {
        queries: n,
        shares_surface: shares as f64 / d,
        best_found: best as f64 / d,
        mean_relative_overlap: rel / d,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn score_counts_shared_and_best() {
        let overlap = vec![vec![0.0, 0.5, 0.2], vec![0.3, 0.0, 0.0]];
        let s = score_retrieval(&[2, 1], &overlap, 0.0);
        assert_eq!(s.shares_surface, 0.5);
        assert_eq!(s.best_found, 0.0);
        let s = score_retrieval(&[1, 0], &overlap, 0.0);
        assert_eq!((s.shares_surface, s.best_found), (1.0, 1.0));
    }
}
