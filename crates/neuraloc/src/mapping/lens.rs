//! The colour camera's radial distortion, estimated from the mapping frames themselves.
//!
//! Datasets rarely publish it (7-Scenes gives a focal length only) and its effect is large for
//! a neural map: every mapping frame sees a point at a different image radius, so without
//! the model the training rays of one surface point disagree by pixels, the field blends
//! descriptors that belong to neighbouring points, and PnP then places the camera behind its
//! true position. The mapping frames carry what is needed to measure it: their poses and
//! depth. A keypoint of one frame, lifted with its depth and projected into a second frame,
//! must land on the keypoint it matches there; with the wrong model it misses by an amount
//! that grows with the radius. [`calibrate`] picks frame pairs with a clear viewpoint change,
//! matches their keypoints (mutual nearest neighbours), and chooses the k1 (one coefficient:
//! a second one is not determined by this data) that minimises the robust reprojection cost
//! of those matches in both directions. The estimate is applied only when it explains the
//! matches clearly better than the pinhole model, so undistorted data stays undistorted.

use super::registered::RegisteredDepth;
use super::surface::lift_keypoint;
use crate::data::{Dataset, FrameInfo};
use crate::geometry::{Intrinsics, Pose, RadialDistortion};
use nalgebra::Point2;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Settings of the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LensOptions {
    /// Frame pairs measured (anchors spread over the mapping frames).
    pub max_pairs: usize,
    /// Best keypoints per frame that are matched.
    pub keypoints: usize,
    /// The rotation between the two frames of a pair that is sought, degrees: enough for
    /// points to cross between the image centre and its border, little enough for overlap.
    pub target_rotation_deg: f64,
    /// Partners are searched among the next this many mapping frames of the same sequence.
    pub partner_window: usize,
    /// Matches whose pinhole reprojection misses by more than this are outliers, pixels at
    /// 640 pixels of width.
    pub gate_px: f64,
    /// Residuals are truncated here in the cost, pixels at 640 pixels of width.
    pub truncation_px: f64,
    /// The estimate must lower the cost by at least this fraction to be applied.
    pub min_improvement: f64,
    /// ... and the fits on each half of the pairs must agree in sign and both be at least
    /// this large: otherwise the data does not tell distortion from noise.
    pub min_k1: f64,
    /// k1 is searched in `[-k1_range, k1_range]`.
    pub k1_range: f64,
}

impl Default for LensOptions {
    fn default() -> Self {
        Self {
            max_pairs: 48,
            keypoints: 2048,
            target_rotation_deg: 15.0,
            partner_window: 12,
            gate_px: 12.0,
            truncation_px: 4.0,
            min_improvement: 0.005,
            min_k1: 0.01,
            k1_range: 0.35,
        }
    }
}

/// Where a map's colour distortion came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LensSource {
    /// Estimated from the mapping frames and applied.
    Estimated,
    /// Given in the settings.
    Given,
    /// A pinhole camera: given as one, or the estimate was not applied.
    #[default]
    None,
}

impl LensSource {
    pub fn name(self) -> &'static str {
        match self {
            LensSource::Estimated => "estimated",
            LensSource::Given => "given",
            LensSource::None => "none",
        }
    }
}

/// What the estimate found, for the mapping report.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LensReport {
    pub source: LensSource,
    pub k1: f64,
    pub k2: f64,
    /// Frame pairs and matches the estimate used (0 when it was given).
    pub pairs: usize,
    pub matches: usize,
    /// Median reprojection error of the matches with the pinhole model and with the estimate,
    /// pixels (both directions pooled).
    pub median_residual_px_pinhole: f64,
    pub median_residual_px_fitted: f64,
    /// The fitted k1 before the acceptance test (equal to `k1` when it was applied), and the
    /// fits on each half of the pairs.
    pub fitted_k1: f64,
    pub half_fits_k1: [f64; 2],
}

