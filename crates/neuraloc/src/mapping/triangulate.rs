//! Multi-view refinement of the lifted keypoints' depth: each keypoint a frame lifted with its
//! own depth is looked for in the other mapping frames that see it, and its depth along its
//! ray is moved to where those observations put it, with the sensor's depth as a prior.
//!
//! Why: the depth image places a point with the depth camera's model (its intrinsics, the
//! depth-to-colour calibration, the depth scale), the poses place the colour camera. Where the
//! two disagree, a point lifted from depth is where the depth camera saw it, not where the
//! colour images that the poses were estimated from put it; when the poses come from an SfM
//! reconstruction of the colour images (the 7-Scenes SfM pseudo ground truth), the depth
//! clouds of two frames disagree by centimetres (`neuraloc dataset consistency`) while the
//! images agree to a pixel. The colour observations of the other frames measure the depth in
//! the poses' own geometry.
//!
//! The estimate for one keypoint: the frames whose centre lies off its ray and whose image
//! it projects into are searched for the keypoint along the segment of its epipolar line that
//! the prior's depth range spans (within a pixel radius), by descriptor similarity with a
//! margin over the runner-up; the depth then minimises the robust reprojection error of those
//! observations plus the prior's term, by Gauss-Newton along the ray (one unknown). A
//! keypoint that nobody else observes keeps its sensor depth.
//!
//! Written by hand: it is a one-dimensional least-squares problem per point with a search of
//! a few pixels; no crate does the epipolar search over these keypoint lists.

use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::surface::LiftedKeypoint;
use crate::geometry::{Intrinsics, Pose};

/// Settings of the refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulationOptions {
    /// Other frames searched per frame: those with the largest baselines among the ones that
    /// see most of its points.
    pub max_views: usize,
    /// A frame is a partner when at least this fraction of the frame's points project into
    /// it, in front of it.
    pub min_overlap: f64,
    /// ... and when its optical axis is within this angle of the frame's (degrees): beyond
    /// it, descriptors stop matching reliably.
    pub max_axis_angle_deg: f64,
    /// The prior's standard deviation, as a fraction of the sensor depth.
    pub prior_relative_sigma: f64,
    /// Standard deviation of a keypoint's position, in pixels of its image.
    pub pixel_sigma: f64,
    /// Search radius around the epipolar segment, in pixels of the image.
    pub search_radius_px: f64,
    /// Cosine similarity a match needs, and its margin over the second best in the window.
    pub min_similarity: f32,
    pub min_margin: f32,
    /// Residuals beyond this many `pixel_sigma` are outliers (dropped, then solved again).
    pub gate_sigmas: f64,
    /// A match counts only when the keypoint it found finds the first one back along its own
    /// epipolar segment.
    pub mutual: bool,
    /// Fewer observations than this (after the outlier gate) leave the sensor depth.
    pub min_observations: usize,
}

impl Default for TriangulationOptions {
    fn default() -> Self {
        Self {
            max_views: 16,
            min_overlap: 0.3,
            max_axis_angle_deg: 40.0,
            prior_relative_sigma: 0.02,
            pixel_sigma: 1.0,
            search_radius_px: 3.0,
            min_similarity: 0.7,
            min_margin: 0.03,
            gate_sigmas: 3.0,
            mutual: true,
            min_observations: 1,
        }
    }
}

/// One mapping frame as the refinement sees it: its colour camera, its keypoints' pinhole
/// pixels (undistorted) and their descriptors.
pub struct View {
    pub pose: Pose,
    pub k: Intrinsics,
    /// Pinhole pixels of every keypoint.
    pub pixels: Vec<[f32; 2]>,
    /// `pixels.len() x dim`, unit rows, in 8-bit fixed point (x 127): a quarter of f32 for
    /// a whole pass of frames held at once, and a cosine within 1 % of the f32 one.
    pub descriptors: Vec<i8>,
    pub dim: usize,
    grid: PixelGrid,
}

impl View {
    pub fn new(
        pose: Pose,
        k: Intrinsics,
        pixels: Vec<[f32; 2]>,
        descriptors: &[f32],
        dim: usize,
    ) -> Self {
        let grid = PixelGrid::new(&pixels, k.width, k.height, GRID_CELL_PX);
        Self {
            pose,
            k,
            pixels,
            descriptors: descriptors
                .iter()
                .map(|v| (v.clamp(-1.0, 1.0) * DESCRIPTOR_SCALE).round() as i8)
                .collect(),
            dim,
            grid,
        }
    }

