//! Pose refinement: Levenberg-Marquardt on the pixel reprojection error with a robust loss,
//! over SE(3) with a left perturbation (`p' = Exp(omega) p + v`, six parameters, see
//! [`CamFromWorld::left_update`]). Written by hand because it is a 6x6 problem whose cost is
//! the residual loop; a generic solver crate would add dependencies and allocation for nothing.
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
/// point is not in front of the camera.
#[inline]
pub(crate) fn residual_jacobian(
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

/// What a refinement fits: the correspondences in `subset` (normalised observations matched to
/// world points), the focal lengths that turn normalised residuals into pixels, and the loss.
struct Residuals<'a> {
    normalised: &'a [[f64; 2]],
    world: &'a [Vector3<f64>],
    subset: &'a [usize],
    fx: f64,
    fy: f64,
    loss: RobustLoss,
}

impl Residuals<'_> {
    /// Robust cost of a pose (points behind the camera are skipped).
    fn cost(&self, pose: &CamFromWorld) -> f64 {
        let (fx, fy) = (self.fx, self.fy);
        let mut cost = 0.0;
        for &i in self.subset {
            let p = pose.r * self.world[i] + pose.t;
            if !(p.z > 1e-12) {
                continue;
            }
            let du = fx * (p.x / p.z - self.normalised[i][0]);
            let dv = fy * (p.y / p.z - self.normalised[i][1]);
            cost += self.loss.rho(du * du + dv * dv);
        }
        cost
    }

    /// Gauss-Newton normal equations `J^T W J` and `J^T W r` (IRLS weights from the loss),
    /// accumulated as an upper triangle in plain arrays: this loop is the refinement's cost.
    fn normal_equations(&self, pose: &CamFromWorld) -> (Matrix6<f64>, Vector6<f64>) {
        let mut h = [0.0f64; 21];
        let mut g = [0.0f64; 6];
        for &i in self.subset {
            let Some((r, j)) =
                residual_jacobian(pose, &self.world[i], self.normalised[i], self.fx, self.fy)
            else {
                continue;
            };
            let w = self.loss.weight(r[0] * r[0] + r[1] * r[1]);
            for (row, res) in j.iter().zip(r) {
                let mut k = 0;
                for a in 0..6 {
                    let wa = w * row[a];
                    g[a] += wa * res;
                    for rb in &row[a..] {
                        h[k] += wa * rb;
                        k += 1;
                    }
                }
            }
        }
        let mut hm = Matrix6::zeros();
        let mut k = 0;
        for a in 0..6 {
            for b in a..6 {
                hm[(a, b)] = h[k];
                hm[(b, a)] = h[k];
                k += 1;
            }
        }
        (hm, Vector6::from_column_slice(&g))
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
    let residuals = Residuals {
        normalised,
        world,
        subset,
        fx,
        fy,
        loss: config.loss,
    };
    let mut pose = *initial;
    let mut cost = residuals.cost(&pose);
    let mut lambda = 1e-4;
    let mut iterations = 0;
    while iterations < config.max_iterations {
        iterations += 1;
        let (h, g) = residuals.normal_equations(&pose);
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
            let new_cost = residuals.cost(&candidate);
            if new_cost.is_finite() && new_cost <= cost {
                accepted = Some((candidate, new_cost, step.amax()));
                lambda = (lambda * 0.1).max(1e-12);
                break;
            }
            lambda *= 10.0;
        }
        let Some((candidate, new_cost, step_size)) = accepted else {
            break;
        };
        let decrease = cost - new_cost;
        pose = candidate;
        cost = new_cost;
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
