//! Pose refinement: Levenberg-Marquardt on the pixel reprojection error with a robust loss,
//! over SE(3) with a left perturbation (`p' = Exp(omega) p + v`, six parameters, see
//! [`CamFromWorld::left_update`]). Written by hand because it is a 6x6 problem whose cost is
//! the residual loop; a generic solver crate would add dependencies and allocation for nothing.
//! That loop reads the correspondences gathered once into four-lane structure of arrays (AVX2
//! where the CPU has it), and one pass gives a pose's cost and its normal equations. With
//! them, the PnP stage of a redkitchen query went from 4.7-5.2 to 3.4-3.8 ms (`neuraloc bench
//! localize`, 2026-12-24): the refinements are most of RANSAC's time, on one core.
//!
//! Residuals are in pixels: `(fx (x/z - u_n), fy (y/z - v_n))` with normalised observations, so
//! that non-square pixels are weighted correctly and the loss scale is a pixel distance.

// `!(x > 0.0)` is deliberate throughout: unlike `x <= 0.0` it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::rigid::CamFromWorld;
use nalgebra::{Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// Robust loss on the squared pixel residual `s`; the scale is in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum RobustLoss {
    /// Plain least squares.
    Trivial,
    /// Quadratic up to `c` pixels, linear beyond.
    Huber(f64),
    /// `c^2 log(1 + s / c^2)`.
    Cauchy(f64),
}

impl RobustLoss {
    /// Loss value of a squared residual.
    pub fn rho(&self, s: f64) -> f64 {
        match *self {
            RobustLoss::Trivial => s,
            RobustLoss::Huber(c) => {
                if s <= c * c {
                    s
                } else {
                    2.0 * c * s.sqrt() - c * c
                }
            }
            RobustLoss::Cauchy(c) => c * c * (s / (c * c)).ln_1p(),
        }
    }

    /// Derivative of the loss with respect to `s`: the IRLS weight.
    pub fn weight(&self, s: f64) -> f64 {
        match *self {
            RobustLoss::Trivial => 1.0,
            RobustLoss::Huber(c) => {
                if s <= c * c {
                    1.0
                } else {
                    c / s.sqrt()
                }
            }
            RobustLoss::Cauchy(c) => 1.0 / (1.0 + s / (c * c)),
        }
    }
}

/// Settings of [`refine_pose`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefineConfig {
    pub max_iterations: usize,
    pub loss: RobustLoss,
    /// Stop when the largest gradient entry falls below this (pixel^2 units).
    pub gradient_tolerance: f64,
    /// Stop when the update is smaller than this (radians / scene units).
    pub step_tolerance: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            max_iterations: 25,
            loss: RobustLoss::Cauchy(2.0),
            gradient_tolerance: 1e-10,
            step_tolerance: 1e-12,
        }
    }
}

/// Result of a refinement.
#[derive(Debug, Clone, Copy)]
pub struct Refined {
    pub pose: CamFromWorld,
    /// Robust cost (sum of `rho`) at `pose`.
    pub cost: f64,
    pub iterations: usize,
}

/// Pixel residual of one point and its Jacobian with respect to (omega, v); `None` when the
/// point is not in front of the camera. The per-point reference that the tests check against
/// finite differences and the lanes of [`Residuals::evaluate`] against.
#[cfg(test)]
fn residual_jacobian(
    pose: &CamFromWorld,
    x: &Vector3<f64>,
    obs: [f64; 2],
    fx: f64,
    fy: f64,
) -> Option<([f64; 2], [[f64; 6]; 2])> {
    let p = pose.r * x + pose.t;
    if !(p.z > 1e-12) {
        return None;
    }
    let iz = 1.0 / p.z;
    let (xp, yp) = (p.x * iz, p.y * iz);
    let r = [fx * (xp - obs[0]), fy * (yp - obs[1])];
    let ju = [
        -fx * xp * yp,
        fx * (1.0 + xp * xp),
        -fx * yp,
        fx * iz,
        0.0,
        -fx * xp * iz,
    ];
    let jv = [
        -fy * (1.0 + yp * yp),
        fy * xp * yp,
        fy * xp,
        0.0,
        fy * iz,
        -fy * yp * iz,
    ];
    Some((r, [ju, jv]))
}

/// Correspondences per lane group of the refinement's loop: four f64 lanes, one AVX2 register.
const LANES: usize = 4;