    fn descriptor(&self, i: usize) -> &[i8] {
        &self.descriptors[i * self.dim..(i + 1) * self.dim]
    }

    fn centre(&self) -> Vector3<f64> {
        self.pose.translation.vector
    }

    fn axis(&self) -> Vector3<f64> {
        self.pose.rotation * Vector3::z()
    }

    /// The pinhole pixel of a world point and its camera-frame position, `None` behind it.
    fn project(&self, world: &Vector3<f64>) -> Option<([f64; 2], Vector3<f64>)> {
        let pc = self.pose.rotation.inverse() * (world - self.centre());
        let px = self.k.project(&Point3::from(pc))?;
        Some(([px.x, px.y], pc))
    }

    /// Whether a pinhole pixel lies in the image.
    fn sees(&self, px: [f64; 2]) -> bool {
        self.k.contains(&Point2::new(px[0], px[1]))
    }

    /// The world direction through a pinhole pixel, scaled so that a multiple `z` of it from
    /// the centre reaches depth `z` along the camera's axis.
    fn ray(&self, pixel: [f32; 2]) -> Vector3<f64> {
        self.pose.rotation
            * self
                .k
                .ray_direction(&Point2::new(pixel[0] as f64, pixel[1] as f64))
    }
}

/// Side of the keypoint grid's cells (pixels): a few times the search radius, so that a
/// short segment's window touches a handful of cells.
const GRID_CELL_PX: f64 = 8.0;

/// Keypoint indices bucketed by square image cells, for the search around a segment.
struct PixelGrid {
    cell: f64,
    cols: usize,
    rows: usize,
    /// `start[c]..start[c + 1]` indexes `items` for cell `c`.
    start: Vec<u32>,
    items: Vec<u32>,
}

impl PixelGrid {
    fn new(pixels: &[[f32; 2]], width: u32, height: u32, cell: f64) -> Self {
        let cols = (width as f64 / cell).ceil().max(1.0) as usize;
        let rows = (height as f64 / cell).ceil().max(1.0) as usize;
        let cell_of = |p: &[f32; 2]| {
            let cx = ((p[0] as f64 / cell).max(0.0) as usize).min(cols - 1);
            let cy = ((p[1] as f64 / cell).max(0.0) as usize).min(rows - 1);
            cy * cols + cx
        };
        let mut count = vec![0u32; cols * rows + 1];
        for p in pixels {
            count[cell_of(p) + 1] += 1;
        }
        for c in 1..count.len() {
            count[c] += count[c - 1];
        }
        let mut fill = count.clone();
        let mut items = vec![0u32; pixels.len()];
        for (i, p) in pixels.iter().enumerate() {
            let c = cell_of(p);
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        Self {
            cell,
            cols,
            rows,
            start: count,
            items,
        }
    }

    /// Calls `f` with every keypoint in the cells that the box `[lo, hi]` touches.
    fn for_each_in_box(&self, lo: [f64; 2], hi: [f64; 2], mut f: impl FnMut(usize)) {
        let c0 = ((lo[0] / self.cell).floor().max(0.0) as usize).min(self.cols - 1);
        let c1 = ((hi[0] / self.cell).floor().max(0.0) as usize).min(self.cols - 1);
        let r0 = ((lo[1] / self.cell).floor().max(0.0) as usize).min(self.rows - 1);
        let r1 = ((hi[1] / self.cell).floor().max(0.0) as usize).min(self.rows - 1);
        for r in r0..=r1 {
            for c in c0..=c1 {
                let cell = r * self.cols + c;
                for &i in &self.items[self.start[cell] as usize..self.start[cell + 1] as usize] {
                    f(i as usize);
                }
            }
        }
    }
}

/// What the refinement did, for the mapping report.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TriangulationReport {
    /// Lifted keypoints looked at, and of them those observed in another frame and moved.
    pub points: usize,
    pub refined: usize,
    /// Mean observations per refined point.
    pub mean_observations: f64,
    /// Median depth change of the refined points (cm) and median relative change.
    pub median_change_cm: f64,
    pub median_relative_change: f64,
    /// Median of the signed relative change, and its quartiles: a depth scale the images
    /// disagree with shows as a shift of all of them.
    pub signed_relative_change_quartiles: [f64; 3],
    /// Median reprojection error of the observations (pixels of their images) at the sensor
    /// depth and at the refined depth.
    pub median_residual_before_px: f64,
    pub median_residual_after_px: f64,
}

