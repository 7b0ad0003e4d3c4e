//! Pose-guided re-matching: once RANSAC has a pose, every candidate point is projected into
//! the query with it, and each query keypoint is matched again among the points that land
//! within the inlier radius, by the same score e_ij as the matching graph (context filter
//! included), one-to-one by the assignment. PnP then runs again on those matches.
//!
//! Why: the graph ranks a keypoint's candidates by appearance alone, over every point of the
//! retrieved keyframes, and a rendered descriptor that is a little off loses to a look-alike
//! elsewhere in the room; once the pose is known, the look-alikes are out of the radius and
//! the right point, if the map has it, wins among a handful of neighbours. More correct
//! matches, spread over the image, tighten the pose.
//!
//! A second, refining round starts from the pose the first one gave, within
//! [`REFINING_RADIUS_SHARE`] of the radius. The first pose is off by a few pixels, so the first
//! round's radius has to be the inlier radius, and within it a keypoint's point competes with
//! its neighbours a centimetre or two away. A neural map renders nearly the same descriptor for
//! points that close (the field is smooth at that scale), so among them the first round picks
//! one almost at random: on the redkitchen dev split (SfM truth), 86 k of the 109 k pixels both
//! maps match as inliers went to different points in the neural map and the explicit one, a
//! median 1.8 cm apart. The re-matched pose is closer to the truth, and the smaller radius
//! leaves most of those neighbours out.
//!
//! The candidates are bucketed by image cell (a counting sort into cells the size of the
//! radius, no allocation per point), so each keypoint reads only the 3 x 3 cells around it.

use nalgebra::Point2;
use neuraloc_geometry::{Intrinsics, Pose};

use super::candidates::Candidates;
use super::config::GraphConfig;
use super::graph::Side;
use super::scores::dot;

/// The refining round's radius, as a share of the first round's (the inlier radius). Measured
/// on the redkitchen dev split under the SfM truth (2026-12-25, one map of each kind; median
/// translation neural / explicit, in cm): no refining round 0.467 / 0.407; a share of 1/3
/// 0.437 / 0.411; 1/2 0.441 / 0.408; 2/3 0.445 / 0.407; 1 (a second round at the same
/// radius) 0.457 / 0.414. On the 12-room synthetic building 1/2 took the median from 0.471 to
/// 0.420 cm, and the share within (1 cm, 1 deg) from 82.5 to 87.4 %.
pub const REFINING_RADIUS_SHARE: f64 = 0.5;

/// Nearest depth (metres) at which a projected candidate counts: a point at or behind the
/// camera centre has no image position.
const MIN_DEPTH_M: f64 = 0.05;

/// One-to-one matches `(keypoint, candidate, score)` of the keypoints at `pixels`
/// (undistorted, the query's first `pixels.len()` rows of `query`) with the candidates that
/// `t_world_cam` projects within `radius_px` of them.
pub fn guided_pairs(
    t_world_cam: &Pose,
    k: &Intrinsics,
    pixels: &[Point2<f64>],
    query: Side<'_>,
    cand: &Candidates,
    graph: &GraphConfig,
    radius_px: f64,
) -> Vec<(usize, usize, f32)> {
    let projected = project(t_world_cam, k, cand);
    let grid = CellGrid::new(k, radius_px, &projected);
    let use_ctx = (graph.use_context || graph.context_filter) && query.ctx_dim > 0;
    let r2 = radius_px * radius_px;
    let keep = graph.edges_per_keypoint.max(1);
    let mut edges: Vec<(usize, usize, f64)> = Vec::new();
    let mut row: Vec<(usize, f32)> = Vec::new();
    for (i, p) in pixels.iter().enumerate() {
        row.clear();
        let qd = &query.desc[i * query.desc_dim..(i + 1) * query.desc_dim];
        for j in grid.near(p) {
            let Some(u) = projected[j] else { continue };
            if (u - p).norm_squared() > r2 {
                continue;
            }
            let mut score = dot(qd, &cand.desc[j * cand.desc_dim..(j + 1) * cand.desc_dim]);
            if use_ctx {
                let qc = &query.ctx[i * query.ctx_dim..(i + 1) * query.ctx_dim];
                let c = dot(qc, &cand.ctx[j * cand.ctx_dim..(j + 1) * cand.ctx_dim]);
                if graph.context_filter && c < graph.context_threshold {
                    continue;
                }
                if graph.use_context {
                    score += graph.alpha * c;
                }
            }
            if score > graph.min_score {
                row.push((j, score));
            }
        }
        row.sort_by(|a, b| b.1.total_cmp(&a.1));
        edges.extend(row.iter().take(keep).map(|&(j, s)| (i, j, s as f64)));
    }
    match neuraloc_geometry::assignment::max_weight_matching_sparse(
        pixels.len(),
        cand.len(),
        &edges,
        graph.min_score as f64,
    ) {
        Ok(m) => m
            .pairs
            .into_iter()
            .map(|(i, j, s)| (i, j, s as f32))
            .collect(),
        // The edges are finite and in range by construction; no matching is the safe answer.
        Err(_) => Vec::new(),
    }
}

