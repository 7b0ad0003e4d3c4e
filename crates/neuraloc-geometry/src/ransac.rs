//! LO-RANSAC for absolute pose from 2D-3D matches: P3P hypotheses, MSAC scoring on the pixel
//! reprojection error, local optimisation of each new best model (EPnP on its inliers and
//! iteratively re-weighted Levenberg-Marquardt), an adaptive iteration count, and a final robust
//! refinement on all inliers. Seeded and deterministic; single-threaded per call (callers
//! parallelise over queries).
//!
//! Written for this crate rather than taken from `kornia-3d` (f32 only, heavy dependencies:
//! see `p3p.rs`). The scoring loop, which dominates the run time, reads structure-of-arrays
//! copies of the points without branches and stops early once a hypothesis cannot beat the
//! best one (exact: MSAC costs only grow), or once a sequential test says it is a bad one
//! (`Sprt`: a bad hypothesis is then scored on a few hundred matches, not all of them).

// `!(x > 0.0)` is deliberate throughout: unlike `x <= 0.0` it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::camera::{Intrinsics, IntrinsicsError};
use crate::epnp::epnp_subset;
use crate::p3p::p3p;
use crate::refine::{refine_pose, RefineConfig, RobustLoss};
use crate::rigid::CamFromWorld;
use crate::Pose;
use nalgebra::{Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Settings of [`estimate_absolute_pose`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RansacConfig {
    /// Inlier threshold on the reprojection error, in pixels of the query image.
    pub threshold_px: f64,
    /// Probability of drawing at least one all-inlier sample, for the adaptive iteration count.
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    /// Fewer inliers than this is "no pose".
    pub min_inliers: usize,
    /// Rounds of re-estimation in each local optimisation.
    pub lo_rounds: usize,
    /// Levenberg-Marquardt iterations per local-optimisation round.
    pub lo_lm_iterations: usize,
    /// Iterations of the final refinement on all inliers.
    pub final_lm_iterations: usize,
    /// Scale of the Cauchy loss of the local optimisations, as a fraction of `threshold_px`.
    pub loss_scale: f64,
    /// Scale of the Cauchy loss of the final refinement on all inliers, in pixels, when it is
    /// tighter than the local optimisations' (`loss_scale * threshold_px`, which is used
    /// otherwise). The threshold must admit every correct match; the final pose is best set by
    /// the matches that fit to about their keypoints' localization noise.
    pub final_loss_px: Option<f64>,
    /// Reject hypotheses early with Wald's sequential probability ratio test (Matas & Chum,
    /// R-RANSAC with SPRT): a bad hypothesis is scored on a few hundred matches instead of
    /// all of them.
    #[serde(default = "default_early_rejection")]
    pub early_rejection: bool,
    pub seed: u64,
}

fn default_early_rejection() -> bool {
    true
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            threshold_px: 4.0,
            confidence: 0.9999,
            min_iterations: 100,
            max_iterations: 10_000,
            min_inliers: 6,
            lo_rounds: 3,
            lo_lm_iterations: 10,
            final_lm_iterations: 50,
            loss_scale: 0.5,
            final_loss_px: None,
            early_rejection: true,
            seed: 0,
        }
    }
}

impl RansacConfig {
    /// The defaults with another pixel threshold.
    pub fn with_threshold(threshold_px: f64) -> Self {
        Self {
            threshold_px,
            ..Self::default()
        }
    }

    /// The default threshold (4 px) is meant for a VGA image; this scales it with the image
    /// diagonal so that other resolutions get the same angular tolerance.
    pub fn scaled_to(k: &Intrinsics) -> Self {
        let diag = ((k.width as f64).powi(2) + (k.height as f64).powi(2)).sqrt();
        Self::with_threshold(4.0 * diag / 800.0)
    }

    fn validate(&self) -> Result<(), PnpError> {
        let ok = self.threshold_px.is_finite()
            && self.threshold_px > 0.0
            && self.confidence > 0.0
            && self.confidence < 1.0
            && self.loss_scale.is_finite()
            && self.loss_scale > 0.0
            && self.final_loss_px.is_none_or(|s| s.is_finite() && s > 0.0)
            && self.max_iterations >= 1
            && self.min_iterations <= self.max_iterations;
        if ok {
            Ok(())
        } else {
            Err(PnpError::BadConfig(format!("{self:?}")))
        }
    }
}

