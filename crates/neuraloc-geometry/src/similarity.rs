//! Similarity transforms (scale, rotation, translation) between two sets of corresponding
//! points, fitted in closed form (Umeyama 1991: SVD of the cross-covariance). This is how two
//! trajectories of the same frames, expressed in different worlds and units (the SfM pseudo
//! ground truth and the depth-tracked poses), are brought into one frame, and how far apart
//! they then are is measured.
//!
//! Written here rather than taken from a crate: it is twenty lines over nalgebra's SVD, and the
//! crates that have it (e.g. point-cloud registration crates) bring their own point types.

use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::Pose;

/// `p_dst = scale * R * p_src + t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Similarity {
    pub scale: f64,
    #[serde(serialize_with = "serialize_rotation")]
    pub rotation: UnitQuaternion<f64>,
    #[serde(serialize_with = "serialize_vector")]
    pub translation: Vector3<f64>,
}

fn serialize_rotation<S: serde::Serializer>(
    q: &UnitQuaternion<f64>,
    s: S,
) -> Result<S::Ok, S::Error> {
    let q = q.into_inner();
    serde::Serialize::serialize(&[q.w, q.i, q.j, q.k], s)
}

fn serialize_vector<S: serde::Serializer>(v: &Vector3<f64>, s: S) -> Result<S::Ok, S::Error> {
    serde::Serialize::serialize(&[v.x, v.y, v.z], s)
}

impl Similarity {
    pub fn identity() -> Self {
        Self {
            scale: 1.0,
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Maps a point of the source world into the destination world.
    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.scale * (self.rotation * p.coords) + self.translation)
    }

    /// Maps a camera pose (`T_world_cam`) of the source world into the destination world: the
    /// camera centre moves as a point, the orientation turns with the world, and the camera's
    /// own axes keep their metric length.
    pub fn apply_pose(&self, pose: &Pose) -> Pose {
        let centre = self.apply(&Point3::from(pose.translation.vector));
        Pose::from_parts(centre.coords.into(), self.rotation * pose.rotation)
    }

    /// The transform from the destination world back to the source world.
    pub fn inverse(&self) -> Self {
        let rotation = self.rotation.inverse();
        Self {
            scale: 1.0 / self.scale,
            rotation,
            translation: -(rotation * self.translation) / self.scale,
        }
    }
}

/// Fits the similarity that maps `src[i]` onto `dst[i]` in the least-squares sense. `None` when
/// there are fewer than three pairs, the lengths differ, or the source points are degenerate
/// (all on one point: no scale or rotation can be told). Collinear points give a valid scale
/// and translation but an arbitrary roll about their line.
pub fn fit_similarity(src: &[Point3<f64>], dst: &[Point3<f64>]) -> Option<Similarity> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let mean = |ps: &[Point3<f64>]| ps.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
    let (mu_s, mu_d) = (mean(src), mean(dst));
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (ds, dd) = (s.coords - mu_s, d.coords - mu_d);
        cov += dd * ds.transpose();
        var_s += ds.norm_squared();
    }
    cov /= n as f64;
    var_s /= n as f64;
    if var_s.is_nan() || var_s <= 1e-18 || !cov.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    // A reflection would fit mirrored data better; a camera trajectory is never mirrored.
    let mut sign = Vector3::new(1.0, 1.0, 1.0);
    if (u * v_t).determinant() < 0.0 {
        sign.z = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&sign) * v_t;
    let scale = svd.singular_values.component_mul(&sign).sum() / var_s;
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let translation = mu_d - scale * (rotation * mu_s);
    Some(Similarity {
        scale,
        rotation,
        translation,
    })
}

