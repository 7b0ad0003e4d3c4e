//! Pose verification: how well a submap, seen from a candidate pose, explains the query's
//! keypoints. It decides between poses found in different submaps of a building.
//!
//! Why inliers are not enough there: a pose in the wrong room of two look-alike rooms can have
//! as many inliers as the right one. On the 12-room synthetic building, the twin room's pose
//! had 806-973 inliers where the right one had 629-1017. Their walls and furniture layout are
//! the same, and only what is on the furniture differs. Even an unrelated room often gives
//! 400-700 inliers. The repeated textures and guided matching add matches, and those matches
//! agree with a wrong pose. An inlier count also depends on which keyframes were retrieved in
//! each submap, not only on the place.
//!
//! The check here scores every one of the query's strongest keypoints, matched or not. Along
//! each keypoint's ray from the pose, the field renders the descriptor at the surface the
//! submap has there, and its cosine with the query's descriptor is the keypoint's score. A
//! keypoint on furniture that looks different, or on a wall where the query sees a door,
//! scores low. This is the dense verification of InLoc (Taira et al., CVPR 2018), with the
//! field as the renderer and descriptors in place of pixels.
//!
//! Two poses are compared keypoint by keypoint, not by their mean scores: among the keypoints
//! both renderings see, each pose counts those that agree with it better by more than
//! `DECISIVE_MARGIN`, and the one with more wins. Twins share their walls, and most keypoints
//! score alike in both; the few on what differs decide. A mean also counts a keypoint whose
//! ray meets no surface as 0, which can favour the submap whose surface points cover more of
//! the view, and lets many small differences outweigh a few clear ones: on the 12-room
//! buildings the twin's mean was the higher for all three queries that went to the wrong twin
//! (0.728 against 0.676, 0.723 against 0.658, 0.676 against 0.666), and the decisive keypoints
//! put all three right. The mean is still reported (`SubmapAttempt::agreement`).
//!
//! The distance along each ray comes from the submap's surface points, not from a search. They
//! are projected at the pose into a coarse grid of cells (nearest per cell, holes filled from a
//! neighbour), so a view costs one projection of the points and one descriptor rendering per
//! keypoint. A surface search over an 8 m submap took about 60 ms a view.
//!
//! The field's colour was tried first, as InLoc compares pixels. On the synthetic building the
//! colour rendered after 2,000 iterations is too noisy to tell the twins' furniture apart: the
//! right pose scored below the twin for three of six queries.

use crate::geometry::{Intrinsics, Pose};
use nalgebra::{Point2, Point3};

/// How much better (in cosine) a keypoint must agree with one pose's rendering than with
/// another's to count for it (`decisive_keypoints`). On the 12-room buildings of seeds 7 and 8
/// (206 queries, 3 of them in the wrong twin by the mean), 0.05 and 0.1 put all three right
/// and left no other query outside (5 cm, 5 deg); 0.2 left one in the twin.
pub const DECISIVE_MARGIN: f32 = 0.1;

/// Query keypoints scored per pose: the strongest ones, which are also the ones matching
/// relies on most. 512 rays keep a pose's check to a few milliseconds.
pub const VERIFIED_KEYPOINTS: usize = 512;

/// Samples per keypoint ray in the band around the expected surface when a pose is verified
/// (matching renders its candidates with the field's 16). Four keep each pose's rendering to a
/// quarter of the field's cost, and tell the twins apart as well: on the 12-room buildings of
/// seeds 7, 8 and 9, 4 and 16 samples chose the same submap for every query (1 sample put one
/// query of seed 9 in the wrong twin).
pub const VERIFIED_BAND_SAMPLES: usize = 4;

/// The longer side of the grid the surface points are projected into, in cells. A cell is
/// then 7 px of a 320-pixel image and 13 px of a 640-pixel one. That is coarse enough that the
/// points, a few pixels apart in their keyframes, leave few empty cells, and fine enough that
/// the distance varies little within a cell.
pub const DEPTH_GRID_LONG_SIDE: u32 = 48;