/// Why the input cannot be used (as opposed to "no pose found", which is an outcome).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PnpError {
    #[error("{pixels} pixels but {points} world points: the correspondences must pair up")]
    LengthMismatch { pixels: usize, points: usize },
    #[error("absolute pose needs at least 4 correspondences (got {0})")]
    TooFew(usize),
    #[error("correspondence {0} has a non-finite coordinate (NaN or INF)")]
    NonFinite(usize),
    #[error("bad intrinsics: {0}")]
    BadIntrinsics(#[from] IntrinsicsError),
    #[error("bad RANSAC settings: {0}")]
    BadConfig(String),
}

/// A pose found by RANSAC.
#[derive(Debug, Clone)]
pub struct PoseEstimate {
    /// Camera-to-world pose of the query camera.
    pub t_world_cam: Pose,
    /// The same transform the other way (world-to-camera), as the solvers use it.
    pub t_cam_world: CamFromWorld,
    /// `inliers[i]`: correspondence i reprojects within the threshold under the final pose.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Hypothesis iterations run.
    pub iterations: usize,
    /// MSAC score of the final pose: sum over all matches of min(error^2, threshold^2), pixels^2
    /// (lower is better).
    pub score: f64,
}

/// What RANSAC returns on valid input.
#[derive(Debug, Clone)]
pub enum RansacOutcome {
    Pose(PoseEstimate),
    /// No hypothesis reached `min_inliers`.
    NoPose {
        iterations: usize,
        best_inliers: usize,
    },
}

impl RansacOutcome {
    pub fn pose(&self) -> Option<&PoseEstimate> {
        match self {
            RansacOutcome::Pose(p) => Some(p),
            RansacOutcome::NoPose { .. } => None,
        }
    }
    pub fn iterations(&self) -> usize {
        match self {
            RansacOutcome::Pose(p) => p.iterations,
            RansacOutcome::NoPose { iterations, .. } => *iterations,
        }
    }
}

/// Wald's sequential probability ratio test of a hypothesis, as in Matas & Chum's randomized
/// RANSAC (R-RANSAC with SPRT, ICCV 2005): matches are read in order, each consistent one
/// counting for "good" (a good pose explains a fraction `epsilon` of them, the best inlier
/// ratio so far) and each inconsistent one for "bad" (a bad pose explains a fraction
/// `delta`); the pose is rejected once the likelihood ratio of bad to good passes
/// `exp(log_threshold)`. A good pose is rejected with probability at most its inverse, which
/// the adaptive iteration count does not need to make up for at the 1/1000 used here.
#[derive(Debug, Clone, Copy)]
struct Sprt {
    /// ln(delta / epsilon): a consistent match's share of the evidence (negative).
    log_consistent: f64,
    /// ln((1 - delta) / (1 - epsilon)): an inconsistent match's (positive).
    log_inconsistent: f64,
    log_threshold: f64,
}

impl Sprt {
    /// How often a bad pose explains a match. A wrong pose from three random matches puts a
    /// match within the threshold by chance far less often (the threshold disc is well under
    /// 0.1 % of the image); 2 % leaves room for poses near the right one, which are bad too.
    /// (On the 12-room building, 5 %, 2 % and 1 % gave the same poses; the test then runs
    /// whenever the best pose so far explains more than 3 % of the matches.)
    const DELTA: f64 = 0.02;
    /// ln(1000): one good pose in a thousand may be rejected.
    const LOG_THRESHOLD: f64 = 6.907_755_278_982_137;

    /// The test for poses that explain a fraction `epsilon` of the matches; `None` when that
    /// is too close to a bad pose's for the test to tell them apart.
    fn for_inlier_ratio(epsilon: f64) -> Option<Self> {
        let delta = Self::DELTA;
        if !(epsilon > 1.5 * delta) || epsilon >= 1.0 {
            return None;
        }
        Some(Self {
            log_consistent: (delta / epsilon).ln(),
            log_inconsistent: ((1.0 - delta) / (1.0 - epsilon)).ln(),
            log_threshold: Self::LOG_THRESHOLD,
        })
    }