/// What a refinement fits, gathered once from `subset` into contiguous lanes (world points and
/// normalised observations, structure of arrays, padded to whole lane groups with lanes that
/// count for nothing), with the focal lengths that turn normalised residuals into pixels and
/// the loss. Gathering costs one pass; every iteration then reads the points in order.
struct Residuals {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    /// The correspondences; the lanes past them are padding.
    len: usize,
    fx: f64,
    fy: f64,
    loss: RobustLoss,
}

/// The robust cost of a pose and, when asked for, its Gauss-Newton normal equations.
#[derive(Clone, Copy)]
struct Evaluation {
    cost: f64,
    /// Upper triangle of `J^T W J`, row by row.
    h: [f64; 21],
    /// `J^T W r`.
    g: [f64; 6],
}

impl Evaluation {
    fn normal_equations(&self) -> (Matrix6<f64>, Vector6<f64>) {
        let mut hm = Matrix6::zeros();
        let mut k = 0;
        for a in 0..6 {
            for b in a..6 {
                hm[(a, b)] = self.h[k];
                hm[(b, a)] = self.h[k];
                k += 1;
            }
        }
        (hm, Vector6::from_column_slice(&self.g))
    }
}

impl Residuals {
    fn gather(
        normalised: &[[f64; 2]],
        world: &[Vector3<f64>],
        subset: &[usize],
        fx: f64,
        fy: f64,
        loss: RobustLoss,
    ) -> Self {
        let n = subset.len().div_ceil(LANES) * LANES;
        let mut r = Self {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            u: Vec::with_capacity(n),
            v: Vec::with_capacity(n),
            len: subset.len(),
            fx,
            fy,
            loss,
        };
        for &i in subset {
            let (w, o) = (&world[i], normalised[i]);
            r.x.push(w.x);
            r.y.push(w.y);
            r.z.push(w.z);
            r.u.push(o[0]);
            r.v.push(o[1]);
        }
        for c in [&mut r.x, &mut r.y, &mut r.z, &mut r.u, &mut r.v] {
            c.resize(n, 0.0);
        }
        r
    }