/// Each candidate's pinhole pixel under the pose, `None` behind the camera.
fn project(t_world_cam: &Pose, k: &Intrinsics, cand: &Candidates) -> Vec<Option<Point2<f64>>> {
    let cam_from_world = t_world_cam.inverse();
    cand.points
        .iter()
        .map(|x| {
            let p = cam_from_world * x;
            (p.z > MIN_DEPTH_M)
                .then(|| Point2::new(k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy))
        })
        .collect()
}

/// Candidates sorted by image cell: `order[start[c]..start[c + 1]]` are the candidates of cell
/// `c`; points outside the image (by more than a cell) are left out.
struct CellGrid {
    cell: f64,
    cols: usize,
    rows: usize,
    start: Vec<usize>,
    order: Vec<usize>,
}

impl CellGrid {
    fn new(k: &Intrinsics, radius_px: f64, projected: &[Option<Point2<f64>>]) -> Self {
        let cell = radius_px.max(1.0);
        let cols = (k.width as f64 / cell).ceil() as usize + 2;
        let rows = (k.height as f64 / cell).ceil() as usize + 2;
        let mut grid = Self {
            cell,
            cols,
            rows,
            start: vec![0; cols * rows + 1],
            order: Vec::new(),
        };
        let cells: Vec<Option<usize>> = projected
            .iter()
            .map(|u| u.and_then(|u| grid.cell_of(&u)))
            .collect();
        for c in cells.iter().flatten() {
            grid.start[c + 1] += 1;
        }
        for c in 0..cols * rows {
            grid.start[c + 1] += grid.start[c];
        }
        let mut next = grid.start.clone();
        grid.order = vec![0; grid.start[cols * rows]];
        for (j, c) in cells.iter().enumerate() {
            if let Some(c) = *c {
                grid.order[next[c]] = j;
                next[c] += 1;
            }
        }
        grid
    }

    /// The cell of a pixel; the grid has a margin of one cell around the image.
    fn cell_of(&self, u: &Point2<f64>) -> Option<usize> {
        let cx = (u.x / self.cell).floor() + 1.0;
        let cy = (u.y / self.cell).floor() + 1.0;
        (cx >= 0.0 && cy >= 0.0 && (cx as usize) < self.cols && (cy as usize) < self.rows)
            .then(|| cy as usize * self.cols + cx as usize)
    }

    /// The candidates of the 3 x 3 cells around a pixel.
    fn near<'a>(&'a self, u: &Point2<f64>) -> impl Iterator<Item = usize> + 'a {
        let cx = (u.x / self.cell).floor() as i64 + 1;
        let cy = (u.y / self.cell).floor() as i64 + 1;
        (cy - 1..=cy + 1)
            .flat_map(move |y| (cx - 1..=cx + 1).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                x >= 0 && y >= 0 && (x as usize) < self.cols && (y as usize) < self.rows
            })
            .flat_map(move |(x, y)| {
                let c = y as usize * self.cols + x as usize;
                self.order[self.start[c]..self.start[c + 1]].iter().copied()
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn unit(v: &[f32]) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter().map(|x| x / n).collect()
    }

    #[test]
    fn a_keypoint_matches_the_best_scoring_point_within_the_radius_only() {
        let k = Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 50.0,
            cy: 50.0,
            width: 100,
            height: 100,
        };
        // Three points 1 m ahead: two project near the keypoint at (50, 50), one far off but
        // with the identical descriptor (the look-alike the graph would pick).
        let points = vec![
            Point3::new(0.01, 0.0, 1.0), // 1 px right
            Point3::new(0.0, 0.02, 1.0), // 2 px down
            Point3::new(0.3, 0.3, 1.0),  // 30 px away
        ];
        let q = unit(&[1.0, 0.0]);
        let desc: Vec<f32> = [unit(&[0.8, 0.6]), unit(&[0.9, 0.1]), q.clone()].concat();
        let cand = Candidates {
            ids: vec![0, 1, 2],
            points,
            desc,
            desc_dim: 2,
            ctx: Vec::new(),
            ctx_dim: 0,
        };
        let graph = GraphConfig {
            use_context: false,
            context_filter: false,
            min_score: 0.0,
            ..GraphConfig::default()
        };
        let side = Side {
            desc: &q,
            desc_dim: 2,
            ctx: &[],
            ctx_dim: 0,
        };
        let pixels = [Point2::new(50.0, 50.0)];
        let pairs = guided_pairs(&Pose::identity(), &k, &pixels, side, &cand, &graph, 4.0);
        assert_eq!(pairs.len(), 1);
        assert_eq!((pairs[0].0, pairs[0].1), (0, 1), "{pairs:?}");
        // A radius that takes the look-alike in lets it win, as in the graph.
        let pairs = guided_pairs(&Pose::identity(), &k, &pixels, side, &cand, &graph, 50.0);
        assert_eq!(pairs[0].1, 2);
        // Behind the camera, nothing projects.
        let behind = Pose::from_parts(
            nalgebra::Translation3::new(0.0, 0.0, 5.0),
            nalgebra::UnitQuaternion::identity(),
        );
        assert!(guided_pairs(&behind, &k, &pixels, side, &cand, &graph, 4.0).is_empty());
    }
}