    /// The log-likelihood ratio (bad over good) that `consistent` and `inconsistent` matches
    /// add.
    fn evidence(&self, consistent: usize, inconsistent: usize) -> f64 {
        consistent as f64 * self.log_consistent + inconsistent as f64 * self.log_inconsistent
    }
}

/// The correspondences in the two layouts the solvers want.
struct Problem {
    normalised: Vec<[f64; 2]>,
    world: Vec<Vector3<f64>>,
    // Structure of arrays for the scoring loop.
    wx: Vec<f64>,
    wy: Vec<f64>,
    wz: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    fx2: f64,
    fy2: f64,
    fx: f64,
    fy: f64,
}

impl Problem {
    /// MSAC cost, stopping early (returning a value > `bail`) once it exceeds `bail`.
    /// With `sprt`, also stops (returning infinity) as soon as the test rejects the pose.
    fn msac(&self, pose: &CamFromWorld, thr2: f64, bail: f64, sprt: Option<&Sprt>) -> f64 {
        let r = &pose.r;
        let (r00, r01, r02) = (r[(0, 0)], r[(0, 1)], r[(0, 2)]);
        let (r10, r11, r12) = (r[(1, 0)], r[(1, 1)], r[(1, 2)]);
        let (r20, r21, r22) = (r[(2, 0)], r[(2, 1)], r[(2, 2)]);
        let (t0, t1, t2) = (pose.t.x, pose.t.y, pose.t.z);
        let n = self.u.len();
        let (fx2, fy2) = (self.fx2, self.fy2);
        let mut cost = 0.0;
        let mut evidence = 0.0;
        const CHUNK: usize = 64;
        let mut start = 0;
        while start < n {
            let end = (start + CHUNK).min(n);
            // Equal-length slices let the compiler drop bounds checks and vectorise.
            let wx = &self.wx[start..end];
            let wy = &self.wy[start..end];
            let wz = &self.wz[start..end];
            let us = &self.u[start..end];
            let vs = &self.v[start..end];
            let mut part = 0.0;
            let mut consistent = 0usize;
            for i in 0..wx.len() {
                let (x, y, z) = (wx[i], wy[i], wz[i]);
                let px = r00 * x + r01 * y + r02 * z + t0;
                let py = r10 * x + r11 * y + r12 * z + t1;
                let pz = r20 * x + r21 * y + r22 * z + t2;
                let iz = 1.0 / pz;
                let du = px * iz - us[i];
                let dv = py * iz - vs[i];
                let s = fx2 * du * du + fy2 * dv * dv;
                // NaN fails both comparisons, so degenerate depths count as outliers.
                let inlier = pz > 0.0 && s < thr2;
                part += if inlier { s } else { thr2 };
                consistent += inlier as usize;
            }
            cost += part;
            if cost > bail {
                return cost;
            }
            if let Some(t) = sprt {
                evidence += t.evidence(consistent, wx.len() - consistent);
                if evidence > t.log_threshold {
                    return f64::INFINITY;
                }
            }
            start = end;
        }
        cost
    }

    /// Squared pixel error of one correspondence (INF behind the camera).
    fn error2(&self, pose: &CamFromWorld, i: usize) -> f64 {
        let p = pose.r * self.world[i] + pose.t;
        if !(p.z > 0.0) {
            return f64::INFINITY;
        }
        let du = p.x / p.z - self.u[i];
        let dv = p.y / p.z - self.v[i];
        let s = self.fx2 * du * du + self.fy2 * dv * dv;
        if s.is_nan() {
            f64::INFINITY
        } else {
            s
        }
    }

    fn inliers_into(&self, pose: &CamFromWorld, thr2: f64, out: &mut Vec<usize>) {
        out.clear();
        out.extend((0..self.u.len()).filter(|&i| self.error2(pose, i) < thr2));
    }
}

