//! Seeded synthetic problems for tests and the benchmark: absolute-pose problems (random camera,
//! points spread over the image at random depths, Gaussian pixel noise, uniformly random
//! outlier pixels) and sparse assignment problems (a few candidates per row).
//!
//! The camera is deliberately not square-pixel and not centred (fx != fy, off-centre principal
//! point) so that every consumer of the intrinsics is exercised.

use crate::camera::Intrinsics;
use crate::rigid::CamFromWorld;
use crate::Pose;
use nalgebra::{Point2, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How to generate a [`PnpProblem`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PnpProblemSpec {
    pub n: usize,
    pub outlier_ratio: f64,
    /// Standard deviation of the pixel noise on inliers.
    pub noise_px: f64,
    pub intrinsics: Intrinsics,
    /// Depth range of the points along the optical axis (scene units).
    pub min_depth: f64,
    pub max_depth: f64,
}

impl Default for PnpProblemSpec {
    fn default() -> Self {
        Self {
            n: 1000,
            outlier_ratio: 0.5,
            noise_px: 1.0,
            intrinsics: Intrinsics {
                fx: 520.0,
                fy: 535.0,
                cx: 318.7,
                cy: 243.1,
                width: 640,
                height: 480,
            },
            min_depth: 1.0,
            max_depth: 6.0,
        }
    }
}

/// One absolute-pose problem with its ground truth.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PnpProblem {
    pub intrinsics: Intrinsics,
    pub pixels: Vec<Point2<f64>>,
    pub world: Vec<Point3<f64>>,
    /// Whether correspondence i was generated as an inlier.
    pub is_inlier: Vec<bool>,
    pub t_world_cam: Pose,
    /// Median depth of the points in the true camera: the unit of the translation error.
    pub scene_depth: f64,
}

/// Standard normal sample (Box-Muller), so that the library needs no distribution crate.
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Uniformly distributed rotation (normalised Gaussian quaternion).
fn random_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
    loop {
        let q = Quaternion::new(normal(rng), normal(rng), normal(rng), normal(rng));
        if q.norm() > 1e-6 {
            return UnitQuaternion::from_quaternion(q);
        }
    }
}

impl PnpProblem {
    pub fn generate(spec: &PnpProblemSpec, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let k = spec.intrinsics;
        let centre = Vector3::new(
            rng.gen_range(-2.0..2.0),
            rng.gen_range(-2.0..2.0),
            rng.gen_range(-2.0..2.0),
        );
        let t_world_cam = Pose::from_parts(Translation3::from(centre), random_rotation(&mut rng));
        let n_out = (spec.n as f64 * spec.outlier_ratio).round() as usize;
        let (w, h) = (k.width as f64, k.height as f64);
        let mut pixels = Vec::with_capacity(spec.n);
        let mut world = Vec::with_capacity(spec.n);
        let mut is_inlier = Vec::with_capacity(spec.n);
        let mut depths = Vec::with_capacity(spec.n);
        for i in 0..spec.n {
            let px = Point2::new(rng.gen_range(-0.5..w - 0.5), rng.gen_range(-0.5..h - 0.5));
            let z = rng.gen_range(spec.min_depth..spec.max_depth);
            depths.push(z);
            world.push(t_world_cam * k.unproject(&px, z));
            // The outliers are a random subset; their pixels anywhere in the image.
            let outlier = i < n_out;
            if outlier {
                pixels.push(Point2::new(
                    rng.gen_range(-0.5..w - 0.5),
                    rng.gen_range(-0.5..h - 0.5),
                ));
            } else {
                pixels.push(Point2::new(
                    px.x + spec.noise_px * normal(&mut rng),
                    px.y + spec.noise_px * normal(&mut rng),
                ));
            }
            is_inlier.push(!outlier);
        }
        // Shuffle so that outliers are not a prefix (Fisher-Yates on all arrays together).
        for i in (1..spec.n).rev() {
            let j = rng.gen_range(0..=i);
            pixels.swap(i, j);
            world.swap(i, j);
            is_inlier.swap(i, j);
        }
        depths.sort_by(f64::total_cmp);
        let scene_depth = if depths.is_empty() {
            1.0
        } else {
            depths[depths.len() / 2]
        };
        Self {
            intrinsics: k,
            pixels,
            world,
            is_inlier,
            t_world_cam,
            scene_depth,
        }
    }

    /// (rotation error in degrees, camera-centre error relative to the scene depth).
    pub fn errors(&self, estimate: &Pose) -> (f64, f64) {
        let m = crate::metrics::pose_error(estimate, &self.t_world_cam);
        (m.rot_deg, m.trans_cm / 100.0 / self.scene_depth)
    }

    /// Ground truth as world-to-camera (R, t).
    pub fn truth_cam_world(&self) -> CamFromWorld {
        CamFromWorld::from_world_cam(&self.t_world_cam)
    }
}

/// A sparse assignment problem: each row has `per_row` distinct random candidate columns with
/// scores in [0, 1).
pub fn sparse_assignment_problem(
    rows: usize,
    cols: usize,
    per_row: usize,
    seed: u64,
) -> Vec<(usize, usize, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let per_row = per_row.min(cols);
    let mut out = Vec::with_capacity(rows * per_row);
    let mut picked = Vec::with_capacity(per_row);
    for r in 0..rows {
        picked.clear();
        while picked.len() < per_row {
            let c = rng.gen_range(0..cols);
            if !picked.contains(&c) {
                picked.push(c);
            }
        }
        for &c in &picked {
            out.push((r, c, rng.gen_range(0.0..1.0)));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inliers_reproject_and_generation_is_seeded() {
        let spec = PnpProblemSpec {
            n: 100,
            noise_px: 0.0,
            ..PnpProblemSpec::default()
        };
        let p = PnpProblem::generate(&spec, 3);
        assert_eq!(p.is_inlier.iter().filter(|&&b| !b).count(), 50);
        let t_cam_world = p.t_world_cam.inverse();
        for i in (0..100).filter(|&i| p.is_inlier[i]) {
            let q = p.intrinsics.project(&(t_cam_world * p.world[i])).unwrap();
            assert!((q - p.pixels[i]).norm() < 1e-9);
        }
        let again = PnpProblem::generate(&spec, 3);
        assert_eq!(again.pixels, p.pixels);
        assert!(PnpProblem::generate(&spec, 4).pixels != p.pixels);
    }
}
