//! The minimal absolute-pose solver: P3P after the idea of Lambda Twist (Persson and Nordberg,
//! ECCV 2018), written for this crate. Up to four poses from three bearing / world point pairs.
//!
//! Why our own (crates.io options read before writing it, not benchmarked, since neither meets
//! the f64 requirement): `kornia-3d` 0.2 (AP3P, EPnP, LM, RANSAC with SPRT) computes in f32
//! and pulls `faer`, `kiddo`, `kornia-imgproc` and nalgebra 0.35 next to our 0.33; `sqpnp` 0.4
//! is non-minimal only, takes and returns glam f32 vectors and pulls nalgebra 0.34. This crate
//! must stay f64 and dependency-light. The derivation:
//!
//! With unit bearings `y_i` and unknown depths `lambda_i`, the three distance constraints are
//! quadratic forms `L^T M_ij L = a_ij` (`a_ij = |X_i - X_j|^2`). Eliminating the right-hand sides
//! gives two homogeneous conics `D1 = a23 M12 - a12 M23` and `D2 = a23 M13 - a13 M23`. Every
//! solution lies on each member of the pencil `D1 + g D2`; the degenerate members (a cubic in
//! `g`) are pairs of planes through the origin. Splitting the most indefinite degenerate member
//! into its two planes reduces the problem to one quadratic per plane. The depths are then
//! polished by Gauss-Newton on the three original constraints, and the rotation follows from
//! the triad of difference vectors.

// `!(x > 0.0)` is deliberate throughout: unlike `x <= 0.0` it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::rigid::CamFromWorld;
use nalgebra::{Matrix3, Vector3};

/// Up to four solutions, stored inline so that RANSAC does not allocate per sample.
#[derive(Debug, Clone, Copy)]
pub struct P3pSolutions {
    poses: [CamFromWorld; 4],
    len: usize,
}

