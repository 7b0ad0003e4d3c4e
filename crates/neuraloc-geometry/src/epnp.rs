//! EPnP (Lepetit, Moreno-Noguer and Fua, IJCV 2009): the non-minimal linear absolute-pose
//! solver for n >= 4 points, in f64, written for this crate (kornia-3d's EPnP and `sqpnp` are
//! f32 at their interfaces; see `p3p.rs`). Used by LO-RANSAC as a non-minimal fit of a
//! consensus set. Exact (1e-8) on noise-free sets of 6 or more points; with 4 or 5 points the
//! linearised initialisations can land in a wrong basin (seen in testing), which is one reason
//! RANSAC hypothesises with P3P.
//!
//! The world points are expressed as barycentric combinations of four control points (the
//! centroid and the principal axes), the camera-frame control points are the null space of a
//! 12x12 normal matrix accumulated in one pass, and the null-space coefficients come from the six
//! control-point distances (three linearised initialisations, each polished by Gauss-Newton).
//! The best of them by reprojection error is aligned to the world points by Procrustes.
//! Planar point sets (a vanishing third principal axis) are refused with
//! [`EpnpError::Planar`]: the caller (RANSAC) then keeps its P3P + Levenberg-Marquardt model.

// `!(x > 0.0)` is deliberate throughout: unlike `x <= 0.0` it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::rigid::CamFromWorld;
use nalgebra::{SMatrix, SVector, SymmetricEigen, Vector3};

type Mat12 = SMatrix<f64, 12, 12>;
type Vec12 = SVector<f64, 12>;

/// Why EPnP could not produce a pose.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EpnpError {
    #[error("EPnP needs at least 4 correspondences (got {0})")]
    TooFew(usize),
    #[error("the world points are planar or collinear (principal spreads {0:?})")]
    Planar([f64; 3]),
    #[error("non-finite input or result")]
    NonFinite,
}

/// EPnP on all correspondences. `normalised[i]` is point i's normalised image coordinate
/// (`(u - cx) / fx`, `(v - cy) / fy`), `world[i]` its world position. Returns `T_cam_world`.
pub fn epnp(normalised: &[[f64; 2]], world: &[Vector3<f64>]) -> Result<CamFromWorld, EpnpError> {
    let n = normalised.len().min(world.len());
    let idx: Vec<usize> = (0..n).collect();
    epnp_subset(normalised, world, &idx)
}