/// One point's observation in another view: its pinhole pixel.
#[derive(Clone, Copy)]
struct Observation {
    view: usize,
    pixel: [f64; 2],
}

/// Refines the depth of every frame's lifted keypoints (`lifted[i]` belongs to `views[i]`, by
/// keypoint index) in place; see the module doc.
pub fn refine_depths(
    views: &[View],
    lifted: &mut [Vec<LiftedKeypoint>],
    opts: &TriangulationOptions,
) -> TriangulationReport {
    assert_eq!(
        views.len(),
        lifted.len(),
        "one list of lifted keypoints per view"
    );
    let partners: Vec<Vec<usize>> = (0..views.len())
        .into_par_iter()
        .map(|i| partners_of(views, i, &lifted[i], opts))
        .collect();
    let all: Vec<PointStat> = lifted
        .par_iter_mut()
        .enumerate()
        .flat_map_iter(|(i, pts)| {
            let partners = &partners[i];
            pts.iter_mut()
                .filter_map(move |p| refine_point(views, i, partners, p, opts))
                .collect::<Vec<_>>()
        })
        .collect();
    let mut report = TriangulationReport {
        points: lifted.iter().map(Vec::len).sum(),
        refined: all.len(),
        ..Default::default()
    };
    if all.is_empty() {
        return report;
    }
    report.mean_observations =
        all.iter().map(|s| s.observations as f64).sum::<f64>() / all.len() as f64;
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    report.median_change_cm = median(all.iter().map(|s| s.change_m.abs() * 100.0).collect());
    report.median_relative_change = median(all.iter().map(|s| s.relative_change.abs()).collect());
    let mut signed: Vec<f64> = all.iter().map(|s| s.relative_change).collect();
    signed.sort_by(f64::total_cmp);
    let q = |f: f64| signed[((signed.len() - 1) as f64 * f) as usize];
    report.signed_relative_change_quartiles = [q(0.25), q(0.5), q(0.75)];
    report.median_residual_before_px = median(all.iter().map(|s| s.residual_before).collect());
    report.median_residual_after_px = median(all.iter().map(|s| s.residual_after).collect());
    report
}

struct PointStat {
    observations: usize,
    change_m: f64,
    relative_change: f64,
    residual_before: f64,
    residual_after: f64,
}

/// The frames searched for `views[i]`'s points: overlapping, similar viewing direction, off
/// the points' rays; the largest baselines first.
fn partners_of(
    views: &[View],
    i: usize,
    lifted: &[LiftedKeypoint],
    opts: &TriangulationOptions,
) -> Vec<usize> {
    let me = &views[i];
    let step = (lifted.len() / 64).max(1);
    let sample: Vec<Vector3<f64>> = lifted
        .iter()
        .step_by(step)
        .map(|l| l.world.coords)
        .collect();
    if sample.is_empty() {
        return Vec::new();
    }
    let depth = {
        let mut d: Vec<f64> = lifted
            .iter()
            .step_by(step)
            .map(|l| l.depth as f64)
            .collect();
        d.sort_by(f64::total_cmp);
        d[d.len() / 2]
    };
    let cos_max = opts.max_axis_angle_deg.to_radians().cos();
    let mut found: Vec<(usize, f64)> = views
        .iter()
        .enumerate()
        .filter(|(j, _)| *j != i)
        .filter_map(|(j, v)| {
            let baseline = (v.centre() - me.centre()).norm();
            // A partner on top of the frame adds nothing to a depth: its rays are the same.
            if baseline < 0.01 * depth || v.axis().dot(&me.axis()) < cos_max {
                return None;
            }
            let inside = sample
                .iter()
                .filter(|w| v.project(w).is_some_and(|(px, _)| v.sees(px)))
                .count();
            (inside as f64 >= opts.min_overlap * sample.len() as f64).then_some((j, baseline))
        })
        .collect();
    // Far partners constrain a depth best. Nearest first observed more points (95 % against
    // 52 % on redkitchen under the SfM poses) but localized the neural map's median 0.03 cm
    // worse, 2.6 points fewer within (1 cm, 1 deg).
    found.sort_by(|a, b| b.1.total_cmp(&a.1));
    found.truncate(opts.max_views);
    found.into_iter().map(|(j, _)| j).collect()
}

/// Fixed-point scale of the stored descriptors.
const DESCRIPTOR_SCALE: f32 = 127.0;