impl P3pSolutions {
    fn new() -> Self {
        Self {
            poses: [CamFromWorld::identity(); 4],
            len: 0,
        }
    }
    fn push(&mut self, p: CamFromWorld) {
        if self.len < 4 {
            self.poses[self.len] = p;
            self.len += 1;
        }
    }
    pub fn as_slice(&self) -> &[CamFromWorld] {
        &self.poses[..self.len]
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Solves P3P. `bearings` are viewing directions in the camera frame (any positive scale), `world`
/// the matching points. Returns every real solution with all three points in front of the
/// camera; none for degenerate input (collinear or coincident points, parallel bearings,
/// non-finite values).
pub fn p3p(bearings: &[Vector3<f64>; 3], world: &[Vector3<f64>; 3]) -> P3pSolutions {
    let mut out = P3pSolutions::new();
    let mut y = [Vector3::zeros(); 3];
    for (yi, b) in y.iter_mut().zip(bearings) {
        let n = b.norm();
        if !(n.is_finite() && n > 0.0) {
            return out;
        }
        *yi = b / n;
    }
    if world.iter().any(|x| !x.iter().all(|v| v.is_finite())) {
        return out;
    }
    let d12 = world[0] - world[1];
    let d13 = world[0] - world[2];
    let d23 = world[1] - world[2];
    let (a12, a13, a23) = (d12.norm_squared(), d13.norm_squared(), d23.norm_squared());
    let scale = a12.max(a13).max(a23);
    let normal = d12.cross(&d13);
    // Collinear (or coincident) world points: the rotation about their line is unobservable.
    if !(scale > 0.0) || normal.norm_squared() < 1e-20 * scale * scale {
        return out;
    }
    let (b12, b13, b23) = (y[0].dot(&y[1]), y[0].dot(&y[2]), y[1].dot(&y[2]));
    if b12.abs() > 1.0 - 1e-14 || b13.abs() > 1.0 - 1e-14 || b23.abs() > 1.0 - 1e-14 {
        return out;
    }
    // Work in units of the largest distance so that every threshold below is relative.
    let inv = 1.0 / scale;
    let (a12n, a13n, a23n) = (a12 * inv, a13 * inv, a23 * inv);
    let m12 = Matrix3::new(1.0, -b12, 0.0, -b12, 1.0, 0.0, 0.0, 0.0, 0.0);
    let m13 = Matrix3::new(1.0, 0.0, -b13, 0.0, 0.0, 0.0, -b13, 0.0, 1.0);
    let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, -b23, 0.0, -b23, 1.0);
    let d1 = m12 * a23n - m23 * a12n;
    let d2 = m13 * a23n - m23 * a13n;

    let Some(split) = degenerate_member(&d1, &d2) else {
        return out;
    };
    let x_inv = match Matrix3::from_columns(&[d12, d13, normal]).try_inverse() {
        Some(m) => m,
        None => return out,
    };
    let constraint_sum = m12 + m13 + m23;
    let a_sum = a12n + a13n + a23n;
    for plane in split.planes.iter().take(split.count) {
        // Eliminate the depth with the largest plane coefficient: lambda_k = wi li + wj lj.
        let k = plane.iamax();
        let (i, j) = ((k + 1) % 3, (k + 2) % 3);
        let wi = -plane[i] / plane[k];
        let wj = -plane[j] / plane[k];
        // lambda = lj * (tau * e + f), tau = li / lj.
        let mut e = Vector3::zeros();
        e[i] = 1.0;
        e[k] = wi;
        let mut f = Vector3::zeros();
        f[j] = 1.0;
        f[k] = wj;
        // Either pencil generator vanishes on the solutions; take the better conditioned one
        // on this plane (one of them may vanish identically there).
        let (qa, qb, qc) = {
            let c1 = quad_on_line(&d1, &e, &f);
            let c2 = quad_on_line(&d2, &e, &f);
            let n1 = c1.0.abs().max(c1.1.abs()).max(c1.2.abs());
            let n2 = c2.0.abs().max(c2.1.abs()).max(c2.2.abs());
            if n1 >= n2 {
                c1
            } else {
                c2
            }
        };
        let (roots, nroots) = real_quadratic_roots(qa, qb, qc);
        for &tau in roots.iter().take(nroots) {
            if !(tau > 0.0) {
                continue;
            }
            let v = e * tau + f;
            let s = v.dot(&(constraint_sum * v));
            if !(s > 0.0) {
                continue;
            }
            let lj = (a_sum / s).sqrt();
            let mut lam = v * lj;
            if lam.iter().any(|&l| !(l > 0.0)) {
                continue;
            }
            refine_depths(&mut lam, [a12n, a13n, a23n], [b12, b13, b23]);
            let lam = lam * scale.sqrt();
            if lam.iter().any(|&l| !(l > 0.0 && l.is_finite())) {
                continue;
            }
            let v1 = y[0] * lam[0] - y[1] * lam[1];
            let v2 = y[0] * lam[0] - y[2] * lam[2];
            let yy = Matrix3::from_columns(&[v1, v2, v1.cross(&v2)]);
            let r = yy * x_inv;
            let t = y[0] * lam[0] - r * world[0];
            let pose = CamFromWorld { r, t };
            if pose.is_finite() {
                out.push(pose);
            }
        }
    }
    out
}

/// The two planes of a degenerate pencil member.
struct Split {
    planes: [Vector3<f64>; 2],
    count: usize,
}

/// Finds the degenerate member of `d1 + g d2` that is most clearly a pair of real planes, and
/// splits it.
fn degenerate_member(d1: &Matrix3<f64>, d2: &Matrix3<f64>) -> Option<Split> {
    // det(A + gB) = det A + g tr(adj(A) B) + g^2 tr(adj(B) A) + g^3 det B.
    let adj1 = adjugate(d1);
    let adj2 = adjugate(d2);
    let c0 = d1.determinant();
    let c1 = (adj1 * d2).trace();
    let c2 = (adj2 * d1).trace();
    let c3 = d2.determinant();
    let (roots, n) = real_cubic_roots(c3, c2, c1, c0);
    let mut candidates: [Matrix3<f64>; 4] = [Matrix3::zeros(); 4];
    let mut m = 0;
    for &g in roots.iter().take(n) {
        candidates[m] = d1 + d2 * g;
        m += 1;
    }
    // A vanishing cubic term means d2 itself is (nearly) degenerate: the member at g = inf.
    let cmax = c0.abs().max(c1.abs()).max(c2.abs()).max(c3.abs());
    if c3.abs() <= 1e-10 * cmax {
        candidates[m] = *d2;
        m += 1;
    }
    let mut best: Option<(f64, Split)> = None;
    for d0 in candidates.iter().take(m) {
        if let Some((quality, split)) = split_planes(d0) {
            if !matches!(&best, Some((q, _)) if *q >= quality) {
                best = Some((quality, split));
            }
        }
    }
    best.map(|(_, s)| s)
}

/// Splits a rank-2 symmetric matrix `D = s1 e1 e1^T + s2 e2 e2^T` with `s1 s2 < 0` into the two
/// planes `(e1 -+ sqrt(-s2/s1) e2) . L = 0`. Returns a quality (ratio of the smaller to the
/// larger eigenvalue magnitude, 0 when semidefinite) and the planes.
fn split_planes(d: &Matrix3<f64>) -> Option<(f64, Split)> {
    let norm = d.norm();
    if !(norm > 0.0 && norm.is_finite()) {
        return None;
    }
    let d = d / norm;
    let tr = d.trace();
    let minors = d[(0, 0)] * d[(1, 1)] - d[(0, 1)] * d[(1, 0)] + d[(0, 0)] * d[(2, 2)]
        - d[(0, 2)] * d[(2, 0)]
        + d[(1, 1)] * d[(2, 2)]
        - d[(1, 2)] * d[(2, 1)];
    // With the third eigenvalue zero: s^2 - tr s + minors = 0, and s1 s2 = minors < 0.
    if !(minors < 0.0) {
        return None;
    }
    let disc = (tr * tr - 4.0 * minors).sqrt();
    let s1 = if tr >= 0.0 {
        0.5 * (tr + disc)
    } else {
        0.5 * (tr - disc)
    };
    let s2 = minors / s1;
    let e1 = null_vector(&(d - Matrix3::identity() * s1))?;
    let z = null_vector(&d)?;
    let e2 = z.cross(&e1);
    let n2 = e2.norm();
    if !(n2 > 1e-12) {
        return None;
    }
    let e2 = e2 / n2;
    let s = (-s2 / s1).sqrt();
    let quality = s2.abs().min(s1.abs()) / s1.abs().max(s2.abs());
    Some((
        quality,
        Split {
            planes: [e1 - e2 * s, e1 + e2 * s],
            count: 2,
        },
    ))
}

/// Unit null vector of a (numerically) rank-2 3x3 matrix: the largest cross product of two rows.
fn null_vector(m: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let r0 = m.row(0).transpose();
    let r1 = m.row(1).transpose();
    let r2 = m.row(2).transpose();
    let c = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = c
        .iter()
        .max_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()))?;
    let n = best.norm();
    (n > 1e-300 && n.is_finite()).then(|| best / n)
}

