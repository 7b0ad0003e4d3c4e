//! `CamFromWorld`: a world-to-camera rigid transform kept as a plain 3x3 matrix and a vector.
//! The solvers and the RANSAC scoring loop apply the transform millions of times, where a
//! matrix beats a quaternion; conversion to the crate's [`Pose`] (camera-to-world) happens once,
//! at the end.

use crate::Pose;
use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// `T_cam_world` as (R, t): `p_cam = R * p_world + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CamFromWorld {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

impl CamFromWorld {
    pub fn identity() -> Self {
        Self {
            r: Matrix3::identity(),
            t: Vector3::zeros(),
        }
    }

    /// From a camera-to-world pose (`T_world_cam`).
    pub fn from_world_cam(t_world_cam: &Pose) -> Self {
        let inv = t_world_cam.inverse();
        Self {
            r: inv.rotation.to_rotation_matrix().into_inner(),
            t: inv.translation.vector,
        }
    }

    /// The camera-to-world pose (`T_world_cam`). The rotation goes through the nearest
    /// quaternion, so a slightly non-orthonormal `r` (from a solver) yields an exact rotation.
    pub fn to_world_cam(&self) -> Pose {
        self.to_cam_world().inverse()
    }

    /// The world-to-camera transform as an isometry (`T_cam_world`).
    pub fn to_cam_world(&self) -> Pose {
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&self.r));
        Pose::from_parts(Translation3::from(self.t), q)
    }

    /// Whether every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.r.iter().chain(self.t.iter()).all(|v| v.is_finite())
    }

    /// Left update by a small motion: rotation vector `omega` and translation `v`, both in the
    /// camera frame: `p' = Exp(omega) * p + v`. This is the 6-DoF parametrisation the
    /// refinement's Jacobian is written for.
    pub fn left_update(&self, omega: &Vector3<f64>, v: &Vector3<f64>) -> Self {
        let dr = Rotation3::new(*omega).into_inner();
        Self {
            r: dr * self.r,
            t: dr * self.t + v,
        }
    }

    /// Projects the rotation onto SO(3) (SVD), for results of linear solvers.
    pub fn orthonormalised(&self) -> Self {
        let svd = self.r.svd(true, true);
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        let mut r = u * vt;
        if r.determinant() < 0.0 {
            let mut u2 = u;
            u2.column_mut(2).neg_mut();
            r = u2 * vt;
        }
        Self { r, t: self.t }
    }
}