/// The cosine of two stored unit descriptors.
fn dot(a: &[i8], b: &[i8]) -> f32 {
    let s: i32 = a.iter().zip(b).map(|(x, y)| *x as i32 * *y as i32).sum();
    s as f32 / (DESCRIPTOR_SCALE * DESCRIPTOR_SCALE)
}

/// Searches the partners for `p` and refines its depth; `None` when nobody observes it.
fn refine_point(
    views: &[View],
    i: usize,
    partners: &[usize],
    p: &mut LiftedKeypoint,
    opts: &TriangulationOptions,
) -> Option<PointStat> {
    let me = &views[i];
    // Pixels of the image itself, not of a 640-wide one: a keypoint's localization noise is
    // about a pixel at the resolution it was detected at (as `localize.refine_loss_px`).
    let pixel_sigma = opts.pixel_sigma;
    let radius = opts.search_radius_px;
    let ray = me.ray(me.pixels[p.index]);
    let c = me.centre();
    let z0 = p.depth as f64;
    let sigma_z = opts.prior_relative_sigma * z0;
    let (z_lo, z_hi) = ((z0 - 3.0 * sigma_z).max(0.5 * z0), z0 + 3.0 * sigma_z);
    let desc = me.descriptor(p.index);
    let mut obs: Vec<Observation> = Vec::with_capacity(partners.len());
    for &j in partners {
        let v = &views[j];
        let (Some((a, pa)), Some((b, pb))) =
            (v.project(&(c + ray * z_lo)), v.project(&(c + ray * z_hi)))
        else {
            continue;
        };
        if !v.sees(a) && !v.sees(b) {
            continue;
        }
        let Some(m) = best_on_segment(v, a, b, radius, desc) else {
            continue;
        };
        if m.similarity < opts.min_similarity || m.margin < opts.min_margin {
            continue;
        }
        let best_i = m.index;
        if opts.mutual {
            // The match's own ray, over the same stretch of depth, seen from this frame: its
            // best match there must be the keypoint the search started from.
            let back_ray = v.ray(v.pixels[best_i]);
            let (Some((ba, _)), Some((bb, _))) = (
                me.project(&(v.centre() + back_ray * pa.z)),
                me.project(&(v.centre() + back_ray * pb.z)),
            ) else {
                continue;
            };
            let back = best_on_segment(me, ba, bb, radius, v.descriptor(best_i));
            if back.is_none_or(|b| b.index != p.index) {
                continue;
            }
        }
        let q = v.pixels[best_i];
        obs.push(Observation {
            view: j,
            pixel: [q[0] as f64, q[1] as f64],
        });
    }
    if obs.is_empty() || obs.len() < opts.min_observations {
        return None;
    }
    let residual_before = mean_residual(views, &obs, &c, &ray, z0);
    let gate = opts.gate_sigmas * pixel_sigma;
    let mut z = solve_depth(views, &obs, &c, &ray, z0, sigma_z, pixel_sigma);
    // Observations the solution does not explain are wrong matches: drop them, solve again.
    let before = obs.len();
    obs.retain(|o| residual(views, o, &c, &ray, z).is_some_and(|r| r <= gate));
    if obs.is_empty() || obs.len() < opts.min_observations {
        return None;
    }
    if obs.len() < before {
        z = solve_depth(views, &obs, &c, &ray, z0, sigma_z, pixel_sigma);
    }
    if !(z.is_finite() && z > z_lo && z < z_hi) {
        return None;
    }
    let residual_after = mean_residual(views, &obs, &c, &ray, z);
    p.depth = z as f32;
    p.world = Point3::from(c + ray * z);
    p.confirmations = obs.len().min(u16::MAX as usize) as u16;
    Some(PointStat {
        observations: obs.len(),
        change_m: z - z0,
        relative_change: (z - z0) / z0,
        residual_before,
        residual_after,
    })
}

/// The best descriptor match to `desc` among `view`'s keypoints within `radius` of the
/// segment `a`-`b`.
struct SegmentMatch {
    index: usize,
    similarity: f32,
    /// Over the second best in the window (the similarity itself when alone).
    margin: f32,
}