/// EPnP on the correspondences listed in `subset`.
pub fn epnp_subset(
    normalised: &[[f64; 2]],
    world: &[Vector3<f64>],
    subset: &[usize],
) -> Result<CamFromWorld, EpnpError> {
    let n = subset.len();
    if n < 4 {
        return Err(EpnpError::TooFew(n));
    }
    let inv_n = 1.0 / n as f64;
    let mut c0 = Vector3::zeros();
    for &i in subset {
        c0 += world[i];
    }
    c0 *= inv_n;
    let mut cov = nalgebra::Matrix3::zeros();
    for &i in subset {
        let d = world[i] - c0;
        cov += d * d.transpose();
    }
    cov *= inv_n;
    if !cov.iter().all(|v| v.is_finite()) || !c0.iter().all(|v| v.is_finite()) {
        return Err(EpnpError::NonFinite);
    }
    let eig = SymmetricEigen::new(cov);
    let spreads = [
        eig.eigenvalues[0].max(0.0),
        eig.eigenvalues[1].max(0.0),
        eig.eigenvalues[2].max(0.0),
    ];
    let largest = spreads[0].max(spreads[1]).max(spreads[2]);
    if !(largest > 0.0) || spreads.iter().any(|&s| s < 1e-8 * largest) {
        return Err(EpnpError::Planar(spreads));
    }
    // Control points c_{1..3} = c0 + sqrt(s_k) v_k; alphas are coordinates in that frame.
    let mut ctrl = [c0; 4];
    let mut axes = [Vector3::zeros(); 3];
    for k in 0..3 {
        let v: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
        let len = spreads[k].sqrt();
        ctrl[k + 1] = c0 + v * len;
        axes[k] = v / len;
    }

    let mut alphas = Vec::with_capacity(n);
    let mut mtm = Mat12::zeros();
    for &i in subset {
        let d = world[i] - c0;
        let a1 = axes[0].dot(&d);
        let a2 = axes[1].dot(&d);
        let a3 = axes[2].dot(&d);
        let a = [1.0 - a1 - a2 - a3, a1, a2, a3];
        alphas.push(a);
        let [u, v] = normalised[i];
        let mut r1 = Vec12::zeros();
        let mut r2 = Vec12::zeros();
        for j in 0..4 {
            r1[3 * j] = a[j];
            r1[3 * j + 2] = -u * a[j];
            r2[3 * j + 1] = a[j];
            r2[3 * j + 2] = -v * a[j];
        }
        mtm += r1 * r1.transpose() + r2 * r2.transpose();
    }
    if !mtm.iter().all(|v| v.is_finite()) {
        return Err(EpnpError::NonFinite);
    }
    let eig = SymmetricEigen::new(mtm);
    let mut order: Vec<usize> = (0..12).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let null: [Vec12; 4] = std::array::from_fn(|k| eig.eigenvectors.column(order[k]).into_owned());

    // L (6 x 10) and rho (6): squared control-point distances as quadratic forms in beta.
    const PAIRS: [(usize, usize); 6] = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];
    let mut l = SMatrix::<f64, 6, 10>::zeros();
    let mut rho = SVector::<f64, 6>::zeros();
    for (p, &(a, b)) in PAIRS.iter().enumerate() {
        let dv: [Vector3<f64>; 4] = std::array::from_fn(|k| {
            Vector3::new(
                null[k][3 * a] - null[k][3 * b],
                null[k][3 * a + 1] - null[k][3 * b + 1],
                null[k][3 * a + 2] - null[k][3 * b + 2],
            )
        });
        let row = [
            dv[0].dot(&dv[0]),
            2.0 * dv[0].dot(&dv[1]),
            dv[1].dot(&dv[1]),
            2.0 * dv[0].dot(&dv[2]),
            2.0 * dv[1].dot(&dv[2]),
            dv[2].dot(&dv[2]),
            2.0 * dv[0].dot(&dv[3]),
            2.0 * dv[1].dot(&dv[3]),
            2.0 * dv[2].dot(&dv[3]),
            dv[3].dot(&dv[3]),
        ];
        for (c, v) in row.iter().enumerate() {
            l[(p, c)] = *v;
        }
        rho[p] = (ctrl[a] - ctrl[b]).norm_squared();
    }

    let mut best: Option<(f64, CamFromWorld)> = None;
    for init in [
        init_four(&l, &rho),
        init_two(&l, &rho),
        init_three(&l, &rho),
    ]
    .into_iter()
    .flatten()
    {
        let beta = gauss_newton(&l, &rho, init);
        let Some(pose) = pose_from_betas(&beta, &null, &alphas, world, subset) else {
            continue;
        };
        let err = reprojection_sq(&pose, normalised, world, subset);
        if err.is_finite() && !matches!(&best, Some((e, _)) if *e <= err) {
            best = Some((err, pose));
        }
    }
    best.map(|(_, p)| p).ok_or(EpnpError::NonFinite)
}

/// Least squares on selected columns of L.
fn solve_columns(
    l: &SMatrix<f64, 6, 10>,
    rho: &SVector<f64, 6>,
    cols: &[usize],
) -> Option<Vec<f64>> {
    let a = nalgebra::DMatrix::from_fn(6, cols.len(), |r, c| l[(r, cols[c])]);
    let b = nalgebra::DVector::from_column_slice(rho.as_slice());
    let x = a.svd(true, true).solve(&b, 1e-12).ok()?;
    x.iter()
        .all(|v| v.is_finite())
        .then(|| x.iter().copied().collect())
}

