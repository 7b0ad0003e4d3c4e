//! The map's sparse surface points: mapping keypoints with valid depth, lifted to world
//! coordinates and merged on a voxel grid, so that a place seen by many keyframes keeps one
//! point (the mean of the observations in its voxel) instead of one per observation.

use std::collections::HashMap;

use nalgebra::{Point2, Point3};
use neuraloc_data::FrameInfo;

use super::registered::RegisteredDepth;

/// A keypoint of one frame lifted to 3D.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiftedKeypoint {
    /// Index of the keypoint in its frame's feature list.
    pub index: usize,
    /// Depth along the colour camera's axis (metres).
    pub depth: f32,
    pub world: Point3<f64>,
}

/// Keypoints (colour-camera pixels) with a reliable depth, in world coordinates.
pub fn lift_keypoints(
    info: &FrameInfo,
    registered: &RegisteredDepth,
    keypoints: &[[f32; 2]],
    max_relative_step: f32,
) -> Vec<LiftedKeypoint> {
    keypoints
        .iter()
        .enumerate()
        .filter_map(|(index, kp)| {
            let z = registered.at_keypoint(kp[0], kp[1], max_relative_step)?;
            let p_cam = info
                .k_colour
                .unproject(&Point2::new(kp[0] as f64, kp[1] as f64), z as f64);
            Some(LiftedKeypoint {
                index,
                depth: z,
                world: info.pose * p_cam,
            })
        })
        .collect()
}

/// Merges points that fall in the same cubic voxel.
#[derive(Debug, Clone)]
pub struct VoxelMerger {
    voxel: f64,
    cells: HashMap<[i64; 3], ([f64; 3], u32)>,
    /// First-seen order of the cells, so the output does not depend on hash order.
    order: Vec<[i64; 3]>,
}

impl VoxelMerger {
    /// `voxel`: edge length in metres (finite, positive).
    pub fn new(voxel: f64) -> Self {
        assert!(voxel.is_finite() && voxel > 0.0, "voxel size {voxel}");
        Self {
            voxel,
            cells: HashMap::new(),
            order: Vec::new(),
        }
    }

    pub fn add(&mut self, p: &Point3<f64>) {
        if !p.iter().all(|v| v.is_finite()) {
            return;
        }
        let key = [0, 1, 2].map(|a| (p[a] / self.voxel).floor() as i64);
        let entry = self.cells.entry(key).or_insert_with(|| {
            self.order.push(key);
            ([0.0; 3], 0)
        });
        for a in 0..3 {
            entry.0[a] += p[a];
        }
        entry.1 += 1;
    }

    pub fn len(&self) -> usize {
        self.order.len()
    }

    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// The mean of each voxel's points, in first-seen order.
    pub fn points(&self) -> Vec<Point3<f64>> {
        self.order
            .iter()
            .map(|k| {
                let (s, n) = self.cells[k];
                Point3::new(s[0] / n as f64, s[1] / n as f64, s[2] / n as f64)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merges_within_a_voxel_only() {
        let mut m = VoxelMerger::new(0.01);
        m.add(&Point3::new(0.001, 0.002, 0.003));
        m.add(&Point3::new(0.003, 0.004, 0.005));
        m.add(&Point3::new(0.011, 0.0, 0.0));
        m.add(&Point3::new(-0.001, 0.0, 0.0));
        m.add(&Point3::new(f64::NAN, 0.0, 0.0));
        assert_eq!(m.len(), 3);
        let pts = m.points();
        assert!((pts[0] - Point3::new(0.002, 0.003, 0.004)).norm() < 1e-12);
        assert!((pts[1].x - 0.011).abs() < 1e-12);
        assert!((pts[2].x + 0.001).abs() < 1e-12);
    }
}