/// Fits the scale and translation that map `src[i]` onto `dst[i]` with the rotation given (for
/// trajectories: the mean of the cameras' relative orientations, which the orientations
/// measure far better than the camera centres' shape does). `None` as for [`fit_similarity`].
pub fn fit_scale_translation(
    src: &[Point3<f64>],
    dst: &[Point3<f64>],
    rotation: UnitQuaternion<f64>,
) -> Option<Similarity> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let mean = |ps: &[Point3<f64>]| ps.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
    let (mu_s, mu_d) = (mean(src), mean(dst));
    let (mut num, mut den) = (0.0, 0.0);
    for (s, d) in src.iter().zip(dst) {
        let rs = rotation * (s.coords - mu_s);
        num += (d.coords - mu_d).dot(&rs);
        den += rs.norm_squared();
    }
    if den.is_nan() || den <= 1e-18 || !num.is_finite() {
        return None;
    }
    let scale = num / den;
    Some(Similarity {
        scale,
        rotation,
        translation: mu_d - scale * (rotation * mu_s),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_points(n: usize, seed: u64) -> Vec<Point3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(0.0..3.0),
                )
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_similarity_exactly() {
        let truth = Similarity {
            scale: 0.9914,
            rotation: UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0),
            translation: Vector3::new(0.5, -2.0, 1.25),
        };
        let src = random_points(50, 1);
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let fit = fit_similarity(&src, &dst).unwrap();
        assert!((fit.scale - truth.scale).abs() < 1e-12, "{fit:?}");
        assert!(fit.rotation.angle_to(&truth.rotation) < 1e-12);
        assert!((fit.translation - truth.translation).norm() < 1e-12);
        // The inverse maps back.
        let back = fit.inverse().apply(&dst[7]);
        assert!((back - src[7]).norm() < 1e-12);
    }

    #[test]
    fn poses_move_with_the_world_and_keep_their_axes() {
        let s = Similarity {
            scale: 2.0,
            rotation: UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            translation: Vector3::new(1.0, 0.0, 0.0),
        };
        let pose = Pose::from_parts(
            Vector3::new(1.0, 0.0, 0.0).into(),
            UnitQuaternion::identity(),
        );
        let moved = s.apply_pose(&pose);
        // Centre (1,0,0) -> rotated (0,1,0) -> scaled (0,2,0) -> shifted (1,2,0).
        assert!((moved.translation.vector - Vector3::new(1.0, 2.0, 0.0)).norm() < 1e-12);
        assert!(moved.rotation.angle_to(&s.rotation) < 1e-12);
    }

    #[test]
    fn with_the_rotation_given_scale_and_translation_are_exact() {
        let truth = Similarity {
            scale: 1.02,
            rotation: UnitQuaternion::from_euler_angles(-0.2, 0.4, 1.0),
            translation: Vector3::new(-1.0, 0.5, 2.0),
        };
        let src = random_points(20, 5);
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let fit = fit_scale_translation(&src, &dst, truth.rotation).unwrap();
        assert!((fit.scale - truth.scale).abs() < 1e-12);
        assert!((fit.translation - truth.translation).norm() < 1e-12);
        assert!(fit_scale_translation(&src[..2], &dst[..2], truth.rotation).is_none());
    }

    #[test]
    fn refuses_too_few_or_degenerate_points() {
        let p = random_points(3, 2);
        assert!(fit_similarity(&p[..2], &p[..2]).is_none());
        assert!(fit_similarity(&p, &p[..2]).is_none());
        let same = vec![Point3::new(1.0, 1.0, 1.0); 5];
        assert!(fit_similarity(&same, &same).is_none());
    }

    #[test]
    fn noise_gives_a_least_squares_fit_close_to_the_truth() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let truth = Similarity {
            scale: 1.01,
            rotation: UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
            translation: Vector3::new(0.0, 1.0, 0.0),
        };
        let src = random_points(500, 4);
        let dst: Vec<_> = src
            .iter()
            .map(|p| {
                truth.apply(p)
                    + Vector3::new(
                        rng.gen_range(-0.01..0.01),
                        rng.gen_range(-0.01..0.01),
                        rng.gen_range(-0.01..0.01),
                    )
            })
            .collect();
        let fit = fit_similarity(&src, &dst).unwrap();
        assert!((fit.scale - truth.scale).abs() < 1e-3, "{}", fit.scale);
        assert!(fit.rotation.angle_to(&truth.rotation) < 1e-3);
    }
}