/// The depth (along the optical axis) of the nearest surface point seen through each cell of a
/// coarse grid over the image, from a camera at a pose. Depth rather than distance: over a
/// surface facing the camera it is the same across a cell, so the distance of any pixel's ray
/// follows from it.
#[derive(Debug, Clone)]
pub struct DepthGrid {
    /// The grid as a camera: cell centres are its pixel centres.
    cells: Intrinsics,
    /// Depth per cell, row-major; infinite where no point falls.
    nearest: Vec<f64>,
}

impl DepthGrid {
    /// Projects `surface` into the grid of a camera at `pose` (camera-to-world) with
    /// intrinsics `k`.
    pub fn new(surface: &[Point3<f64>], pose: &Pose, k: &Intrinsics) -> Self {
        let long = k.width.max(k.height) as f64;
        let scale = DEPTH_GRID_LONG_SIDE as f64 / long;
        let cells = k.resized(
            ((k.width as f64 * scale).round() as u32).max(1),
            ((k.height as f64 * scale).round() as u32).max(1),
        );
        let (w, h) = (cells.width as usize, cells.height as usize);
        let mut nearest = vec![f64::INFINITY; w * h];
        let to_cam = pose.inverse();
        for p in surface {
            let pc = to_cam * p;
            if pc.z <= 1e-3 {
                continue;
            }
            if let Some(cell) = cell_of(&cells, &cells.project(&pc).unwrap_or_default()) {
                nearest[cell] = nearest[cell].min(pc.z);
            }
        }
        Self { cells, nearest }
    }

    /// The distance along the ray through `pixel` (pixels of the image the grid was made for)
    /// to the surface seen there: at its cell's nearest depth, else the nearest of the eight
    /// neighbouring cells', else `None`.
    pub fn distance(&self, k: &Intrinsics, pixel: &Point2<f64>) -> Option<f64> {
        let sx = self.cells.width as f64 / k.width as f64;
        let sy = self.cells.height as f64 / k.height as f64;
        let at = Point2::new((pixel.x + 0.5) * sx - 0.5, (pixel.y + 0.5) * sy - 0.5);
        let cell = cell_of(&self.cells, &at)?;
        let w = self.cells.width as usize;
        let h = self.cells.height as usize;
        let mut d = self.nearest[cell];
        if !d.is_finite() {
            let (x, y) = (cell % w, cell / w);
            for ny in y.saturating_sub(1)..(y + 2).min(h) {
                for nx in x.saturating_sub(1)..(x + 2).min(w) {
                    d = d.min(self.nearest[ny * w + nx]);
                }
            }
        }
        d.is_finite().then(|| d * k.ray_direction(pixel).norm())
    }
}

/// The row-major index of the cell holding `pixel`, `None` outside the grid.
fn cell_of(cells: &Intrinsics, pixel: &Point2<f64>) -> Option<usize> {
    let (u, v) = ((pixel.x + 0.5).floor(), (pixel.y + 0.5).floor());
    let inside = u >= 0.0 && v >= 0.0 && u < cells.width as f64 && v < cells.height as f64;
    inside.then(|| v as usize * cells.width as usize + u as usize)
}

/// The ray of one keypoint: its unit direction (world frame) and the distance along it at which
/// the surface is expected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceRay {
    pub dir: [f32; 3],
    pub distance: f32,
}

/// The rays through `pixels` (pinhole pixels of the camera `k` at `pose`) to the surface that
/// `grid` sees there; `None` for a pixel whose ray meets no surface point.
pub fn surface_rays(
    grid: &DepthGrid,
    pose: &Pose,
    k: &Intrinsics,
    pixels: &[Point2<f64>],
) -> Vec<Option<SurfaceRay>> {
    pixels
        .iter()
        .map(|px| {
            let d = grid.distance(k, px)?;
            let dir = (pose.rotation * k.ray_direction(px)).normalize();
            Some(SurfaceRay {
                dir: [dir.x as f32, dir.y as f32, dir.z as f32],
                distance: d as f32,
            })
        })
        .collect()
}

/// Descriptors a map renders for a pose's keypoints.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RenderedKeypoints {
    /// Per keypoint, whether its ray meets the surface.
    pub seen: Vec<bool>,
    /// `seen keypoints x descriptor_dim`, in order, for the keypoints seen only.
    pub desc: Vec<f32>,
}