fn adjugate(m: &Matrix3<f64>) -> Matrix3<f64> {
    let c = |r0: usize, r1: usize, c0: usize, c1: usize| {
        m[(r0, c0)] * m[(r1, c1)] - m[(r0, c1)] * m[(r1, c0)]
    };
    // adj(M)_ij = cofactor_ji.
    Matrix3::new(
        c(1, 2, 1, 2),
        -c(0, 2, 1, 2),
        c(0, 1, 1, 2),
        -c(1, 2, 0, 2),
        c(0, 2, 0, 2),
        -c(0, 1, 0, 2),
        c(1, 2, 0, 1),
        -c(0, 2, 0, 1),
        c(0, 1, 0, 1),
    )
}

/// Coefficients of `(tau e + f)^T Q (tau e + f)` as (tau^2, tau, 1).
fn quad_on_line(q: &Matrix3<f64>, e: &Vector3<f64>, f: &Vector3<f64>) -> (f64, f64, f64) {
    let qe = q * e;
    (e.dot(&qe), 2.0 * f.dot(&qe), f.dot(&(q * f)))
}

/// Gauss-Newton on `l_i^2 - 2 b_ij l_i l_j + l_j^2 = a_ij` (pairs 12, 13, 23).
fn refine_depths(lam: &mut Vector3<f64>, a: [f64; 3], b: [f64; 3]) {
    for _ in 0..5 {
        let (l1, l2, l3) = (lam[0], lam[1], lam[2]);
        let r = Vector3::new(
            l1 * l1 - 2.0 * b[0] * l1 * l2 + l2 * l2 - a[0],
            l1 * l1 - 2.0 * b[1] * l1 * l3 + l3 * l3 - a[1],
            l2 * l2 - 2.0 * b[2] * l2 * l3 + l3 * l3 - a[2],
        );
        if r.abs().sum() < 1e-15 {
            return;
        }
        let j = Matrix3::new(
            2.0 * (l1 - b[0] * l2),
            2.0 * (l2 - b[0] * l1),
            0.0,
            2.0 * (l1 - b[1] * l3),
            0.0,
            2.0 * (l3 - b[1] * l1),
            0.0,
            2.0 * (l2 - b[2] * l3),
            2.0 * (l3 - b[2] * l2),
        );
        match j.try_inverse() {
            Some(ji) => {
                let step = ji * r;
                if !step.iter().all(|v| v.is_finite()) {
                    return;
                }
                *lam -= step;
            }
            None => return,
        }
    }
}