/// Estimates the pose of a query camera from `pixels[i]` (in the query image, pixel units,
/// intrinsics `k`) matched to `world[i]`. Errors only on unusable input; "no pose" is an
/// [`RansacOutcome::NoPose`].
pub fn estimate_absolute_pose(
    pixels: &[Point2<f64>],
    world: &[Point3<f64>],
    k: &Intrinsics,
    config: &RansacConfig,
) -> Result<RansacOutcome, PnpError> {
    k.validate()?;
    config.validate()?;
    if pixels.len() != world.len() {
        return Err(PnpError::LengthMismatch {
            pixels: pixels.len(),
            points: world.len(),
        });
    }
    let n = pixels.len();
    if n < 4 {
        return Err(PnpError::TooFew(n));
    }
    for (i, (p, x)) in pixels.iter().zip(world).enumerate() {
        if !(p.x.is_finite() && p.y.is_finite() && x.iter().all(|v| v.is_finite())) {
            return Err(PnpError::NonFinite(i));
        }
    }
    let normalised: Vec<[f64; 2]> = pixels
        .iter()
        .map(|p| {
            let q = k.normalise(p);
            [q.x, q.y]
        })
        .collect();
    let world_v: Vec<Vector3<f64>> = world.iter().map(|p| p.coords).collect();
    let problem = Problem {
        wx: world_v.iter().map(|p| p.x).collect(),
        wy: world_v.iter().map(|p| p.y).collect(),
        wz: world_v.iter().map(|p| p.z).collect(),
        u: normalised.iter().map(|p| p[0]).collect(),
        v: normalised.iter().map(|p| p[1]).collect(),
        normalised,
        world: world_v,
        fx2: k.fx * k.fx,
        fy2: k.fy * k.fy,
        fx: k.fx,
        fy: k.fy,
    };
    Ok(run(&problem, config))
}

fn run(pb: &Problem, cfg: &RansacConfig) -> RansacOutcome {
    let n = pb.u.len();
    let thr2 = cfg.threshold_px * cfg.threshold_px;
    let lo_loss = RobustLoss::Cauchy(cfg.loss_scale * cfg.threshold_px);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut best: Option<CamFromWorld> = None;
    let mut best_cost = f64::INFINITY;
    let mut best_inliers = 0usize;
    let mut needed = cfg.max_iterations;
    // No test before the first pose: there is no inlier ratio to test against.
    let mut sprt: Option<Sprt> = None;
    let mut inlier_buf = Vec::with_capacity(n);
    let mut iterations = 0;
    let log_fail = (1.0 - cfg.confidence).ln();

    while iterations < cfg.max_iterations
        && (iterations < cfg.min_iterations || iterations < needed)
    {
        iterations += 1;
        let s = sample3(&mut rng, n);
        let bearings = s.map(|i| Vector3::new(pb.u[i], pb.v[i], 1.0));
        let pts = s.map(|i| pb.world[i]);
        let sols = p3p(&bearings, &pts);
        for model in sols.as_slice() {
            let cost = pb.msac(model, thr2, best_cost, sprt.as_ref());
            if cost >= best_cost {
                continue;
            }
            best_cost = cost;
            best = Some(*model);
            // Local optimisation of the new best model.
            let (lo_model, lo_cost) =
                local_optimisation(pb, model, cost, thr2, lo_loss, cfg, &mut inlier_buf);
            if lo_cost < best_cost {
                best_cost = lo_cost;
                best = Some(lo_model);
            }
            pb.inliers_into(best.as_ref().unwrap(), thr2, &mut inlier_buf);
            best_inliers = inlier_buf.len();
            needed =
                iterations_needed(best_inliers as f64 / n as f64, log_fail, cfg.max_iterations);
            if cfg.early_rejection {
                sprt = Sprt::for_inlier_ratio(best_inliers as f64 / n as f64);
            }
        }
    }

    let Some(model) = best else {
        return RansacOutcome::NoPose {
            iterations,
            best_inliers: 0,
        };
    };
    if best_inliers < cfg.min_inliers {
        return RansacOutcome::NoPose {
            iterations,
            best_inliers,
        };
    }
    // Final refinement on all inliers; a second pass if the refined pose gathers more of them.
    let lo_scale = cfg.loss_scale * cfg.threshold_px;
    let final_loss = RobustLoss::Cauchy(cfg.final_loss_px.map_or(lo_scale, |s| s.min(lo_scale)));
    let final_cfg = RefineConfig {
        max_iterations: cfg.final_lm_iterations,
        loss: final_loss,
        ..RefineConfig::default()
    };
    let mut pose = model;
    pb.inliers_into(&pose, thr2, &mut inlier_buf);
    for _ in 0..2 {
        let before = inlier_buf.len();
        let refined = refine_pose(
            &pose,
            &pb.normalised,
            &pb.world,
            &inlier_buf,
            pb.fx,
            pb.fy,
            &final_cfg,
        );
        if !refined.pose.is_finite() {
            break;
        }
        pose = refined.pose;
        pb.inliers_into(&pose, thr2, &mut inlier_buf);
        if inlier_buf.len() <= before {
            break;
        }
    }
    let mut inliers = vec![false; n];
    for &i in &inlier_buf {
        inliers[i] = true;
    }
    let num_inliers = inlier_buf.len();
    if num_inliers < cfg.min_inliers {
        return RansacOutcome::NoPose {
            iterations,
            best_inliers: num_inliers,
        };
    }
    let score = pb.msac(&pose, thr2, f64::INFINITY, None);
    RansacOutcome::Pose(PoseEstimate {
        t_world_cam: pose.to_world_cam(),
        t_cam_world: pose,
        inliers,
        num_inliers,
        iterations,
        score,
    })
}