/// One frame as the estimate sees it.
pub struct LensView {
    pub pose: Pose,
    pub k: Intrinsics,
    /// Observed keypoint pixels, best first.
    pub keypoints: Vec<[f32; 2]>,
    /// `keypoints.len() x dim`, unit rows.
    pub descriptors: Vec<f32>,
    pub dim: usize,
    pub depth: RegisteredDepth,
    pub max_relative_depth_step: f32,
}

impl LensView {
    /// The world point of observed keypoint `i` under distortion `d`.
    fn lift(&self, d: &RadialDistortion, i: usize) -> Option<nalgebra::Point3<f64>> {
        lift_keypoint(
            &self.k,
            &self.pose,
            &self.depth,
            d,
            self.keypoints[i],
            self.max_relative_depth_step,
        )
        .map(|(_, world)| world)
    }

    /// Where a world point is observed in this frame under distortion `d`.
    fn observe(&self, d: &RadialDistortion, p: &nalgebra::Point3<f64>) -> Option<Point2<f64>> {
        let ideal = self.k.project(&(self.pose.inverse() * p))?;
        Some(d.distort(&self.k, &ideal))
    }
}

/// Matched keypoints of two views.
#[derive(Debug, Clone)]
pub struct LensPair {
    pub a: usize,
    pub b: usize,
    pub matches: Vec<(usize, usize)>,
}

/// Reprojection errors of every match of `pairs` under `d`, in both directions (matches whose
/// keypoint has no depth, or whose point falls behind the other camera, are skipped).
///
/// Each pair and direction first loses its median offset: the frames' relative pose is off by
/// a little (the ground truth's error, rolling shutter, the colour camera's time offset), which
/// moves all of a pair's matches by about the same amount, while distortion moves them by an
/// amount that depends on where they are. Without this the pose errors swamp the signal. (A
/// full 2D similarity absorbs more of the pose error, but its scale also absorbs part of the
/// radial signal: on redkitchen it shrank the estimate by a third.)
pub fn residuals(views: &[LensView], pairs: &[LensPair], d: &RadialDistortion) -> Vec<f64> {
    pairs
        .par_iter()
        .flat_map_iter(|p| {
            let (va, vb) = (&views[p.a], &views[p.b]);
            let one_way = |from: &LensView, to: &LensView, flip: bool| -> Vec<f64> {
                let offsets: Vec<[f64; 2]> = p
                    .matches
                    .iter()
                    .filter_map(|&(i, j)| {
                        let (i, j) = if flip { (j, i) } else { (i, j) };
                        let x = from.lift(d, i)?;
                        let seen = to.observe(d, &x)?;
                        let kp = to.keypoints[j];
                        Some([seen.x - kp[0] as f64, seen.y - kp[1] as f64])
                    })
                    .collect();
                let shift = [0, 1].map(|c| median(offsets.iter().map(|o| o[c]).collect()));
                offsets
                    .iter()
                    .map(|o| (o[0] - shift[0]).hypot(o[1] - shift[1]))
                    .collect()
            };
            let mut r = one_way(va, vb, false);
            r.extend(one_way(vb, va, true));
            r
        })
        .collect()
}