/// Real roots of `a x^2 + b x + c` (degrading to linear when `a` vanishes).
pub(crate) fn real_quadratic_roots(a: f64, b: f64, c: f64) -> ([f64; 2], usize) {
    let scale = a.abs().max(b.abs()).max(c.abs());
    if !(scale > 0.0 && scale.is_finite()) {
        return ([0.0; 2], 0);
    }
    let (a, b, c) = (a / scale, b / scale, c / scale);
    if a.abs() < 1e-14 {
        if b.abs() < 1e-14 {
            return ([0.0; 2], 0);
        }
        return ([-c / b, 0.0], 1);
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return ([0.0; 2], 0);
    }
    // The numerically stable pair: no cancellation between -b and the root.
    let q = -0.5 * (b + b.signum() * disc.sqrt());
    if q == 0.0 {
        return ([0.0, 0.0], 1);
    }
    ([q / a, c / q], 2)
}

/// Real roots of `a x^3 + b x^2 + c x + d`, polished by Newton steps.
pub(crate) fn real_cubic_roots(a: f64, b: f64, c: f64, d: f64) -> ([f64; 3], usize) {
    let scale = a.abs().max(b.abs()).max(c.abs()).max(d.abs());
    if !(scale > 0.0 && scale.is_finite()) {
        return ([0.0; 3], 0);
    }
    if a.abs() <= 1e-10 * scale {
        let (r, n) = real_quadratic_roots(b, c, d);
        return ([r[0], r[1], 0.0], n);
    }
    let (p2, p1, p0) = (b / a, c / a, d / a);
    // Depressed cubic x = t - p2/3: t^3 + p t + q = 0.
    let shift = p2 / 3.0;
    let p = p1 - p2 * shift;
    let q = 2.0 * shift * shift * shift - p1 * shift + p0;
    let mut roots = [0.0; 3];
    let n;
    let disc = (q * 0.5) * (q * 0.5) + (p / 3.0) * (p / 3.0) * (p / 3.0);
    if disc > 0.0 {
        let s = disc.sqrt();
        let u = (-0.5 * q + s).cbrt();
        let v = (-0.5 * q - s).cbrt();
        roots[0] = u + v - shift;
        n = 1;
    } else if p == 0.0 {
        roots[0] = -shift;
        n = 1;
    } else {
        let m = 2.0 * (-p / 3.0).sqrt();
        let arg = (3.0 * q / (p * m)).clamp(-1.0, 1.0);
        let theta = arg.acos() / 3.0;
        for (k, r) in roots.iter_mut().enumerate() {
            *r = m * (theta - 2.0 * std::f64::consts::PI * k as f64 / 3.0).cos() - shift;
        }
        n = 3;
    }
    for r in roots.iter_mut().take(n) {
        for _ in 0..2 {
            let f = ((*r + p2) * *r + p1) * *r + p0;
            let df = (3.0 * *r + 2.0 * p2) * *r + p1;
            if df.abs() > 1e-300 {
                let next = *r - f / df;
                if next.is_finite() {
                    *r = next;
                }
            }
        }
    }
    (roots, n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_pose(rng: &mut ChaCha8Rng) -> CamFromWorld {
        let axis = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
        );
        let r = nalgebra::Rotation3::new(axis * 2.0).into_inner();
        let t = Vector3::new(
            rng.gen_range(-2.0..2.0),
            rng.gen_range(-2.0..2.0),
            rng.gen_range(-2.0..2.0),
        );
        CamFromWorld { r, t }
    }

    #[test]
    fn recovers_random_poses_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut worst: f64 = 0.0;
        for _ in 0..2000 {
            let truth = random_pose(&mut rng);
            let mut bearings = [Vector3::zeros(); 3];
            let mut world = [Vector3::zeros(); 3];
            for k in 0..3 {
                let pc = Vector3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(1.0..6.0),
                );
                bearings[k] = pc;
                world[k] = truth.r.transpose() * (pc - truth.t);
            }
            let sols = p3p(&bearings, &world);
            let best = sols
                .as_slice()
                .iter()
                .map(|s| {
                    let dr = (s.r - truth.r).abs().max();
                    let dt = (s.t - truth.t).norm() / truth.t.norm().max(1.0);
                    dr.max(dt)
                })
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(best);
        }
        assert!(worst < 1e-8, "worst relative error {worst:e}");
    }

    #[test]
    fn degenerate_inputs_give_no_solution() {
        let b = [
            Vector3::new(0.1, 0.0, 1.0),
            Vector3::new(0.0, 0.1, 1.0),
            Vector3::new(-0.1, 0.0, 1.0),
        ];
        let collinear = [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(1.0, 1.0, 2.0),
            Vector3::new(2.0, 2.0, 3.0),
        ];
        assert!(p3p(&b, &collinear).is_empty());
        let dup = [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(2.0, 2.0, 3.0),
        ];
        assert!(p3p(&b, &dup).is_empty());
        let nan = [
            Vector3::new(f64::NAN, 0.0, 1.0),
            Vector3::new(1.0, 0.0, 2.0),
            Vector3::new(2.0, 2.0, 3.0),
        ];
        assert!(p3p(&b, &nan).is_empty());
        let zero_bearing = [Vector3::zeros(), b[1], b[2]];
        assert!(p3p(&zero_bearing, &collinear).is_empty());
    }

    #[test]
    fn cubic_roots_are_roots() {
        let (r, n) = real_cubic_roots(2.0, -12.0, 22.0, -12.0); // 2 (x-1)(x-2)(x-3)
        assert_eq!(n, 3);
        let mut r = r.to_vec();
        r.sort_by(f64::total_cmp);
        for (got, want) in r.iter().zip([1.0, 2.0, 3.0]) {
            assert!((got - want).abs() < 1e-12);
        }
        let (r, n) = real_cubic_roots(1.0, 0.0, 1.0, -2.0); // (x-1)(x^2+x+2)
        assert_eq!(n, 1);
        assert!((r[0] - 1.0).abs() < 1e-12);
    }
}