/// Re-estimates a model from its inliers: EPnP (a fresh non-minimal fit) in the first round,
/// then IRLS Levenberg-Marquardt; keeps whatever lowers the MSAC cost.
fn local_optimisation(
    pb: &Problem,
    model: &CamFromWorld,
    cost: f64,
    thr2: f64,
    loss: RobustLoss,
    cfg: &RansacConfig,
    buf: &mut Vec<usize>,
) -> (CamFromWorld, f64) {
    let mut best = *model;
    let mut best_cost = cost;
    let lm = RefineConfig {
        max_iterations: cfg.lo_lm_iterations,
        loss,
        ..RefineConfig::default()
    };
    for round in 0..cfg.lo_rounds {
        pb.inliers_into(&best, thr2, buf);
        if buf.len() < 6 {
            break;
        }
        let mut improved = false;
        if round == 0 {
            if let Ok(e) = epnp_subset(&pb.normalised, &pb.world, buf) {
                let c = pb.msac(&e, thr2, best_cost, None);
                if c < best_cost {
                    best = e;
                    best_cost = c;
                    improved = true;
                    pb.inliers_into(&best, thr2, buf);
                }
            }
        }
        let refined = refine_pose(&best, &pb.normalised, &pb.world, buf, pb.fx, pb.fy, &lm);
        let c = pb.msac(&refined.pose, thr2, best_cost, None);
        if c < best_cost {
            best = refined.pose;
            best_cost = c;
            improved = true;
        }
        if !improved {
            break;
        }
    }
    (best, best_cost)
}

impl RansacConfig {
    /// Samples that draw an all-inlier triple, with this configuration's confidence, among
    /// correspondences of which the fraction `inlier_ratio` are inliers; at most
    /// `max_iterations`. A caller that only wants poses at least that well supported can cap
    /// the iterations there.
    pub fn iterations_for_inlier_ratio(&self, inlier_ratio: f64) -> usize {
        let log_fail = (1.0 - self.confidence).ln();
        iterations_needed(inlier_ratio, log_fail, self.max_iterations)
    }
}

/// Samples needed to draw an all-inlier triple with the configured confidence when the
/// fraction `w` of the matches are inliers (`max` for a fraction of 0 or less, or NaN).
fn iterations_needed(w: f64, log_fail: f64, max: usize) -> usize {
    let p_good = w * w * w;
    if p_good >= 1.0 - 1e-12 {
        return 0;
    }
    if p_good <= 0.0 {
        return max;
    }
    let k = log_fail / (1.0 - p_good).ln();
    if k.is_finite() {
        (k.ceil() as usize).min(max)
    } else {
        max
    }
}

