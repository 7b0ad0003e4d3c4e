//! The map's sparse surface points: mapping keypoints with valid depth, lifted to world
//! coordinates, kept per keyframe (each with that keyframe's own depth and pose) and thinned to
//! a budget so that they spread over the keyframe's image.
//!
//! Why not one merged point per place: the poses of mapping frames disagree with each other by
//! a couple of centimetres (the ground truth's own error, see `neuraloc_data::consistency`), and
//! averaging the observations of many frames gives a point cloud that no single camera agrees
//! with. Localizing against one keyframe's own points was 0.5 cm more accurate on redkitchen.

use nalgebra::{Point2, Point3};
use neuraloc_data::FrameInfo;

use super::registered::RegisteredDepth;
use crate::geometry::{Intrinsics, Pose, RadialDistortion};

/// A keypoint of one frame lifted to 3D.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiftedKeypoint {
    /// Index of the keypoint in its frame's feature list.
    pub index: usize,
    /// Depth along the colour camera's axis (metres).
    pub depth: f32,
    pub world: Point3<f64>,
    /// Other mapping frames whose observation of it placed its depth
    /// (`mapping::triangulate`); 0: the sensor's depth alone.
    pub confirmations: u16,
}

/// One observed keypoint of a colour camera (`k`, `pose`) lifted to the world: its depth at
/// the pinhole pixel of its ray (the registered depth is indexed by pinhole pixels too: it was
/// splatted with the pinhole projection) and the point there; `None` without a reliable depth.
pub fn lift_keypoint(
    k: &Intrinsics,
    pose: &Pose,
    registered: &RegisteredDepth,
    distortion: &RadialDistortion,
    keypoint: [f32; 2],
    max_relative_step: f32,
) -> Option<(f32, Point3<f64>)> {
    let ideal = distortion.undistort_keypoint(k, keypoint);
    let z = registered.at_keypoint(ideal[0], ideal[1], max_relative_step)?;
    let p_cam = k.unproject(&Point2::new(ideal[0] as f64, ideal[1] as f64), z as f64);
    Some((z, pose * p_cam))
}

/// Keypoints (observed colour-camera pixels) with a reliable depth, in world coordinates, lifted
/// along their rays under the camera's `distortion`.
pub fn lift_keypoints(
    info: &FrameInfo,
    registered: &RegisteredDepth,
    keypoints: &[[f32; 2]],
    distortion: &RadialDistortion,
    max_relative_step: f32,
) -> Vec<LiftedKeypoint> {
    keypoints
        .iter()
        .enumerate()
        .filter_map(|(index, kp)| {
            let (depth, world) = lift_keypoint(
                &info.k_colour,
                &info.pose,
                registered,
                distortion,
                *kp,
                max_relative_step,
            )?;
            Some(LiftedKeypoint {
                index,
                depth,
                world,
                confirmations: 0,
            })
        })
        .collect()
}

/// The surface points of one keyframe: at most `cap` of its lifted keypoints, first one in
/// each cell of a grid of about `cap` cells over the image (so that they cover it, which keeps
/// PnP well conditioned), then the remaining ones. In both passes a point other mapping frames
/// observed (`confirmations > 0`, see `mapping::triangulate`) comes before one nobody else saw,
/// and the best score first among equals: a confirmed point's depth agrees with the poses, and
/// a keypoint found again from other views is one a query finds too. (Redkitchen under the SfM
/// poses, the same trained field: 0.49 -> 0.46 cm median, 2,240 of about 2,800 points kept per
/// keyframe.)
/// `lifted` is in the keypoints' order (best score first), the chosen points keep it;
/// `keypoints` are their pixels.
pub fn keyframe_points(
    lifted: &[LiftedKeypoint],
    keypoints: &[[f32; 2]],
    width: u32,
    height: u32,
    cap: usize,
) -> Vec<LiftedKeypoint> {
    if lifted.len() <= cap {
        return lifted.to_vec();
    }
    let cell = ((width as f64 * height as f64) / cap.max(1) as f64)
        .sqrt()
        .max(1.0);
    let cols = (width as f64 / cell).ceil().max(1.0) as usize;
    let rows = (height as f64 / cell).ceil().max(1.0) as usize;
    let mut taken = vec![false; cols * rows];
    let mut chosen = vec![false; lifted.len()];
    let mut count = 0;
    let mut order: Vec<usize> = (0..lifted.len()).collect();
    order.sort_by_key(|&i| (lifted[i].confirmations == 0, i));
    for &i in &order {
        let l = &lifted[i];
        let [x, y] = keypoints[l.index];
        let cx = ((x.max(0.0) as f64 / cell) as usize).min(cols - 1);
        let cy = ((y.max(0.0) as f64 / cell) as usize).min(rows - 1);
        if !taken[cy * cols + cx] && count < cap {
            taken[cy * cols + cx] = true;
            chosen[i] = true;
            count += 1;
        }
    }
    for &i in &order {
        let c = &mut chosen[i];
        if count >= cap {
            break;
        }
        if !*c {
            *c = true;
            count += 1;
        }
    }
    lifted
        .iter()
        .zip(&chosen)
        .filter(|(_, c)| **c)
        .map(|(l, _)| *l)
        .collect()
}