/// Betas (b11, b12, b13, b14) -> beta with all four null vectors.
fn init_four(l: &SMatrix<f64, 6, 10>, rho: &SVector<f64, 6>) -> Option<[f64; 4]> {
    let x = solve_columns(l, rho, &[0, 1, 3, 6])?;
    let b1 = x[0].abs().sqrt();
    if !(b1 > 0.0) {
        return None;
    }
    let s = if x[0] < 0.0 { -1.0 } else { 1.0 };
    Some([b1, s * x[1] / b1, s * x[2] / b1, s * x[3] / b1])
}

/// Betas (b11, b12, b22) -> two null vectors.
fn init_two(l: &SMatrix<f64, 6, 10>, rho: &SVector<f64, 6>) -> Option<[f64; 4]> {
    let x = solve_columns(l, rho, &[0, 1, 2])?;
    let b1 = x[0].abs().sqrt();
    let b2 = x[2].abs().sqrt();
    if !(b1 > 0.0) {
        return None;
    }
    let sign12 = if x[1] * x[0].signum() < 0.0 {
        -1.0
    } else {
        1.0
    };
    Some([b1, sign12 * b2, 0.0, 0.0])
}

/// Betas (b11, b12, b22, b13, b23) -> three null vectors.
fn init_three(l: &SMatrix<f64, 6, 10>, rho: &SVector<f64, 6>) -> Option<[f64; 4]> {
    let x = solve_columns(l, rho, &[0, 1, 2, 3, 4])?;
    let b1 = x[0].abs().sqrt();
    let b2 = x[2].abs().sqrt();
    if !(b1 > 0.0) {
        return None;
    }
    let s = if x[0] < 0.0 { -1.0 } else { 1.0 };
    let sign12 = if x[1] * s < 0.0 { -1.0 } else { 1.0 };
    Some([b1, sign12 * b2, s * x[3] / b1, 0.0])
}

/// The 10 products (b11, b12, b22, b13, b23, b33, b14, b24, b34, b44).
fn products(b: &[f64; 4]) -> [f64; 10] {
    [
        b[0] * b[0],
        b[0] * b[1],
        b[1] * b[1],
        b[0] * b[2],
        b[1] * b[2],
        b[2] * b[2],
        b[0] * b[3],
        b[1] * b[3],
        b[2] * b[3],
        b[3] * b[3],
    ]
}

/// Gauss-Newton on `L * products(beta) = rho`.
fn gauss_newton(l: &SMatrix<f64, 6, 10>, rho: &SVector<f64, 6>, mut b: [f64; 4]) -> [f64; 4] {
    for _ in 0..10 {
        let p = products(&b);
        let mut jac = SMatrix::<f64, 6, 4>::zeros();
        let mut r = SVector::<f64, 6>::zeros();
        for row in 0..6 {
            let lr: [f64; 10] = std::array::from_fn(|c| l[(row, c)]);
            r[row] = lr.iter().zip(p.iter()).map(|(a, b)| a * b).sum::<f64>() - rho[row];
            jac[(row, 0)] = 2.0 * lr[0] * b[0] + lr[1] * b[1] + lr[3] * b[2] + lr[6] * b[3];
            jac[(row, 1)] = lr[1] * b[0] + 2.0 * lr[2] * b[1] + lr[4] * b[2] + lr[7] * b[3];
            jac[(row, 2)] = lr[3] * b[0] + lr[4] * b[1] + 2.0 * lr[5] * b[2] + lr[8] * b[3];
            jac[(row, 3)] = lr[6] * b[0] + lr[7] * b[1] + lr[8] * b[2] + 2.0 * lr[9] * b[3];
        }
        let jtj = jac.transpose() * jac;
        let jtr = jac.transpose() * r;
        let Some(step) = jtj.cholesky().map(|c| c.solve(&jtr)) else {
            break;
        };
        if !step.iter().all(|v| v.is_finite()) {
            break;
        }
        for k in 0..4 {
            b[k] -= step[k];
        }
        if step.norm() < 1e-14 * (1.0 + b.iter().map(|v| v * v).sum::<f64>().sqrt()) {
            break;
        }
    }
    b
}

