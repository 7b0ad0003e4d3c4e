//! Helpers shared by the integration tests.
#![allow(dead_code)]

use nalgebra::Point2;
use neuraloc_data::{Frame, FrameInfo};

/// Median |z_measured - z_predicted| (metres) when the depth of `a` is warped into `b`'s depth
/// camera, and the number of pixels compared. Every `stride`-th pixel of `a` is used.
pub fn median_reprojection_disagreement(a: &Frame, b: &Frame, stride: u32) -> (f64, usize) {
    let t_b_world = b.info.pose_depth().inverse();
    let mut diffs = Vec::new();
    for p in a.world_points(stride) {
        let q = t_b_world * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        let Some(px) = b.info.k_depth.project(&q) else {
            continue;
        };
        if !b.info.k_depth.contains(&px) {
            continue;
        }
        let (u, v) = (px.x.round() as u32, px.y.round() as u32);
        if let Some(z) = b.depth_at(u, v) {
            diffs.push((z as f64 - q.z).abs());
        }
    }
    let n = diffs.len();
    diffs.sort_by(f64::total_cmp);
    (if n == 0 { f64::INFINITY } else { diffs[n / 2] }, n)
}

pub fn pixel_ray_world(info: &FrameInfo, u: f64, v: f64) -> nalgebra::Vector3<f64> {
    info.pose_depth().rotation * info.k_depth.ray_direction(&Point2::new(u, v))
}