impl RenderedKeypoints {
    /// Per keypoint its rendered descriptor, `None` where unseen; `None` when the rows do not
    /// add up to `dim` per seen keypoint.
    pub fn rows(&self, dim: usize) -> Option<Vec<Option<&[f32]>>> {
        let seen = self.seen.iter().filter(|&&s| s).count();
        if dim == 0 || self.desc.len() != seen * dim {
            return None;
        }
        let mut rows = self.desc.chunks_exact(dim);
        Some(
            self.seen
                .iter()
                .map(|&s| if s { rows.next() } else { None })
                .collect(),
        )
    }
}

/// Per keypoint, the cosine between the query's descriptor (`rows x dim`, L2-normalised) and
/// the one rendered along its ray (`None`: no surface there). `None` for mismatched lengths.
pub fn keypoint_cosines(
    query: &[f32],
    rendered: &[Option<&[f32]>],
    dim: usize,
) -> Option<Vec<Option<f32>>> {
    if dim == 0 || query.len() != rendered.len() * dim {
        return None;
    }
    Some(
        query
            .chunks_exact(dim)
            .zip(rendered)
            .map(|(q, r)| {
                let r = (*r)?;
                let norm = r.iter().map(|v| v * v).sum::<f32>().sqrt();
                (norm > 1e-12).then(|| q.iter().zip(r).map(|(a, b)| a * b).sum::<f32>() / norm)
            })
            .collect(),
    )
}

/// The mean of per-keypoint cosines (`keypoint_cosines`), an unseen keypoint counted as 0.
/// `None` for no keypoints.
pub fn mean_agreement(cosines: &[Option<f32>]) -> Option<f32> {
    if cosines.is_empty() {
        return None;
    }
    let sum: f64 = cosines.iter().flatten().map(|&c| c as f64).sum();
    Some((sum / cosines.len() as f64) as f32)
}