/// Camera-frame points from betas, then Procrustes onto the world points.
fn pose_from_betas(
    beta: &[f64; 4],
    null: &[Vec12; 4],
    alphas: &[[f64; 4]],
    world: &[Vector3<f64>],
    subset: &[usize],
) -> Option<CamFromWorld> {
    let x: Vec12 = null[0] * beta[0] + null[1] * beta[1] + null[2] * beta[2] + null[3] * beta[3];
    let ctrl: [Vector3<f64>; 4] =
        std::array::from_fn(|j| Vector3::new(x[3 * j], x[3 * j + 1], x[3 * j + 2]));
    let mut cam: Vec<Vector3<f64>> = alphas
        .iter()
        .map(|a| ctrl[0] * a[0] + ctrl[1] * a[1] + ctrl[2] * a[2] + ctrl[3] * a[3])
        .collect();
    // The null space fixes the solution up to sign: the points must be in front.
    if cam.iter().map(|p| p.z).sum::<f64>() < 0.0 {
        cam.iter_mut().for_each(|p| *p = -*p);
    }
    let pts: Vec<Vector3<f64>> = subset.iter().map(|&i| world[i]).collect();
    procrustes(&pts, &cam)
}

/// Rigid transform taking `from` onto `to` in the least-squares sense (Kabsch / Horn).
pub(crate) fn procrustes(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Option<CamFromWorld> {
    let n = from.len() as f64;
    let cf = from.iter().sum::<Vector3<f64>>() / n;
    let ct = to.iter().sum::<Vector3<f64>>() / n;
    let mut h = nalgebra::Matrix3::zeros();
    for (f, t) in from.iter().zip(to) {
        h += (t - ct) * (f - cf).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = nalgebra::Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    let t = ct - r * cf;
    let pose = CamFromWorld { r, t };
    pose.is_finite().then_some(pose)
}

fn reprojection_sq(
    pose: &CamFromWorld,
    normalised: &[[f64; 2]],
    world: &[Vector3<f64>],
    subset: &[usize],
) -> f64 {
    subset
        .iter()
        .map(|&i| {
            let p = pose.r * world[i] + pose.t;
            if p.z <= 0.0 {
                return 1e6;
            }
            let du = p.x / p.z - normalised[i][0];
            let dv = p.y / p.z - normalised[i][1];
            du * du + dv * dv
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn exact_on_noise_free_problems() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for trial in 0..200 {
            let axis = Vector3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            );
            let r = nalgebra::Rotation3::new(axis * 2.0).into_inner();
            let t = Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 0.5);
            let n = 6 + trial % 40;
            let mut norm = Vec::new();
            let mut world = Vec::new();
            for _ in 0..n {
                let pc = Vector3::new(
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(-1.5..1.5),
                    rng.gen_range(1.0..6.0),
                );
                norm.push([pc.x / pc.z, pc.y / pc.z]);
                world.push(r.transpose() * (pc - t));
            }
            let est = epnp(&norm, &world).unwrap();
            let dr = (est.r - r).abs().max();
            let dt = (est.t - t).norm() / t.norm();
            assert!(dr < 1e-8 && dt < 1e-8, "trial {trial} n {n}: {dr:e} {dt:e}");
        }
    }

    #[test]
    fn refuses_degenerate_sets() {
        let norm = vec![[0.0, 0.0]; 5];
        let world = vec![Vector3::new(1.0, 2.0, 3.0); 5];
        assert!(matches!(epnp(&norm, &world), Err(EpnpError::Planar(_))));
        let planar: Vec<Vector3<f64>> = (0..6)
            .map(|i| Vector3::new(i as f64, (i * i) as f64, 4.0))
            .collect();
        assert!(matches!(
            epnp(&[[0.1, 0.2]; 6], &planar),
            Err(EpnpError::Planar(_))
        ));
        assert_eq!(epnp(&norm[..3], &world[..3]), Err(EpnpError::TooFew(3)));
        let mut nan = world.clone();
        nan[0].x = f64::NAN;
        assert!(epnp(&norm, &nan).is_err());
    }
}