    /// Robust cost of `pose` (points behind the camera are skipped) and, with `normal`, the
    /// normal equations there (IRLS weights from the loss): one pass over the points, which
    /// is the refinement's cost. The accepted step's evaluation serves the next iteration, so
    /// a point is projected once per iteration, not twice.
    fn evaluate(&self, pose: &CamFromWorld, normal: bool) -> Evaluation {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU has AVX2 and FMA.
                return unsafe { self.evaluate_avx2(pose, normal) };
            }
        }
        self.evaluate_lanes(pose, normal)
    }

    /// The same loop compiled for AVX2: four lanes in one register. No operation is fused
    /// (Rust never contracts `a * b + c` into an FMA), so both paths give the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn evaluate_avx2(&self, pose: &CamFromWorld, normal: bool) -> Evaluation {
        self.evaluate_lanes(pose, normal)
    }

    #[inline(always)]
    fn evaluate_lanes(&self, pose: &CamFromWorld, normal: bool) -> Evaluation {
        let (r, t) = (&pose.r, &pose.t);
        let (fx, fy) = (self.fx, self.fy);
        // Per-lane partial sums, added up in a fixed order at the end.
        let mut cost = [0.0f64; LANES];
        let mut h = [[0.0f64; LANES]; 21];
        let mut g = [[0.0f64; LANES]; 6];
        let groups = self.x.len() / LANES;
        for c in 0..groups {
            let at = |v: &[f64]| -> [f64; LANES] { v[c * LANES..][..LANES].try_into().unwrap() };
            let (x, y, z) = (at(&self.x), at(&self.y), at(&self.z));
            let (u, v) = (at(&self.u), at(&self.v));
            let mut s = [0.0; LANES];
            let mut ru = [0.0; LANES];
            let mut rv = [0.0; LANES];
            let mut xp = [0.0; LANES];
            let mut yp = [0.0; LANES];
            let mut iz = [0.0; LANES];
            let mut live = [false; LANES];
            for l in 0..LANES {
                let px = r[(0, 0)] * x[l] + r[(0, 1)] * y[l] + r[(0, 2)] * z[l] + t.x;
                let py = r[(1, 0)] * x[l] + r[(1, 1)] * y[l] + r[(1, 2)] * z[l] + t.y;
                let pz = r[(2, 0)] * x[l] + r[(2, 1)] * y[l] + r[(2, 2)] * z[l] + t.z;
                // A lane behind the camera, or padding, adds exact zeros.
                live[l] = pz > 1e-12 && c * LANES + l < self.len;
                iz[l] = if live[l] { 1.0 / pz } else { 0.0 };
                xp[l] = px * iz[l];
                yp[l] = py * iz[l];
                ru[l] = if live[l] { fx * (xp[l] - u[l]) } else { 0.0 };
                rv[l] = if live[l] { fy * (yp[l] - v[l]) } else { 0.0 };
                s[l] = ru[l] * ru[l] + rv[l] * rv[l];
            }
            if let RobustLoss::Cauchy(c) = self.loss {
                // c^2 log(1 + s/c^2) summed over the group as c^2 log of the product: one
                // logarithm per four points instead of four, which were as costly as the rest
                // of the pass. A point counts only when at least 1e-12 in front of the camera,
                // which bounds its residual: four factors stay far below f64's range, so the
                // product does not overflow. A dead lane's factor is 1.
                let c2 = c * c;
                let mut f = [1.0; LANES];
                for l in 0..LANES {
                    f[l] = if live[l] { 1.0 + s[l] / c2 } else { 1.0 };
                }
                cost[0] += c2 * ((f[0] * f[1]) * (f[2] * f[3])).ln();
            } else {
                for l in 0..LANES {
                    if live[l] {
                        cost[l] += self.loss.rho(s[l]);
                    }
                }
            }
            if !normal {
                continue;
            }
            let mut w = [0.0; LANES];
            for l in 0..LANES {
                w[l] = if live[l] { self.loss.weight(s[l]) } else { 0.0 };
            }
            // The two Jacobian rows, entry by entry over the lanes (see `residual_jacobian`).
            let mut ju = [[0.0; LANES]; 6];
            let mut jv = [[0.0; LANES]; 6];
            for l in 0..LANES {
                let (a, b, i) = (xp[l], yp[l], iz[l]);
                ju[0][l] = -fx * a * b;
                ju[1][l] = fx * (1.0 + a * a);
                ju[2][l] = -fx * b;
                ju[3][l] = fx * i;
                ju[4][l] = 0.0;
                ju[5][l] = -fx * a * i;
                jv[0][l] = -fy * (1.0 + b * b);
                jv[1][l] = fy * a * b;
                jv[2][l] = fy * a;
                jv[3][l] = 0.0;
                jv[4][l] = fy * i;
                jv[5][l] = -fy * b * i;
            }
            let mut k = 0;
            for a in 0..6 {
                let mut wu = [0.0; LANES];
                let mut wv = [0.0; LANES];
                for l in 0..LANES {
                    wu[l] = w[l] * ju[a][l];
                    wv[l] = w[l] * jv[a][l];
                    g[a][l] += wu[l] * ru[l] + wv[l] * rv[l];
                }
                for b in a..6 {
                    for l in 0..LANES {
                        h[k][l] += wu[l] * ju[b][l] + wv[l] * jv[b][l];
                    }
                    k += 1;
                }
            }
        }
        let sum = |p: &[f64; LANES]| (p[0] + p[1]) + (p[2] + p[3]);
        Evaluation {
            cost: sum(&cost),
            h: std::array::from_fn(|k| sum(&h[k])),
            g: std::array::from_fn(|a| sum(&g[a])),
        }
    }
}