/// Between two poses' per-keypoint cosines (the same keypoints): how many of the keypoints
/// both see agree with the first better than with the second by more than `margin`, and how
/// many the other way round.
pub fn decisive_keypoints(a: &[Option<f32>], b: &[Option<f32>], margin: f32) -> (usize, usize) {
    let (mut first, mut second) = (0, 0);
    for (x, y) in a.iter().zip(b) {
        if let (Some(x), Some(y)) = (x, y) {
            if x - y > margin {
                first += 1;
            } else if y - x > margin {
                second += 1;
            }
        }
    }
    (first, second)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn camera() -> (Pose, Intrinsics) {
        let pose = Pose::from_parts(
            Translation3::new(0.5, -0.2, 0.1),
            UnitQuaternion::identity(),
        );
        (
            pose,
            Intrinsics::new(200.0, 200.0, 159.5, 119.5, 320, 240).unwrap(),
        )
    }

    /// Points of the plane z = `z` (world) every `step` metres.
    fn wall(z: f64, step: f64) -> Vec<Point3<f64>> {
        let n = (4.0 / step) as i32;
        (-n..=n)
            .flat_map(|i| (-n..=n).map(move |j| Point3::new(i as f64 * step, j as f64 * step, z)))
            .collect()
    }

    #[test]
    fn the_grid_sees_the_nearest_surface_and_fills_small_holes() {
        let (pose, k) = camera();
        // A wall at 3 m and one at 2 m in front of it: the nearer one is seen.
        let mut points = wall(3.1, 0.02);
        points.extend(wall(2.1, 0.02));
        let grid = DepthGrid::new(&points, &pose, &k);
        for px in [
            Point2::new(0.0, 0.0),
            Point2::new(160.0, 120.0),
            Point2::new(319.0, 239.0),
        ] {
            let d = grid.distance(&k, &px).unwrap();
            let dir = k.ray_direction(&px).normalize();
            // The nearer plane, z = 2 in the camera, along the pixel's own ray.
            assert!((d * dir.z - 2.0).abs() < 0.02, "{px}: {d}");
        }
        // Points sparser than the cells: a hole is filled from a neighbour, a gap of several
        // cells is not.
        let sparse: Vec<Point3<f64>> = wall(2.1, 0.07);
        let grid = DepthGrid::new(&sparse, &pose, &k);
        let seen = (0..240)
            .step_by(5)
            .flat_map(|v| {
                (0..320)
                    .step_by(5)
                    .map(move |u| Point2::new(u as f64, v as f64))
            })
            .filter(|px| grid.distance(&k, px).is_some())
            .count();
        assert_eq!(seen, 48 * 64, "every pixel has a distance");
        let one = [Point3::new(0.5, -0.2, 2.1)];
        let grid = DepthGrid::new(&one, &pose, &k);
        assert!(grid.distance(&k, &Point2::new(159.5, 119.5)).is_some());
        assert!(grid
            .distance(&k, &Point2::new(159.5 + 30.0, 119.5))
            .is_none());
        // Behind the camera: not seen.
        let behind = [Point3::new(0.5, -0.2, -2.0)];
        let grid = DepthGrid::new(&behind, &pose, &k);
        assert!(grid.distance(&k, &Point2::new(159.5, 119.5)).is_none());
    }

    #[test]
    fn surface_rays_point_through_their_pixels_at_the_surface() {
        let (pose, k) = camera();
        let grid = DepthGrid::new(&wall(2.1, 0.01), &pose, &k);
        let pixels = [Point2::new(40.0, 200.0), Point2::new(160.0, 120.0)];
        let rays = surface_rays(&grid, &pose, &k, &pixels);
        for (px, r) in pixels.iter().zip(&rays) {
            let r = r.unwrap();
            let dir = Vector3::new(r.dir[0], r.dir[1], r.dir[2]).cast::<f64>();
            assert!((dir.norm() - 1.0).abs() < 1e-6);
            let hit = pose.translation.vector + dir * r.distance as f64;
            assert!((hit.z - 2.1).abs() < 0.01, "{hit}");
            let back = k.project(&(pose.inverse() * Point3::from(hit))).unwrap();
            assert!((back - px).norm() < 1.0, "{back} {px}");
        }
    }

    #[test]
    fn decisive_keypoints_count_clear_wins_among_the_keypoints_both_see() {
        let a = [Some(0.9), Some(0.5), Some(0.8), None, Some(0.2)];
        let b = [Some(0.5), Some(0.9), Some(0.75), Some(0.9), None];
        // 0.9 vs 0.5 for a, 0.5 vs 0.9 for b, 0.8 vs 0.75 within the margin, the last two
        // seen by one side only.
        assert_eq!(decisive_keypoints(&a, &b, 0.1), (1, 1));
        assert_eq!(decisive_keypoints(&a, &b, 0.01), (2, 1));
        assert_eq!(decisive_keypoints(&b, &a, 0.01), (1, 2));
        assert_eq!(decisive_keypoints(&a, &b, 0.5), (0, 0));
        assert_eq!(decisive_keypoints(&[], &[], 0.1), (0, 0));
        assert!((mean_agreement(&a).unwrap() - 2.4 / 5.0).abs() < 1e-6);
        assert_eq!(mean_agreement(&[]), None);
    }

    /// The mean cosine between the query's descriptors and those rendered along their rays.
    fn descriptor_agreement(query: &[f32], rendered: &[Option<&[f32]>], dim: usize) -> Option<f32> {
        mean_agreement(&keypoint_cosines(query, rendered, dim)?)
    }

    #[test]
    fn agreement_is_the_mean_cosine_with_unseen_keypoints_as_zero() {
        let q = [1.0, 0.0, 0.0, 1.0];
        let same = [2.0, 0.0];
        let orthogonal = [1.0, 0.0];
        assert_eq!(
            descriptor_agreement(&q, &[Some(&same), Some(&[0.0, 3.0])], 2),
            Some(1.0)
        );
        assert_eq!(
            descriptor_agreement(&q, &[Some(&same), Some(&orthogonal)], 2),
            Some(0.5)
        );
        assert_eq!(descriptor_agreement(&q, &[Some(&same), None], 2), Some(0.5));
        assert_eq!(descriptor_agreement(&q, &[None, None], 2), Some(0.0));
        assert_eq!(
            descriptor_agreement(&q, &[Some(&same)], 2),
            None,
            "wrong length"
        );
        assert_eq!(descriptor_agreement(&[], &[], 2), None);
    }
}