/// Bytes per stored surface point (three u16 coordinates).
pub const BYTES_PER_POINT: usize = 6;
/// More points than this per keyframe add little: localization's candidate grid has about as
/// many cells.
pub const MAX_POINTS_PER_KEYFRAME: usize = 4096;
/// Fewer than this per keyframe and PnP starves; a budget too small for it is exceeded.
pub const MIN_POINTS_PER_KEYFRAME: usize = 256;

/// The per-keyframe point cap that keeps the map within `budget` bytes when everything else
/// (field, keyframes) takes `other_bytes`, clamped to
/// `MIN_POINTS_PER_KEYFRAME..=MAX_POINTS_PER_KEYFRAME`.
pub fn points_per_keyframe(budget: usize, other_bytes: usize, keyframes: usize) -> usize {
    let left = budget.saturating_sub(other_bytes);
    (left / (BYTES_PER_POINT * keyframes.max(1)))
        .clamp(MIN_POINTS_PER_KEYFRAME, MAX_POINTS_PER_KEYFRAME)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lifted(n: usize) -> (Vec<LiftedKeypoint>, Vec<[f32; 2]>) {
        // Best scores crowd the top-left corner; the rest are spread over a 64x48 image.
        let kps: Vec<[f32; 2]> = (0..n)
            .map(|i| {
                if i < n / 2 {
                    [(i % 4) as f32, (i / 4 % 4) as f32]
                } else {
                    [(i * 7 % 64) as f32, (i * 13 % 48) as f32]
                }
            })
            .collect();
        let l = (0..n)
            .map(|i| LiftedKeypoint {
                index: i,
                depth: 1.0,
                world: Point3::new(i as f64, 0.0, 1.0),
                confirmations: 0,
            })
            .collect();
        (l, kps)
    }

    #[test]
    fn keeps_everything_under_the_cap() {
        let (l, k) = lifted(40);
        let p = keyframe_points(&l, &k, 64, 48, 40);
        assert_eq!(p.len(), 40);
        assert_eq!(p[39].world.x, 39.0, "in keypoint order");
    }

    #[test]
    fn thinning_spreads_over_the_image_and_fills_the_cap() {
        let (l, k) = lifted(400);
        let p = keyframe_points(&l, &k, 64, 48, 48);
        assert_eq!(p.len(), 48);
        // The 200 best are all in a 4x4 corner: spreading keeps only one of them per cell
        // (the corner is one cell of 8x8 pixels), not the first 48 by score.
        let corner = p.iter().filter(|q| q.world.x < 200.0).count();
        assert!(corner <= 2, "{corner} points from the crowded corner");
        assert!(
            p.iter().any(|q| q.world.x == 0.0),
            "the best keypoint is kept"
        );
    }

    #[test]
    fn confirmed_points_are_kept_before_unconfirmed_ones_but_coverage_comes_first() {
        // Ten keypoints crowd the top-left corner, best score first; only the three worst of
        // them were confirmed by other frames. One more keypoint, unconfirmed, sits in the
        // far corner. A cap of 3 on a 64x48 image makes a grid of 2x2 cells.
        let (mut l, mut k) = lifted(11);
        for (i, p) in l.iter_mut().enumerate() {
            p.confirmations = u16::from((7..10).contains(&i));
        }
        for (i, px) in k.iter_mut().enumerate() {
            *px = if i < 10 {
                [i as f32, 1.0]
            } else {
                [60.0, 44.0]
            };
        }
        let kept: Vec<usize> = keyframe_points(&l, &k, 64, 48, 3)
            .iter()
            .map(|p| p.index)
            .collect();
        // The corner's cell takes its first confirmed point, the far cell its only point, and
        // the last place goes to the next confirmed point, not to the best scores 0 and 1.
        assert_eq!(kept, vec![7, 8, 10]);
        // Without confirmations: the best score per cell, then the best remaining.
        for p in l.iter_mut() {
            p.confirmations = 0;
        }
        let kept: Vec<usize> = keyframe_points(&l, &k, 64, 48, 3)
            .iter()
            .map(|p| p.index)
            .collect();
        assert_eq!(kept, vec![0, 1, 10]);
    }

    #[test]
    fn the_cap_follows_the_budget() {
        assert_eq!(points_per_keyframe(8_000_000, 6_800_000, 100), 2000);
        assert_eq!(
            points_per_keyframe(8_000_000, 9_000_000, 100),
            MIN_POINTS_PER_KEYFRAME
        );
        assert_eq!(
            points_per_keyframe(100_000_000, 0, 10),
            MAX_POINTS_PER_KEYFRAME
        );
    }
}