/// Levenberg-Marquardt refinement of `T_cam_world` on the correspondences in `subset`.
pub fn refine_pose(
    initial: &CamFromWorld,
    normalised: &[[f64; 2]],
    world: &[Vector3<f64>],
    subset: &[usize],
    fx: f64,
    fy: f64,
    config: &RefineConfig,
) -> Refined {
    let residuals = Residuals::gather(normalised, world, subset, fx, fy, config.loss);
    let mut pose = *initial;
    let mut at = residuals.evaluate(&pose, true);
    let mut cost = at.cost;
    let mut lambda = 1e-4;
    let mut iterations = 0;
    while iterations < config.max_iterations {
        iterations += 1;
        let (h, g) = at.normal_equations();
        if g.amax() < config.gradient_tolerance {
            break;
        }
        // Retry with more damping until the cost goes down; a few failures mean we are at the
        // minimum to working precision.
        let mut accepted = None;
        for _ in 0..6 {
            let mut damped = h;
            for k in 0..6 {
                damped[(k, k)] += lambda * h[(k, k)].max(1e-12);
            }
            let Some(step) = damped.cholesky().map(|c| -c.solve(&g)) else {
                lambda *= 10.0;
                continue;
            };
            let omega = Vector3::new(step[0], step[1], step[2]);
            let v = Vector3::new(step[3], step[4], step[5]);
            let candidate = pose.left_update(&omega, &v);
            // The normal equations come with the cost: a step is accepted far more often
            // than not, and the next iteration needs them at the accepted pose.
            let e = residuals.evaluate(&candidate, iterations < config.max_iterations);
            if e.cost.is_finite() && e.cost <= cost {
                accepted = Some((candidate, e, step.amax()));
                lambda = (lambda * 0.1).max(1e-12);
                break;
            }
            lambda *= 10.0;
        }
        let Some((candidate, e, step_size)) = accepted else {
            break;
        };
        let decrease = cost - e.cost;
        pose = candidate;
        cost = e.cost;
        at = e;
        let scale = 1.0 + pose.t.amax();
        if step_size < config.step_tolerance * scale || decrease <= 1e-12 * cost {
            break;
        }
    }
    Refined {
        pose,
        cost,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn problem(
        rng: &mut ChaCha8Rng,
        n: usize,
        noise: f64,
    ) -> (CamFromWorld, Vec<[f64; 2]>, Vec<Vector3<f64>>) {
        let r = nalgebra::Rotation3::new(Vector3::new(0.3, -0.5, 0.9)).into_inner();
        let t = Vector3::new(0.2, -0.1, 0.4);
        let truth = CamFromWorld { r, t };
        let (mut norm, mut world) = (Vec::new(), Vec::new());
        for _ in 0..n {
            let pc = Vector3::new(
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-1.5..1.5),
                rng.gen_range(1.0..6.0),
            );
            norm.push([
                pc.x / pc.z + noise * rng.gen_range(-1.0..1.0),
                pc.y / pc.z + noise * rng.gen_range(-1.0..1.0),
            ]);
            world.push(r.transpose() * (pc - t));
        }
        (truth, norm, world)
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (truth, norm, world) = problem(&mut rng, 10, 0.01);
        let (fx, fy) = (520.0, 540.0);
        let h = 1e-6;
        for i in 0..10 {
            let (_, jac) = residual_jacobian(&truth, &world[i], norm[i], fx, fy).unwrap();
            for k in 0..6 {
                let mut d = [0.0; 6];
                d[k] = h;
                let plus = truth.left_update(
                    &Vector3::new(d[0], d[1], d[2]),
                    &Vector3::new(d[3], d[4], d[5]),
                );
                let minus = truth.left_update(
                    &Vector3::new(-d[0], -d[1], -d[2]),
                    &Vector3::new(-d[3], -d[4], -d[5]),
                );
                let (rp, _) = residual_jacobian(&plus, &world[i], norm[i], fx, fy).unwrap();
                let (rm, _) = residual_jacobian(&minus, &world[i], norm[i], fx, fy).unwrap();
                for c in 0..2 {
                    let fd = (rp[c] - rm[c]) / (2.0 * h);
                    let an = jac[c][k];
                    assert!(
                        (fd - an).abs() < 1e-5 * (1.0 + an.abs()),
                        "point {i} param {k} row {c}: fd {fd} analytic {an}"
                    );
                }
            }
        }
    }

    #[test]
    fn one_pass_gives_the_per_point_cost_and_normal_equations() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // 23 points: whole lane groups and a partial one; two of them behind the camera.
        let (truth, norm, mut world) = problem(&mut rng, 23, 0.01);
        for i in [4, 17] {
            world[i] = truth.r.transpose() * (Vector3::new(0.1, 0.2, -1.0) - truth.t);
        }
        let subset: Vec<usize> = (0..23).rev().collect();
        let (fx, fy) = (520.0, 540.0);
        for loss in [
            RobustLoss::Trivial,
            RobustLoss::Huber(1.0),
            RobustLoss::Cauchy(2.0),
        ] {
            let r = Residuals::gather(&norm, &world, &subset, fx, fy, loss);
            let e = r.evaluate(&truth, true);
            let (mut cost, mut h, mut g) = (0.0, Matrix6::<f64>::zeros(), Vector6::<f64>::zeros());
            let mut used = 0;
            for &i in &subset {
                let Some((res, jac)) = residual_jacobian(&truth, &world[i], norm[i], fx, fy) else {
                    continue;
                };
                used += 1;
                let s = res[0] * res[0] + res[1] * res[1];
                cost += loss.rho(s);
                let w = loss.weight(s);
                for (row, rr) in jac.iter().zip(res) {
                    let j = Vector6::from_column_slice(row);
                    h += w * j * j.transpose();
                    g += w * rr * j;
                }
            }
            assert_eq!(used, 21);
            let (eh, eg) = e.normal_equations();
            // Sums in another order: equal to rounding, relative to the largest entry (an
            // entry may be a sum of terms that cancel).
            let close = |a: f64, b: f64, scale: f64| (a - b).abs() <= 1e-12 * (1.0 + scale);
            assert!(
                close(e.cost, cost, cost),
                "{loss:?}: cost {} against {cost}",
                e.cost
            );
            for (what, got, want) in [
                ("H", eh.as_slice(), h.as_slice()),
                ("g", eg.as_slice(), g.as_slice()),
            ] {
                let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                for (k, (a, b)) in got.iter().zip(want).enumerate() {
                    assert!(
                        close(*a, *b, scale),
                        "{loss:?}: {what}[{k}] {a} against {b}"
                    );
                }
            }
            assert_eq!(r.evaluate(&truth, false).cost, e.cost);
            // The robust cost's gradient is 2 J^T W r with the IRLS weights, checked by central
            // differences of the evaluated cost at a pose off the optimum.
            let off = truth.left_update(
                &Vector3::new(0.01, -0.02, 0.015),
                &Vector3::new(0.02, 0.01, -0.03),
            );
            let e_off = r.evaluate(&off, true);
            for k in 0..6 {
                let step = 1e-6;
                let mut d = [0.0; 6];
                d[k] = step;
                let moved = |sign: f64| {
                    off.left_update(
                        &Vector3::new(sign * d[0], sign * d[1], sign * d[2]),
                        &Vector3::new(sign * d[3], sign * d[4], sign * d[5]),
                    )
                };
                let fd = (r.evaluate(&moved(1.0), false).cost
                    - r.evaluate(&moved(-1.0), false).cost)
                    / (2.0 * step);
                let an = 2.0 * e_off.g[k];
                assert!(
                    (fd - an).abs() < 1e-4 * (1.0 + an.abs()),
                    "{loss:?}: gradient {k}: finite differences {fd}, analytic {an}"
                );
            }
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                let portable = r.evaluate_lanes(&truth, true);
                assert_eq!(portable.cost.to_bits(), e.cost.to_bits());
                assert_eq!(portable.h.map(f64::to_bits), e.h.map(f64::to_bits));
                assert_eq!(portable.g.map(f64::to_bits), e.g.map(f64::to_bits));
            }
        }
    }

    #[test]
    fn converges_from_a_perturbed_start() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (truth, norm, world) = problem(&mut rng, 200, 0.0);
        let start = truth.left_update(
            &Vector3::new(0.05, -0.03, 0.04),
            &Vector3::new(0.1, 0.05, -0.1),
        );
        let idx: Vec<usize> = (0..200).collect();
        for loss in [
            RobustLoss::Trivial,
            RobustLoss::Huber(1.0),
            RobustLoss::Cauchy(1.0),
        ] {
            let cfg = RefineConfig {
                loss,
                ..RefineConfig::default()
            };
            let out = refine_pose(&start, &norm, &world, &idx, 500.0, 510.0, &cfg);
            assert!((out.pose.r - truth.r).abs().max() < 1e-8, "{loss:?}");
            assert!((out.pose.t - truth.t).norm() < 1e-8, "{loss:?}");
        }
    }

    #[test]
    fn loss_weights_are_derivatives() {
        for loss in [
            RobustLoss::Trivial,
            RobustLoss::Huber(1.5),
            RobustLoss::Cauchy(2.0),
        ] {
            for s in [0.1, 1.0, 4.0, 30.0] {
                let fd = (loss.rho(s + 1e-6) - loss.rho(s - 1e-6)) / 2e-6;
                assert!((fd - loss.weight(s)).abs() < 1e-6, "{loss:?} at {s}");
            }
        }
    }
}