fn best_on_segment(
    view: &View,
    a: [f64; 2],
    b: [f64; 2],
    radius: f64,
    desc: &[i8],
) -> Option<SegmentMatch> {
    let lo = [a[0].min(b[0]) - radius, a[1].min(b[1]) - radius];
    let hi = [a[0].max(b[0]) + radius, a[1].max(b[1]) + radius];
    let (mut best, mut second, mut best_i) = (f32::MIN, 0.0f32, usize::MAX);
    view.grid.for_each_in_box(lo, hi, |k| {
        let q = view.pixels[k];
        if segment_distance([q[0] as f64, q[1] as f64], a, b) > radius {
            return;
        }
        let s = dot(desc, view.descriptor(k));
        if s > best {
            second = second.max(best);
            best = s;
            best_i = k;
        } else if s > second {
            second = s;
        }
    });
    (best_i != usize::MAX).then_some(SegmentMatch {
        index: best_i,
        similarity: best,
        margin: best - second,
    })
}

/// Distance from `q` to the segment `a`-`b`.
fn segment_distance(q: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((q[0] - a[0]) * dx + (q[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (px, py) = (a[0] + t * dx - q[0], a[1] + t * dy - q[1]);
    (px * px + py * py).sqrt()
}

/// The reprojection error (pixels) of `o` with the point at depth `z`.
fn residual(
    views: &[View],
    o: &Observation,
    c: &Vector3<f64>,
    ray: &Vector3<f64>,
    z: f64,
) -> Option<f64> {
    let (px, _) = views[o.view].project(&(c + ray * z))?;
    Some(((px[0] - o.pixel[0]).powi(2) + (px[1] - o.pixel[1]).powi(2)).sqrt())
}

fn mean_residual(
    views: &[View],
    obs: &[Observation],
    c: &Vector3<f64>,
    ray: &Vector3<f64>,
    z: f64,
) -> f64 {
    obs.iter()
        .map(|o| residual(views, o, c, ray, z).unwrap_or(f64::INFINITY))
        .sum::<f64>()
        / obs.len() as f64
}

/// Gauss-Newton on the depth `z` along `ray` from `c`: the observations' squared reprojection
/// errors over `pixel_sigma`^2 (Huber-weighted at 1.5 sigma) plus `((z - z0) / sigma_z)^2`,
/// from the prior's depth.
fn solve_depth(
    views: &[View],
    obs: &[Observation],
    c: &Vector3<f64>,
    ray: &Vector3<f64>,
    z0: f64,
    sigma_z: f64,
    pixel_sigma: f64,
) -> f64 {
    let huber = 1.5 * pixel_sigma;
    let mut z = z0;
    for _ in 0..8 {
        let (mut h, mut g) = (1.0 / (sigma_z * sigma_z), (z - z0) / (sigma_z * sigma_z));
        for o in obs {
            let v = &views[o.view];
            let Some((px, pc)) = v.project(&(c + ray * z)) else {
                continue;
            };
            // d(camera point)/dz, then the pinhole's Jacobian.
            let d = v.pose.rotation.inverse() * ray;
            let jx = v.k.fx * (d.x * pc.z - pc.x * d.z) / (pc.z * pc.z);
            let jy = v.k.fy * (d.y * pc.z - pc.y * d.z) / (pc.z * pc.z);
            let (rx, ry) = (px[0] - o.pixel[0], px[1] - o.pixel[1]);
            let r = (rx * rx + ry * ry).sqrt();
            let w = if r <= huber { 1.0 } else { huber / r };
            let s2 = pixel_sigma * pixel_sigma;
            h += w * (jx * jx + jy * jy) / s2;
            g += w * (jx * rx + jy * ry) / s2;
        }
        let step = g / h;
        z -= step;
        if step.abs() < 1e-6 * z0 {
            break;
        }
    }
    z
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
        }
    }

    /// Cameras on a line along x, all looking along +z at a wall of points at z = 2.
    fn scene(n_views: usize, noise_px: f64) -> (Vec<View>, Vec<Vector3<f64>>) {
        let points: Vec<Vector3<f64>> = (0..300)
            .map(|i| {
                let (u, v) = ((i % 20) as f64, (i / 20) as f64);
                Vector3::new(
                    -0.8 + 0.08 * u,
                    -0.6 + 0.08 * v,
                    2.0 + 0.1 * (u * 0.7).sin(),
                )
            })
            .collect();
        let views = (0..n_views)
            .map(|vi| {
                let pose = Pose::from_parts(
                    Translation3::new(0.15 * vi as f64, 0.02 * vi as f64, 0.0),
                    UnitQuaternion::from_euler_angles(0.0, 0.01 * vi as f64, 0.0),
                );
                let mut pixels = Vec::new();
                let mut desc = Vec::new();
                for (pi, w) in points.iter().enumerate() {
                    let pc = pose.rotation.inverse() * (w - pose.translation.vector);
                    let mut u = 500.0 * pc.x / pc.z + 320.0;
                    let mut v = 500.0 * pc.y / pc.z + 240.0;
                    // Deterministic pseudo-noise per (view, point).
                    let h = ((pi * 7919 + vi * 104_729) % 1000) as f64 / 1000.0 - 0.5;
                    let h2 = ((pi * 6271 + vi * 15_485_863) % 1000) as f64 / 1000.0 - 0.5;
                    u += 2.0 * noise_px * h;
                    v += 2.0 * noise_px * h2;
                    pixels.push([u as f32, v as f32]);
                    // A descriptor that names the point: one-hot over 64 dims, spread.
                    let mut d = vec![0.0f32; 64];
                    d[pi % 64] = 0.8;
                    d[(pi / 64 + 7 * pi) % 64] += 0.6;
                    let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
                    desc.extend(d.iter().map(|x| x / n));
                }
                View::new(pose, k(), pixels, &desc, 64)
            })
            .collect();
        (views, points)
    }

    fn lifted_with_depth_error(
        views: &[View],
        points: &[Vector3<f64>],
        rel: f64,
    ) -> Vec<Vec<LiftedKeypoint>> {
        views
            .iter()
            .map(|v| {
                points
                    .iter()
                    .enumerate()
                    .map(|(i, w)| {
                        let pc = v.pose.rotation.inverse() * (w - v.pose.translation.vector);
                        let z = pc.z * (1.0 + rel);
                        let ray = v.ray(v.pixels[i]);
                        LiftedKeypoint {
                            index: i,
                            depth: z as f32,
                            world: Point3::from(v.pose.translation.vector + ray * z),
                            confirmations: 0,
                        }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn a_biased_depth_moves_onto_the_views_agreement() {
        let (views, points) = scene(6, 0.0);
        // The sensor puts every point 3 % too far; the images agree exactly.
        let mut lifted = lifted_with_depth_error(&views, &points, 0.03);
        let report = refine_depths(
            &views,
            &mut lifted,
            &TriangulationOptions {
                prior_relative_sigma: 0.02,
                ..Default::default()
            },
        );
        assert!(
            report.refined as f64 > 0.8 * report.points as f64,
            "{report:?}"
        );
        let errors: Vec<f64> = lifted[0]
            .iter()
            .map(|l| (l.world.coords - points[l.index]).norm())
            .collect();
        let mut sorted = errors.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        // 3 % of 2 m is 6 cm; exact observations over 0.15-0.75 m baselines pull it to a few mm
        // (the prior keeps a little of the bias).
        assert!(median < 0.006, "median error {median} m");
        assert!(report.median_residual_after_px < report.median_residual_before_px);
    }

    #[test]
    fn noisy_observations_do_not_undo_an_exact_depth() {
        let (views, points) = scene(6, 1.0);
        let mut lifted = lifted_with_depth_error(&views, &points, 0.0);
        refine_depths(&views, &mut lifted, &TriangulationOptions::default());
        let mut errors: Vec<f64> = lifted[2]
            .iter()
            .map(|l| {
                let pc = views[2].pose.rotation.inverse()
                    * (points[l.index] - views[2].pose.translation.vector);
                (l.depth as f64 - pc.z).abs() / pc.z
            })
            .collect();
        errors.sort_by(f64::total_cmp);
        // With 1 px noise the depth moves by a fraction of the prior's 2 %.
        assert!(
            errors[errors.len() / 2] < 0.006,
            "median {}",
            errors[errors.len() / 2]
        );
    }

    #[test]
    fn a_point_nobody_else_sees_keeps_its_depth() {
        let (views, points) = scene(1, 0.0);
        let mut lifted = lifted_with_depth_error(&views, &points, 0.03);
        let before = lifted.clone();
        let report = refine_depths(&views, &mut lifted, &TriangulationOptions::default());
        assert_eq!(report.refined, 0);
        assert_eq!(lifted, before);
    }

    #[test]
    fn the_segment_distance_is_to_the_nearest_point_of_the_segment() {
        assert_eq!(segment_distance([0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]), 1.0);
        assert_eq!(segment_distance([3.0, 0.0], [-1.0, 0.0], [1.0, 0.0]), 2.0);
        assert_eq!(segment_distance([0.0, 2.0], [0.0, 0.0], [0.0, 0.0]), 2.0);
    }
}
