//! Rigid transforms: the `Pose` alias, construction from untrusted 4x4 matrices with the checks
//! that dataset files need (finite, rotation orthonormal, right-handed, last row 0 0 0 1), and
//! the quaternion form used in reports.

use nalgebra::{Isometry3, Matrix3, Matrix4, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A rigid transform in f64. As a camera pose it maps camera coordinates to world coordinates
/// (`T_world_cam`).
pub type Pose = Isometry3<f64>;

/// Why a 4x4 matrix is not a rigid transform.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    #[error("the matrix has non-finite entries (NaN or INF)")]
    NonFinite,
    #[error("the last row is not 0 0 0 1 (found {0:?})")]
    NotAffine([f64; 4]),
    #[error("the rotation part is not orthonormal (max |R^T R - I| = {0:.3e})")]
    NotOrthonormal(f64),
    #[error("the rotation part is a reflection or singular (det = {0:.4})")]
    NotRightHanded(f64),
}

/// Tolerance on `R^T R - I` for rotations read from text files: poses are often written with
/// 6-8 significant digits, and KinectFusion drifts slightly from orthonormality.
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-3;

/// Builds a pose from a 4x4 homogeneous matrix, refusing anything that is not rigid within
/// [`ORTHONORMAL_TOLERANCE`]. The rotation is re-orthonormalised (nearest rotation through the
/// quaternion) so that downstream maths sees an exact rotation.
pub fn pose_from_matrix(m: &Matrix4<f64>) -> Result<Pose, PoseError> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(PoseError::NonFinite);
    }
    let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    let expected = [0.0, 0.0, 0.0, 1.0];
    if last.iter().zip(expected).any(|(a, b)| (a - b).abs() > 1e-6) {
        return Err(PoseError::NotAffine(last));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let det = r.determinant();
    if det <= 0.0 {
        return Err(PoseError::NotRightHanded(det));
    }
    let deviation = (r.transpose() * r - Matrix3::identity()).abs().max();
    if deviation > ORTHONORMAL_TOLERANCE {
        return Err(PoseError::NotOrthonormal(deviation));
    }
    let rotation = UnitQuaternion::from_matrix(&r);
    let t = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    Ok(Isometry3::from_parts(Translation3::from(t), rotation))
}

/// Builds a pose from a translation and a quaternion given as (qw, qx, qy, qz), as TUM and most
/// trajectory files write them. The quaternion is normalised; a zero or non-finite one is refused.
pub fn pose_from_quaternion(t: [f64; 3], q_wxyz: [f64; 4]) -> Result<Pose, PoseError> {
    if t.iter().chain(q_wxyz.iter()).any(|v| !v.is_finite()) {
        return Err(PoseError::NonFinite);
    }
    let q = Quaternion::new(q_wxyz[0], q_wxyz[1], q_wxyz[2], q_wxyz[3]);
    let norm = q.norm();
    if norm < 1e-9 {
        return Err(PoseError::NotOrthonormal(1.0));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// The pose as `[qw, qx, qy, qz, tx, ty, tz]`, with qw >= 0 so that the output is unique.
pub fn pose_to_wxyz_t(pose: &Pose) -> [f64; 7] {
    let q = pose.rotation.into_inner();
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    let t = pose.translation.vector;
    [s * q.w, s * q.i, s * q.j, s * q.k, t.x, t.y, t.z]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_rigid_and_round_trips() {
        let pose = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.3, -0.2, 1.1));
        let back = pose_from_matrix(&pose.to_homogeneous()).unwrap();
        assert!((back.to_homogeneous() - pose.to_homogeneous()).abs().max() < 1e-12);
        let q = pose_to_wxyz_t(&pose);
        let again = pose_from_quaternion([q[4], q[5], q[6]], [q[0], q[1], q[2], q[3]]).unwrap();
        assert!((again.to_homogeneous() - pose.to_homogeneous()).abs().max() < 1e-12);
    }

    #[test]
    fn refuses_non_rigid() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = f64::NAN;
        assert_eq!(pose_from_matrix(&m), Err(PoseError::NonFinite));
        let mut m = Matrix4::identity();
        m[(0, 0)] = 2.0;
        assert!(matches!(
            pose_from_matrix(&m),
            Err(PoseError::NotOrthonormal(_))
        ));
        let mut m = Matrix4::identity();
        m[(0, 0)] = -1.0;
        assert!(matches!(
            pose_from_matrix(&m),
            Err(PoseError::NotRightHanded(_))
        ));
        let mut m = Matrix4::identity();
        m[(3, 0)] = 1.0;
        assert!(matches!(pose_from_matrix(&m), Err(PoseError::NotAffine(_))));
        assert!(pose_from_matrix(&Matrix4::zeros()).is_err());
    }
}