fn sample3(rng: &mut ChaCha8Rng, n: usize) -> [usize; 3] {
    let a = rng.gen_range(0..n);
    let mut b = rng.gen_range(0..n - 1);
    if b >= a {
        b += 1;
    }
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    let mut c = rng.gen_range(0..n - 2);
    if c >= lo {
        c += 1;
    }
    if c >= hi {
        c += 1;
    }
    [a, b, c]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{PnpProblem, PnpProblemSpec};

    fn spec(n: usize, outliers: f64, noise: f64) -> PnpProblemSpec {
        PnpProblemSpec {
            n,
            outlier_ratio: outliers,
            noise_px: noise,
            ..PnpProblemSpec::default()
        }
    }

    #[test]
    fn iterations_for_an_inlier_ratio_follow_the_sampling_bound() {
        let cfg = RansacConfig {
            confidence: 0.9999,
            max_iterations: 10_000,
            ..RansacConfig::default()
        };
        // ln(1e-4) / ln(1 - 0.2^3) = 1146.6
        assert_eq!(cfg.iterations_for_inlier_ratio(0.2), 1147);
        assert_eq!(cfg.iterations_for_inlier_ratio(0.5), 69);
        assert_eq!(cfg.iterations_for_inlier_ratio(1.0), 0);
        // Hopeless ratios (and nonsense) stay at the cap.
        assert_eq!(cfg.iterations_for_inlier_ratio(0.05), 10_000);
        assert_eq!(cfg.iterations_for_inlier_ratio(0.0), 10_000);
        assert_eq!(cfg.iterations_for_inlier_ratio(f64::NAN), 10_000);
        assert_eq!(cfg.iterations_for_inlier_ratio(3.0), 0);
    }

    #[test]
    fn sampling_is_distinct() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for n in 3..10 {
            for _ in 0..200 {
                let s = sample3(&mut rng, n);
                assert!(s[0] != s[1] && s[0] != s[2] && s[1] != s[2] && s.iter().all(|&i| i < n));
            }
        }
    }

    #[test]
    fn exact_without_noise_and_outliers() {
        let p = PnpProblem::generate(&spec(50, 0.0, 0.0), 9);
        let out =
            estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &RansacConfig::default())
                .unwrap();
        let est = out.pose().expect("a pose");
        let truth = p.t_world_cam;
        let dr = (est.t_world_cam.rotation.to_rotation_matrix().into_inner()
            - truth.rotation.to_rotation_matrix().into_inner())
        .abs()
        .max();
        let dt = (est.t_world_cam.translation.vector - truth.translation.vector).norm()
            / truth.translation.vector.norm().max(1.0);
        assert!(dr < 1e-8 && dt < 1e-8, "{dr:e} {dt:e}");
        assert_eq!(est.num_inliers, 50);
    }

    #[test]
    fn finds_the_pose_among_outliers_and_flags_them() {
        for (seed, ratio) in [(1u64, 0.5), (2, 0.8)] {
            let p = PnpProblem::generate(&spec(400, ratio, 1.0), seed);
            let cfg = RansacConfig {
                seed,
                ..RansacConfig::default()
            };
            let out = estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &cfg).unwrap();
            let est = out.pose().expect("a pose");
            let (rot, trans) = p.errors(&est.t_world_cam);
            assert!(
                rot < 0.5 && trans < 0.01,
                "ratio {ratio}: {rot} deg, {trans} rel"
            );
            let wrong = est
                .inliers
                .iter()
                .zip(&p.is_inlier)
                .filter(|(a, b)| **a && !**b)
                .count();
            assert!(wrong * 50 < est.num_inliers, "{wrong} outliers accepted");
            // Deterministic for a seed.
            let again = estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &cfg).unwrap();
            let again = again.pose().unwrap();
            assert_eq!(again.inliers, est.inliers);
            assert_eq!(again.t_world_cam, est.t_world_cam);
        }
    }

    #[test]
    fn the_sequential_test_rejects_bad_poses_early_and_keeps_good_ones() {
        // Below 1.5x a bad pose's share of consistent matches the test cannot tell.
        assert!(Sprt::for_inlier_ratio(0.02).is_none());
        assert!(Sprt::for_inlier_ratio(1.0).is_none());
        assert!(Sprt::for_inlier_ratio(f64::NAN).is_none());
        for epsilon in [0.05, 0.1, 0.3, 0.6] {
            let t = Sprt::for_inlier_ratio(epsilon).unwrap();
            // A bad pose (its matches consistent at the bad rate) is rejected within a few
            // hundred matches; at 10 % inliers within 1,000 of them.
            let bad = Sprt::DELTA;
            let chunks_to_reject = (1..100)
                .find(|&c| {
                    let consistent = (c as f64 * 64.0 * bad).round() as usize;
                    t.evidence(consistent, c * 64 - consistent) > t.log_threshold
                })
                .unwrap();
            assert!(
                chunks_to_reject * 64 <= 1000,
                "{epsilon}: {chunks_to_reject}"
            );
            // A pose as good as the best so far only ever gathers evidence for "good".
            let consistent = (2000.0 * epsilon) as usize;
            assert!(t.evidence(consistent, 2000 - consistent) < 0.0, "{epsilon}");
        }
    }

    #[test]
    fn early_rejection_gives_the_same_poses() {
        for (seed, ratio) in [(3u64, 0.5), (4, 0.8), (5, 0.9)] {
            let p = PnpProblem::generate(&spec(1200, ratio, 1.0), seed);
            let with = |early_rejection| RansacConfig {
                seed,
                early_rejection,
                ..RansacConfig::default()
            };
            let run = |cfg: RansacConfig| {
                estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &cfg).unwrap()
            };
            let (on, off) = (run(with(true)), run(with(false)));
            let (on, off) = (on.pose().expect("a pose"), off.pose().expect("a pose"));
            let (rot, trans) = p.errors(&on.t_world_cam);
            assert!(rot < 0.5 && trans < 0.01, "{ratio}: {rot} deg, {trans} rel");
            assert_eq!(on.inliers, off.inliers, "outliers {ratio}");
        }
    }

    #[test]
    fn a_tight_final_loss_follows_the_exact_matches_among_the_inliers() {
        // A quarter of the matches are 3 px off in one direction: inliers at the 4 px
        // threshold, but pulling a loosely refined pose towards themselves.
        let mut p = PnpProblem::generate(&spec(400, 0.0, 0.3), 5);
        for (i, px) in p.pixels.iter_mut().enumerate() {
            if i % 4 == 0 {
                px.x += 3.0;
            }
        }
        let error = |final_loss_px| {
            let cfg = RansacConfig {
                final_loss_px,
                ..RansacConfig::default()
            };
            let out = estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &cfg).unwrap();
            p.errors(&out.pose().expect("a pose").t_world_cam)
        };
        let (loose_r, loose_t) = error(None);
        let (tight_r, tight_t) = error(Some(0.5));
        assert!(
            tight_r < 0.5 * loose_r && tight_t < loose_t,
            "tight {tight_r} deg {tight_t} rel, loose {loose_r} deg {loose_t} rel"
        );
        let bad = RansacConfig {
            final_loss_px: Some(-1.0),
            ..RansacConfig::default()
        };
        assert!(estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &bad).is_err());
    }

    #[test]
    fn threshold_is_in_pixels_with_non_square_pixels() {
        // fx = 300, fy = 900: a threshold in normalised units would treat the axes differently.
        let spec = PnpProblemSpec {
            intrinsics: Intrinsics::new(300.0, 900.0, 250.0, 190.0, 640, 480).unwrap(),
            ..spec(60, 0.0, 0.0)
        };
        let mut p = PnpProblem::generate(&spec, 21);
        p.pixels[0].x += 3.5;
        p.pixels[1].y += 3.5;
        p.pixels[2].x += 4.5;
        p.pixels[3].y += 4.5;
        let out =
            estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &RansacConfig::default())
                .unwrap();
        let est = out.pose().unwrap();
        assert_eq!(&est.inliers[..4], &[true, true, false, false]);
        assert_eq!(est.num_inliers, 58);
    }

    #[test]
    fn planar_scenes_work_without_epnp() {
        // A wall: EPnP refuses planar sets, so LO falls back to Levenberg-Marquardt alone.
        let mut p = PnpProblem::generate(&spec(300, 0.3, 1.0), 8);
        let t_cam_world = p.t_world_cam.inverse();
        let k = p.intrinsics;
        for (i, x) in p.world.iter_mut().enumerate() {
            let c = t_cam_world * *x;
            // Re-place every point on the plane z = 3 in the camera, keeping its ray.
            let on_plane = Point3::new(c.x / c.z * 3.0, c.y / c.z * 3.0, 3.0);
            *x = p.t_world_cam * on_plane;
            if p.is_inlier[i] {
                let px = k.project(&on_plane).unwrap();
                assert!((px - p.pixels[i]).norm() < 10.0);
            }
        }
        p.scene_depth = 3.0;
        let out =
            estimate_absolute_pose(&p.pixels, &p.world, &k, &RansacConfig::default()).unwrap();
        let (rot, trans) = p.errors(&out.pose().unwrap().t_world_cam);
        assert!(rot < 0.5 && trans < 0.01, "{rot} deg, {trans} rel");
    }

    #[test]
    fn degenerate_inputs_never_panic() {
        let k = Intrinsics::new(500.0, 510.0, 320.0, 240.0, 640, 480).unwrap();
        let cfg = RansacConfig::default();
        let px = vec![Point2::new(300.0, 200.0); 3];
        let w = vec![Point3::new(0.0, 0.0, 2.0); 3];
        assert_eq!(
            estimate_absolute_pose(&px, &w, &k, &cfg).unwrap_err(),
            PnpError::TooFew(3)
        );
        assert!(matches!(
            estimate_absolute_pose(&px, &w[..2], &k, &cfg),
            Err(PnpError::LengthMismatch { .. })
        ));
        // Duplicates: every sample is degenerate.
        let px = vec![Point2::new(300.0, 200.0); 20];
        let w = vec![Point3::new(0.0, 0.0, 2.0); 20];
        assert!(estimate_absolute_pose(&px, &w, &k, &cfg)
            .unwrap()
            .pose()
            .is_none());
        // Collinear world points.
        let w: Vec<Point3<f64>> = (0..20)
            .map(|i| Point3::new(i as f64 * 0.1, 0.0, 2.0))
            .collect();
        let px: Vec<Point2<f64>> = (0..20)
            .map(|i| Point2::new(300.0 + i as f64 * 10.0, 240.0))
            .collect();
        assert!(estimate_absolute_pose(&px, &w, &k, &cfg)
            .unwrap()
            .pose()
            .is_none());
        // Points behind the camera: the observations are those of points in front, mirrored.
        let p = PnpProblem::generate(&spec(30, 0.0, 0.0), 4);
        let behind: Vec<Point3<f64>> = p
            .world
            .iter()
            .map(|x| {
                let c = p.t_world_cam.inverse() * x;
                p.t_world_cam * Point3::new(c.x, c.y, -c.z)
            })
            .collect();
        let out = estimate_absolute_pose(&p.pixels, &behind, &p.intrinsics, &cfg).unwrap();
        if let Some(est) = out.pose() {
            assert!(est.num_inliers >= cfg.min_inliers);
        }
        // NaN.
        let mut px = p.pixels.clone();
        px[7].x = f64::NAN;
        assert_eq!(
            estimate_absolute_pose(&px, &p.world, &p.intrinsics, &cfg).unwrap_err(),
            PnpError::NonFinite(7)
        );
        let bad = RansacConfig {
            threshold_px: f64::NAN,
            ..cfg
        };
        assert!(matches!(
            estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &bad),
            Err(PnpError::BadConfig(_))
        ));
    }
}