fn truncated_cost(r: &[f64], tau: f64) -> f64 {
    if r.is_empty() {
        return f64::INFINITY;
    }
    r.iter().map(|e| e.min(tau).powi(2)).sum::<f64>() / r.len() as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Pairs of mapping frames (indices into `frames`) with a clear viewpoint change: up to
/// `max_pairs` anchors spread evenly, each with the partner among the next `window` frames of
/// its sequence whose rotation is closest to `target_deg` (at most twice that, and less than
/// 1 m away).
pub fn choose_pairs(frames: &[FrameInfo], opts: &LensOptions) -> Vec<(usize, usize)> {
    let n = frames.len();
    if n < 2 || opts.max_pairs == 0 {
        return Vec::new();
    }
    let anchors = opts.max_pairs.min(n - 1);
    let mut pairs = Vec::new();
    for a_i in 0..anchors {
        let a = a_i * (n - 1) / anchors;
        let fa = &frames[a];
        let best = (a + 1..(a + 1 + opts.partner_window).min(n))
            .filter(|&b| frames[b].sequence == fa.sequence)
            .filter_map(|b| {
                let rel = fa.pose.inverse() * frames[b].pose;
                let deg = rel.rotation.angle().to_degrees();
                let ok = deg <= 2.0 * opts.target_rotation_deg
                    && rel.translation.vector.norm() < 1.0
                    && deg >= 1.0;
                ok.then_some((b, (deg - opts.target_rotation_deg).abs()))
            })
            .min_by(|x, y| x.1.total_cmp(&y.1));
        if let Some((b, _)) = best {
            if !pairs.contains(&(a, b)) {
                pairs.push((a, b));
            }
        }
    }
    pairs
}

/// Mutual nearest neighbours of two views, kept when their pinhole reprojection (both ways)
/// is within `gate` pixels.
pub fn match_views(views: &[LensView], a: usize, b: usize, gate: f64) -> LensPair {
    let (va, vb) = (&views[a], &views[b]);
    let mutual = neuraloc_features::extractor::mutual_nearest_neighbours(
        &va.descriptors,
        &vb.descriptors,
        va.dim,
    );
    let pinhole = RadialDistortion::NONE;
    let close = |from: &LensView, to: &LensView, i: usize, j: usize| {
        let (Some(x), kp) = (from.lift(&pinhole, i), to.keypoints[j]) else {
            return false;
        };
        to.observe(&pinhole, &x)
            .is_some_and(|s| (s.x - kp[0] as f64).hypot(s.y - kp[1] as f64) <= gate)
    };
    let matches = mutual
        .into_iter()
        .filter(|&(i, j)| close(va, vb, i, j) && close(vb, va, j, i))
        .collect();
    LensPair { a, b, matches }
}

/// The k1 that minimises the truncated reprojection cost of `pairs`: a grid over the range,
/// then a finer grid around the best (the cost is cheap, and a grid cannot be trapped by the
/// truncation's flat regions as a descent could).
pub fn fit_k1(views: &[LensView], pairs: &[LensPair], opts: &LensOptions, tau: f64) -> (f64, f64) {
    let k = &views[0].k;
    let cost = |k1: f64| {
        let d = RadialDistortion::new(k1, 0.0);
        if d.validate(k).is_err() {
            return f64::INFINITY;
        }
        truncated_cost(&residuals(views, pairs, &d), tau)
    };
    let mut best = (0.0, cost(0.0));
    let coarse = 0.01;
    let steps = (opts.k1_range / coarse).round() as i64;
    for s in -steps..=steps {
        let k1 = s as f64 * coarse;
        let c = cost(k1);
        if c < best.1 {
            best = (k1, c);
        }
    }
    let centre = best.0;
    for s in -10..=10 {
        let k1 = centre + s as f64 * coarse / 10.0;
        let c = cost(k1);
        if c < best.1 {
            best = (k1, c);
        }
    }
    best
}

/// Loads the views of the chosen pairs, estimates k1, and decides whether to apply it.
pub fn calibrate(
    dataset: &dyn Dataset,
    pipeline: &super::features::FeaturePipeline,
    max_relative_depth_step: f32,
    opts: &LensOptions,
) -> Result<(RadialDistortion, LensReport), super::MappingError> {
    let frames = dataset.mapping();
    let pairs = choose_pairs(frames, opts);
    let mut report = LensReport::default();
    // A camera model must be one per map: mixed intrinsics are left alone.
    let k = match frames.first() {
        Some(f) if frames.iter().all(|g| g.k_colour == f.k_colour) => f.k_colour,
        _ => return Ok((RadialDistortion::NONE, report)),
    };
    let mut index: Vec<usize> = pairs.iter().flat_map(|&(a, b)| [a, b]).collect();
    index.sort_unstable();
    index.dedup();
    let mut views = Vec::with_capacity(index.len());
    for &i in &index {
        let frame = dataset.load(&frames[i])?;
        let f = pipeline.extract(&frame)?;
        let m = f.local.len().min(opts.keypoints);
        let dim = f.local.dim;
        views.push(LensView {
            pose: frame.info.pose,
            k,
            keypoints: f.local.keypoints[..m].to_vec(),
            descriptors: f.local.descriptors[..m * dim].to_vec(),
            dim,
            depth: RegisteredDepth::from_frame(&frame),
            max_relative_depth_step,
        });
    }
    let scale = k.width as f64 / 640.0;
    let (gate, tau) = (opts.gate_px * scale, opts.truncation_px * scale);
    let slot = |i: usize| index.binary_search(&i).expect("indexed");
    let matched: Vec<LensPair> = pairs
        .iter()
        .map(|&(a, b)| match_views(&views, slot(a), slot(b), gate))
        .filter(|p| !p.matches.is_empty())
        .collect();
    report.pairs = matched.len();
    report.matches = matched.iter().map(|p| p.matches.len()).sum();
    // Too little to say anything: keep the pinhole model.
    if report.matches < 500 {
        return Ok((RadialDistortion::NONE, report));
    }
    let pinhole = residuals(&views, &matched, &RadialDistortion::NONE);
    let pinhole_cost = truncated_cost(&pinhole, tau);
    let (k1, cost) = fit_k1(&views, &matched, opts, tau);
    let fitted = RadialDistortion::new(k1, 0.0);
    report.fitted_k1 = k1;
    report.median_residual_px_pinhole = median(pinhole);
    report.median_residual_px_fitted = median(residuals(&views, &matched, &fitted));
    // The same fit on each half of the pairs (alternating, so both halves span the scene).
    let half = |parity: usize| -> Vec<LensPair> {
        matched.iter().skip(parity).step_by(2).cloned().collect()
    };
    let (k1_even, _) = fit_k1(&views, &half(0), opts, tau);
    let (k1_odd, _) = fit_k1(&views, &half(1), opts, tau);
    report.half_fits_k1 = [k1_even, k1_odd];
    let stable = k1_even.signum() == k1.signum()
        && k1_odd.signum() == k1.signum()
        && k1_even.abs().min(k1_odd.abs()) >= opts.min_k1;
    if stable && cost <= (1.0 - opts.min_improvement) * pinhole_cost {
        report.source = LensSource::Estimated;
        report.k1 = k1;
        Ok((fitted, report))
    } else {
        Ok((RadialDistortion::NONE, report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};

    /// A camera looking at a textured wall (world z = 3 m), rotated by `yaw` about y and
    /// `pitch` about x, and moved sideways.
    fn camera(yaw_deg: f64, pitch_deg: f64, x: f64) -> Pose {
        Isometry3::from_parts(
            Translation3::new(x, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(pitch_deg.to_radians(), yaw_deg.to_radians(), 0.0),
        )
    }

    /// A view of the wall's points through a lens `d`: observed keypoints, one random
    /// descriptor per wall point (shared by all views, so matching is exact), and the wall's
    /// depth rendered per pinhole pixel.
    fn view(
        pose: Pose,
        k: Intrinsics,
        d: &RadialDistortion,
        wall: &[(Point3<f64>, Vec<f32>)],
    ) -> LensView {
        let mut keypoints = Vec::new();
        let mut descriptors = Vec::new();
        for (p, desc) in wall {
            let Some(ideal) = k.project(&(pose.inverse() * p)) else {
                continue;
            };
            let obs = d.distort(&k, &ideal);
            if k.contains(&obs) {
                keypoints.push([obs.x as f32, obs.y as f32]);
                descriptors.extend_from_slice(desc);
            }
        }
        let (w, h) = (k.width as usize, k.height as usize);
        let mut depth = vec![0.0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                let dir = pose.rotation * k.ray_direction(&Point2::new(u as f64, v as f64));
                let o = pose.translation.vector;
                let t = (3.0 - o.z) / dir.z; // distance factor to the wall along dir (z_cam = 1)
                if t > 0.0 {
                    depth[v * w + u] = t as f32;
                }
            }
        }
        LensView {
            pose,
            k,
            keypoints,
            descriptors,
            dim: 8,
            depth: RegisteredDepth {
                width: k.width,
                height: k.height,
                depth,
            },
            max_relative_depth_step: 0.05,
        }
    }

    fn wall() -> Vec<(Point3<f64>, Vec<f32>)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        (0..1500)
            .map(|_| {
                let p = Point3::new(rng.gen_range(-3.0..3.0), rng.gen_range(-2.2..2.2), 3.0);
                let mut d: Vec<f32> = (0..8).map(|_| rng.gen_range(-1.0..1.0)).collect();
                let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
                d.iter_mut().for_each(|v| *v /= n);
                (p, d)
            })
            .collect()
    }

    fn fitted(truth: RadialDistortion) -> f64 {
        let k = Intrinsics::new(260.0, 260.0, 160.0, 120.0, 320, 240).unwrap();
        let wall = wall();
        let poses = [
            camera(0.0, 0.0, 0.0),
            camera(14.0, 3.0, 0.1),
            camera(-6.0, -10.0, -0.2),
            camera(8.0, 12.0, 0.3),
        ];
        let views: Vec<LensView> = poses.iter().map(|p| view(*p, k, &truth, &wall)).collect();
        let pairs: Vec<LensPair> = [(0, 1), (0, 2), (1, 3), (2, 3)]
            .iter()
            .map(|&(a, b)| match_views(&views, a, b, 40.0))
            .collect();
        let counts: Vec<usize> = pairs.iter().map(|p| p.matches.len()).collect();
        let kps: Vec<usize> = views.iter().map(|v| v.keypoints.len()).collect();
        assert!(counts.iter().all(|&c| c > 150), "{counts:?} of {kps:?}");
        fit_k1(&views, &pairs, &LensOptions::default(), 2.0).0
    }

    #[test]
    fn the_distortion_of_a_synthetic_lens_is_recovered() {
        let k1 = fitted(RadialDistortion::new(-0.08, 0.0));
        assert!((k1 + 0.08).abs() <= 0.003, "fitted {k1}");
        let k1 = fitted(RadialDistortion::new(0.05, 0.0));
        assert!((k1 - 0.05).abs() <= 0.003, "fitted {k1}");
        // A pinhole camera stays one.
        let k1 = fitted(RadialDistortion::NONE);
        assert!(k1.abs() <= 0.002, "fitted {k1}");
    }

    #[test]
    fn pairs_have_a_clear_viewpoint_change_within_one_sequence() {
        let k = Intrinsics::new(260.0, 260.0, 160.0, 120.0, 320, 240).unwrap();
        let info = |i: usize, yaw: f64, seq: &str| FrameInfo {
            name: format!("f{i}"),
            role: crate::data::Role::Mapping,
            sequence: seq.into(),
            index: i,
            source: crate::data::FrameSource::Synthetic { index: i },
            pose: camera(yaw, 0.0, 0.0),
            k_colour: k,
            k_depth: k,
            t_colour_depth: Pose::identity(),
            depth_encoding: crate::data::DepthEncoding::new(1000.0, vec![]),
        };
        let frames: Vec<FrameInfo> = (0..10)
            .map(|i| info(i, 2.0 * i as f64, if i < 8 { "a" } else { "b" }))
            .collect();
        let opts = LensOptions {
            max_pairs: 4,
            target_rotation_deg: 6.0,
            ..Default::default()
        };
        let pairs = choose_pairs(&frames, &opts);
        assert!(!pairs.is_empty());
        for (a, b) in pairs {
            assert!(b > a);
            assert_eq!(frames[a].sequence, frames[b].sequence);
            let deg = (frames[a].pose.inverse() * frames[b].pose)
                .rotation
                .angle()
                .to_degrees();
            assert!((1.0..=12.0).contains(&deg), "{a} {b}: {deg}");
        }
        // Where the window holds one, the partner is the frame nearest the target rotation.
        assert!(choose_pairs(&frames, &opts).contains(&(0, 3)));
    }
}
