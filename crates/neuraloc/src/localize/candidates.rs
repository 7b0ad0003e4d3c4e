//! Candidate 3D points for one reference keyframe: the map's surface points inside its frustum
//! and visible from it, with their descriptors and context features, cached in memory per
//! keyframe so that the second query near the same place pays nothing.
//!
//! Neural map: the points are the keyframe's own (lifted from its depth with its pose at
//! mapping, see `mapping::surface`, and refined there by the other frames' observations, see
//! `mapping::triangulate`), projected into the reference camera and thinned to the
//! nearest point per image cell (a z-buffer, which is also a cheap first occlusion test and caps the graph's
//! width); the field then renders depth, descriptor and context along the ray from the
//! reference camera centre through each point, and a point is kept only when the rendered depth
//! agrees with its distance (not occluded). The descriptor and context are the rendered ones,
//! as the paper's Eq. 7 renders them, so they are what the reference camera would see there.
//!
//! Explicit map: the points observed in the keyframe, with their stored descriptors (visible by
//! construction; the baseline stores no context).

use super::lru::{LruCache, Weighed};
use crate::geometry::{Intrinsics, Pose};
use nalgebra::{Point2, Point3};
use std::sync::Arc;

/// Candidate points of one or more keyframes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Candidates {
    /// Index of each point in the map's point list (to merge keyframes without duplicates).
    pub ids: Vec<u32>,
    /// World positions, metres.
    pub points: Vec<Point3<f64>>,
    /// [len, desc_dim], L2-normalised.
    pub desc: Vec<f32>,
    pub desc_dim: usize,
    /// [len, ctx_dim], L2-normalised; empty with ctx_dim 0 when the map has no context.
    pub ctx: Vec<f32>,
    pub ctx_dim: usize,
}

impl Candidates {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Memory the candidates hold on the heap (what the cache budget counts).
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        self.ids.len() * size_of::<u32>()
            + self.points.len() * size_of::<Point3<f64>>()
            + (self.desc.len() + self.ctx.len()) * size_of::<f32>()
    }

    /// What `heap_bytes` counts for `n` candidates of these feature dimensions.
    pub fn bytes_for(n: usize, desc_dim: usize, ctx_dim: usize) -> usize {
        use std::mem::size_of;
        n * (size_of::<u32>() + size_of::<Point3<f64>>() + (desc_dim + ctx_dim) * size_of::<f32>())
    }

    /// The union of several keyframes' candidates, each map point once (first occurrence),
    /// written into `out`, whose arrays' storage is reused.
    pub fn merge_into(sets: &[Arc<Candidates>], out: &mut Candidates) {
        let (dd, dc) = sets.first().map_or((0, 0), |f| (f.desc_dim, f.ctx_dim));
        out.desc_dim = dd;
        out.ctx_dim = dc;
        out.ids.clear();
        out.points.clear();
        out.desc.clear();
        out.ctx.clear();
        // Room for every point at once: grown step by step, the multi-megabyte arrays were
        // copied and page-faulted in again at every doubling.
        let n: usize = sets.iter().map(|s| s.len()).sum();
        out.ids.reserve(n);
        out.points.reserve(n);
        out.desc.reserve(n * dd);
        out.ctx.reserve(n * dc);
        let mut seen = std::collections::HashSet::with_capacity(n);
        for s in sets {
            for i in 0..s.len() {
                if seen.insert(s.ids[i]) {
                    out.ids.push(s.ids[i]);
                    out.points.push(s.points[i]);
                    out.desc.extend_from_slice(&s.desc[i * dd..(i + 1) * dd]);
                    if dc > 0 {
                        out.ctx.extend_from_slice(&s.ctx[i * dc..(i + 1) * dc]);
                    }
                }
            }
        }
    }
}

thread_local! {
    /// The storage of this thread's last merged candidates, for its next merge: a query's
    /// merged arrays are megabytes, which the localizing commands' allocator would otherwise
    /// map and fault in anew for every attempt (4 of a query's 5 ms of candidates, measured).
    static SPARE_MERGED: std::cell::RefCell<Candidates> =
        std::cell::RefCell::new(Candidates::default());
}

/// Drops the calling thread's kept merge storage (see `SPARE_MERGED`).
pub(super) fn release_spare_merged() {
    SPARE_MERGED.with(std::cell::RefCell::take);
}

/// Bytes the calling thread's kept merge storage holds.
#[cfg(test)]
pub(super) fn spare_merged_bytes() -> usize {
    SPARE_MERGED.with(|s| {
        let c = s.borrow();
        c.ids.capacity() * size_of::<u32>()
            + c.points.capacity() * size_of::<Point3<f64>>()
            + (c.desc.capacity() + c.ctx.capacity()) * size_of::<f32>()
    })
}

/// The candidates one localization attempt matches against: one keyframe's, shared with the
/// cache, or several keyframes' merged into storage that goes back to the thread when the
/// attempt is done.
pub enum AttemptCandidates {
    Shared(Arc<Candidates>),
    Merged(Candidates),
}

impl AttemptCandidates {
    /// The candidates of `sets` (the retrieved keyframes', best first).
    pub fn of(sets: &[Arc<Candidates>]) -> Self {
        match sets {
            [one] => Self::Shared(one.clone()),
            _ => {
                let mut merged = SPARE_MERGED.with(|s| std::mem::take(&mut *s.borrow_mut()));
                Candidates::merge_into(sets, &mut merged);
                Self::Merged(merged)
            }
        }
    }
}

impl std::ops::Deref for AttemptCandidates {
    type Target = Candidates;

    fn deref(&self) -> &Candidates {
        match self {
            Self::Shared(c) => c,
            Self::Merged(c) => c,
        }
    }
}

impl Drop for AttemptCandidates {
    fn drop(&mut self) {
        if let Self::Merged(c) = self {
            let storage = std::mem::take(c);
            SPARE_MERGED.with(|s| *s.borrow_mut() = storage);
        }
    }
}

/// What a field renders along a batch of rays from one camera centre.
#[derive(Debug, Clone, Default)]
pub struct RenderedRays {
    /// Distance along each (unit) ray to the rendered surface; NaN where the ray sees none.
    pub depth: Vec<f32>,
    /// [rays, descriptor_dim], rendered descriptors (normalised here afterwards).
    pub desc: Vec<f32>,
    /// [rays, context_dim], rendered context features.
    pub ctx: Vec<f32>,
}

/// The part of the neural field that localization needs: render depth, descriptor and context
/// along rays. Implemented by the field's model; the trait keeps candidate selection testable
/// and independent of the field's internals.
pub trait RayRenderer: Send + Sync {
    fn descriptor_dim(&self) -> usize;
    fn context_dim(&self) -> usize;
    /// Renders unit rays `dirs` from `origin`, sampling distances in `near..far` (metres);
    /// `distances` are those of the points the rays aim at.
    fn render_rays(
        &self,
        origin: [f32; 3],
        dirs: &[[f32; 3]],
        distances: &[f32],
        near: f32,
        far: f32,
    ) -> Result<RenderedRays, String>;

    /// Descriptors (`rays x descriptor_dim`, not normalised) rendered along unit rays `dirs`
    /// from `origin` around the distances where the surface is expected; `Ok(None)` when this
    /// renderer cannot render at given distances. Pose verification uses them (see `verify`).
    fn descriptors_at(
        &self,
        _origin: [f32; 3],
        _dirs: &[[f32; 3]],
        _distances: &[f32],
    ) -> Result<Option<Vec<f32>>, String> {
        Ok(None)
    }
}

/// Settings of candidate selection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CandidateSettings {
    /// Upper bound on candidates per keyframe; sets the z-buffer cell size from the image
    /// resolution (about `max_candidates` cells cover the image).
    pub max_candidates: usize,
    /// A point is visible when `|rendered depth - distance| <= visibility_rel_tol * distance`.
    pub visibility_rel_tol: f64,
    /// Memory budget of the per-keyframe candidate cache (see [`CandidateCache`]).
    pub cache_bytes: usize,
    /// Memory budget of the submaps a map read from its file holds at once (see
    /// `maps::NeuralLocalizationMap::from_file`).
    pub submap_cache_bytes: usize,
    /// Place each visible point where the field renders the surface along the keyframe's ray
    /// to it, instead of where the keyframe's own depth put it.
    pub field_depth: bool,
}

impl Default for CandidateSettings {
    fn default() -> Self {
        Self {
            max_candidates: 4096,
            visibility_rel_tol: 0.05,
            cache_bytes: DEFAULT_CACHE_BYTES,
            submap_cache_bytes: DEFAULT_SUBMAP_CACHE_BYTES,
            field_depth: false,
        }
    }
}

/// The points inside the reference frustum, nearest per z-buffer cell: (point index, distance
/// from the camera centre). Cells are square, sized so that about `max_candidates` tile the
/// image.
pub fn frustum_points(
    points: &[Point3<f64>],
    t_world_cam: &Pose,
    k: &Intrinsics,
    max_candidates: usize,
) -> Vec<(u32, f64)> {
    let area = k.width as f64 * k.height as f64;
    let cell = (area / max_candidates.max(1) as f64).sqrt().max(1.0);
    let cols = (k.width as f64 / cell).ceil() as usize;
    let rows = (k.height as f64 / cell).ceil() as usize;
    let t_cam_world = t_world_cam.inverse();
    let mut best: Vec<(u32, f64)> = vec![(u32::MAX, f64::INFINITY); cols * rows];
    for (i, p) in points.iter().enumerate() {
        let pc = t_cam_world * p;
        let Some(px) = k.project(&pc) else { continue };
        if !k.contains(&px) {
            continue;
        }
        let cx = (((px.x + 0.5) / cell) as usize).min(cols - 1);
        let cy = (((px.y + 0.5) / cell) as usize).min(rows - 1);
        let slot = &mut best[cy * cols + cx];
        let d = pc.coords.norm();
        if d < slot.1 {
            *slot = (i as u32, d);
        }
    }
    best.retain(|(i, _)| *i != u32::MAX);
    best.sort_unstable_by_key(|(i, _)| *i);
    best
}

fn normalise_rows(v: &mut [f32], dim: usize) {
    if dim == 0 {
        return;
    }
    for r in v.chunks_mut(dim) {
        let n = r.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 1e-12 {
            r.iter_mut().for_each(|x| *x /= n);
        }
    }
}

/// How far along the rays to points at most `max_distance` away the surface is searched:
/// far enough for a surface a point is still on (`visibility_rel_tol`) to be found behind it.
pub fn surface_search_far(max_distance: f64, visibility_rel_tol: f64) -> f32 {
    (max_distance * (1.0 + 2.0 * visibility_rel_tol)) as f32 + 0.05
}

/// Whether a point `distance` from the camera is on the surface the field renders at
/// `rendered` along the same ray (NaN: no surface).
pub fn on_surface(rendered: f64, distance: f64, visibility_rel_tol: f64) -> bool {
    rendered.is_finite() && (rendered - distance).abs() <= visibility_rel_tol * distance
}

/// Candidates of one keyframe of a neural map (see the module doc).
pub fn neural_candidates(
    surface: &[Point3<f64>],
    t_world_cam: &Pose,
    k: &Intrinsics,
    renderer: &dyn RayRenderer,
    settings: &CandidateSettings,
) -> Result<Candidates, String> {
    let sel = frustum_points(surface, t_world_cam, k, settings.max_candidates);
    let (dd, dc) = (renderer.descriptor_dim(), renderer.context_dim());
    let mut out = Candidates {
        desc_dim: dd,
        ctx_dim: dc,
        ..Default::default()
    };
    if sel.is_empty() {
        return Ok(out);
    }
    let c = t_world_cam.translation.vector;
    let dirs: Vec<[f32; 3]> = sel
        .iter()
        .map(|&(i, d)| {
            let v = (surface[i as usize].coords - c) / d;
            [v.x as f32, v.y as f32, v.z as f32]
        })
        .collect();
    let dmax = sel.iter().map(|s| s.1).fold(0.0, f64::max);
    let far = surface_search_far(dmax, settings.visibility_rel_tol);
    let origin = [c.x as f32, c.y as f32, c.z as f32];
    let distances: Vec<f32> = sel.iter().map(|s| s.1 as f32).collect();
    let r = renderer.render_rays(origin, &dirs, &distances, 0.0, far)?;
    let n = sel.len();
    if r.depth.len() != n || r.desc.len() != n * dd || r.ctx.len() != n * dc {
        return Err(format!(
            "the renderer returned {} depths, {} descriptor and {} context values for {n} rays",
            r.depth.len(),
            r.desc.len(),
            r.ctx.len()
        ));
    }
    for (ray, &(i, d)) in sel.iter().enumerate() {
        let z = r.depth[ray] as f64;
        let visible = on_surface(z, d, settings.visibility_rel_tol);
        let desc = &r.desc[ray * dd..(ray + 1) * dd];
        let ctx = &r.ctx[ray * dc..(ray + 1) * dc];
        if !visible || desc.iter().chain(ctx).any(|v| !v.is_finite()) {
            continue;
        }
        out.ids.push(i);
        out.points.push(if settings.field_depth {
            let dir = (surface[i as usize].coords - c) / d;
            Point3::from(c + dir * z)
        } else {
            surface[i as usize]
        });
        out.desc.extend_from_slice(desc);
        out.ctx.extend_from_slice(ctx);
    }
    normalise_rows(&mut out.desc, dd);
    normalise_rows(&mut out.ctx, dc);
    Ok(out)
}

/// Candidates of one keyframe of an explicit map: the points it observed that project into it.
pub fn explicit_candidates(
    points: &[Point3<f32>],
    descriptors: &[f32],
    desc_dim: usize,
    point_keyframe: &[u32],
    keyframe: usize,
    t_world_cam: &Pose,
    k: &Intrinsics,
) -> Candidates {
    let t_cam_world = t_world_cam.inverse();
    let mut out = Candidates {
        desc_dim,
        ..Default::default()
    };
    for (i, p) in points.iter().enumerate() {
        if point_keyframe[i] as usize != keyframe {
            continue;
        }
        let pw = Point3::new(p.x as f64, p.y as f64, p.z as f64);
        let visible = k
            .project(&(t_cam_world * pw))
            .is_some_and(|px: Point2<f64>| k.contains(&px));
        if visible {
            out.ids.push(i as u32);
            out.points.push(pw);
            out.desc
                .extend_from_slice(&descriptors[i * desc_dim..(i + 1) * desc_dim]);
        }
    }
    out
}

/// Default memory budget of a [`CandidateCache`]: room for a few hundred keyframes of a
/// room-sized map (a keyframe's candidates take about 1.3 kB per point, a few MB in all).
pub const DEFAULT_CACHE_BYTES: usize = 512 << 20;

/// Default memory budget of the resident submaps (`localize.submap_cache_mib`).
pub const DEFAULT_SUBMAP_CACHE_BYTES: usize = 1 << 30;

/// Per-keyframe cache of candidates, filled on first use, within a memory budget (see
/// [`LruCache`]): without the bound a long-running service on a large map would end up
/// holding every keyframe's rendered descriptors and context.
pub type CandidateCache = LruCache<Candidates>;

impl Weighed for Candidates {
    fn heap_bytes(&self) -> usize {
        Candidates::heap_bytes(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    /// Renders an exact scene made of a plane z = `wall` (world) and a small box-shaped
    /// occluder, with descriptors that encode the position at the given distance along the ray:
    /// enough to test visibility and that each ray is rendered at its own point.
    struct Scene {
        wall: f64,
        occluder: (f64, [f64; 2], f64), // (z, centre xy, half size)
    }

    impl RayRenderer for Scene {
        fn descriptor_dim(&self) -> usize {
            3
        }
        fn context_dim(&self) -> usize {
            2
        }
        fn render_rays(
            &self,
            o: [f32; 3],
            dirs: &[[f32; 3]],
            distances: &[f32],
            _near: f32,
            far: f32,
        ) -> Result<RenderedRays, String> {
            assert_eq!(distances.len(), dirs.len());
            let mut r = RenderedRays::default();
            for (d, &at) in dirs.iter().zip(distances) {
                let hit = |z: f64| (z - o[2] as f64) / d[2] as f64;
                let t_wall = hit(self.wall);
                let t_occ = hit(self.occluder.0);
                let (ox, oy) = (
                    o[0] as f64 + t_occ * d[0] as f64,
                    o[1] as f64 + t_occ * d[1] as f64,
                );
                let (c, h) = (self.occluder.1, self.occluder.2);
                let in_occ = t_occ > 0.0 && (ox - c[0]).abs() < h && (oy - c[1]).abs() < h;
                let t = if in_occ { t_occ } else { t_wall };
                r.depth
                    .push(if t < far as f64 { t as f32 } else { f32::NAN });
                // Features where the point is (as the field renders them), depth where the
                // ray meets the first surface.
                let at = at as f64;
                let p = [
                    o[0] as f64 + at * d[0] as f64,
                    o[1] as f64 + at * d[1] as f64,
                ];
                r.desc.extend_from_slice(&[p[0] as f32, p[1] as f32, 1.0]);
                r.ctx
                    .extend_from_slice(&[1.0, if in_occ { 1.0 } else { 0.0 }]);
            }
            Ok(r)
        }
    }

    fn camera() -> (Pose, Intrinsics) {
        (
            Isometry3::translation(0.0, 0.0, 0.0),
            Intrinsics::new(100.0, 100.0, 32.0, 24.0, 64, 48).unwrap(),
        )
    }

    fn wall_points() -> Vec<Point3<f64>> {
        let mut pts = Vec::new();
        for i in -30..=30 {
            for j in -30..=30 {
                pts.push(Point3::new(i as f64 * 0.03, j as f64 * 0.03, 2.0));
            }
        }
        pts.push(Point3::new(0.0, 0.0, -1.0)); // behind the camera
        pts
    }

    #[test]
    fn frustum_selection_keeps_the_nearest_point_per_cell_inside_the_image() {
        let (pose, k) = camera();
        let mut pts = wall_points();
        // A point in front of a wall point on the same ray wins its cell.
        pts.push(Point3::new(0.0, 0.0, 1.0));
        let sel = frustum_points(&pts, &pose, &k, 48);
        assert!(sel.len() <= 48 && sel.len() > 30, "{}", sel.len());
        let near = (pts.len() - 1) as u32;
        assert!(sel
            .iter()
            .any(|&(i, d)| i == near && (d - 1.0).abs() < 1e-12));
        for &(i, _) in &sel {
            let px = k.project(&(pose.inverse() * pts[i as usize])).unwrap();
            assert!(k.contains(&px));
        }
    }

    #[test]
    fn with_field_depth_a_point_moves_along_its_ray_to_the_rendered_surface() {
        let (pose, k) = camera();
        // The keyframe's depth put the points at z = 2; the field's surface is at z = 2.04.
        let scene = Scene {
            wall: 2.04,
            occluder: (1.0, [9.0, 9.0], 0.1),
        };
        let pts = wall_points();
        let sensor =
            neural_candidates(&pts, &pose, &k, &scene, &CandidateSettings::default()).unwrap();
        let field = CandidateSettings {
            field_depth: true,
            ..CandidateSettings::default()
        };
        let moved = neural_candidates(&pts, &pose, &k, &scene, &field).unwrap();
        assert_eq!(sensor.ids, moved.ids);
        assert_eq!(
            sensor.desc, moved.desc,
            "features are rendered at the stored point"
        );
        for ((a, b), id) in sensor.points.iter().zip(&moved.points).zip(&moved.ids) {
            assert_eq!(a, &pts[*id as usize]);
            assert!((b.z - 2.04).abs() < 1e-5, "{b:?}");
            // Same ray from the camera centre (the origin).
            assert!((a.coords.normalize() - b.coords.normalize()).norm() < 1e-6);
        }
    }

    #[test]
    fn occluded_points_are_dropped_and_features_are_rendered_along_the_ray() {
        let (pose, k) = camera();
        let scene = Scene {
            wall: 2.0,
            occluder: (1.0, [0.0, 0.0], 0.1),
        };
        let pts = wall_points();
        let c = neural_candidates(&pts, &pose, &k, &scene, &CandidateSettings::default()).unwrap();
        assert!(!c.is_empty());
        for (n, p) in c.points.iter().enumerate() {
            // Behind the occluder (which hides |x|, |y| < 0.2 on the wall): never a candidate.
            assert!(
                !(p.x.abs() < 0.19 && p.y.abs() < 0.19),
                "occluded point {p:?} kept"
            );
            // The rendered descriptor encodes the point the ray was rendered at: its own.
            let d = &c.desc[n * 3..n * 3 + 3];
            let norm = (p.x * p.x + p.y * p.y + 1.0).sqrt();
            assert!((d[0] as f64 - p.x / norm).abs() < 1e-4, "{d:?} vs {p:?}");
            assert!((d[2] as f64 - 1.0 / norm).abs() < 1e-4);
        }
        let fully_visible = neural_candidates(
            &pts,
            &pose,
            &k,
            &Scene {
                wall: 2.0,
                occluder: (1.0, [9.0, 9.0], 0.1),
            },
            &CandidateSettings::default(),
        )
        .unwrap();
        assert!(fully_visible.len() > c.len());
    }

    #[test]
    fn a_renderer_returning_the_wrong_sizes_is_an_error() {
        struct Broken;
        impl RayRenderer for Broken {
            fn descriptor_dim(&self) -> usize {
                4
            }
            fn context_dim(&self) -> usize {
                0
            }
            fn render_rays(
                &self,
                _: [f32; 3],
                _: &[[f32; 3]],
                _: &[f32],
                _: f32,
                _: f32,
            ) -> Result<RenderedRays, String> {
                Ok(RenderedRays::default())
            }
        }
        let (pose, k) = camera();
        let e = neural_candidates(
            &wall_points(),
            &pose,
            &k,
            &Broken,
            &CandidateSettings::default(),
        )
        .unwrap_err();
        assert!(e.contains("rays"), "{e}");
    }

    #[test]
    fn explicit_candidates_cache_and_merge() {
        let (pose, k) = camera();
        let pts = vec![
            Point3::new(0.0f32, 0.0, 2.0),
            Point3::new(0.1, 0.0, 2.0),
            Point3::new(5.0, 0.0, 1.0), // outside the image
            Point3::new(0.0, 0.1, 2.0),
        ];
        let desc: Vec<f32> = (0..8).map(|i| i as f32).collect();
        let kf = [0u32, 1, 0, 0];
        let c0 = explicit_candidates(&pts, &desc, 2, &kf, 0, &pose, &k);
        assert_eq!(c0.ids, vec![0, 3]);
        assert_eq!(c0.desc, vec![0.0, 1.0, 6.0, 7.0]);
        let c1 = explicit_candidates(&pts, &desc, 2, &kf, 1, &pose, &k);
        let sets = [Arc::new(c0.clone()), Arc::new(c1), Arc::new(c0.clone())];
        let mut m = Candidates::default();
        Candidates::merge_into(&sets, &mut m);
        assert_eq!(m.ids, vec![0, 3, 1]);
        assert_eq!(m.desc.len(), 6);
        // An attempt's merged candidates are the same when their storage is this thread's
        // spare, left by another merge; one keyframe's are the cache's own.
        let other = [sets[1].clone(), sets[0].clone()];
        for _ in 0..2 {
            assert_eq!(AttemptCandidates::of(&other).ids, vec![1, 0, 3]);
            assert_eq!(*AttemptCandidates::of(&sets), m);
        }
        assert!(
            matches!(AttemptCandidates::of(&sets[..1]), AttemptCandidates::Shared(ref c) if Arc::ptr_eq(c, &sets[0]))
        );
        let cache = CandidateCache::with_budget(DEFAULT_CACHE_BYTES);
        let mut calls = 0;
        for _ in 0..3 {
            cache
                .get_or_compute(7, || {
                    calls += 1;
                    Ok(c0.clone())
                })
                .unwrap();
        }
        assert_eq!((calls, cache.len()), (1, 1));
        assert!(cache.get_or_compute(8, || Err("boom".into())).is_err());
        assert_eq!(cache.len(), 1);
    }

    /// Candidates of `n` points with 2-d descriptors and no context.
    fn sized(n: usize) -> Candidates {
        Candidates {
            ids: (0..n as u32).collect(),
            points: vec![Point3::origin(); n],
            desc: vec![0.0; 2 * n],
            desc_dim: 2,
            ..Default::default()
        }
    }

    #[test]
    fn the_cache_keeps_to_its_budget_by_dropping_the_least_recently_used() {
        let one = sized(10).heap_bytes();
        assert_eq!(one, 10 * (4 + 24 + 8));
        let cache = CandidateCache::with_budget(2 * one);
        let computed = std::cell::Cell::new(0);
        let get = |k: usize| {
            cache
                .get_or_compute(k, || {
                    computed.set(computed.get() + 1);
                    Ok(sized(10))
                })
                .unwrap()
        };
        get(0);
        get(1);
        get(0); // 1 is now the least recently used
        get(2);
        assert_eq!(
            (cache.len(), cache.bytes(), computed.get()),
            (2, 2 * one, 3)
        );
        get(0); // still held
        assert_eq!(computed.get(), 3);
        get(1); // dropped, rendered again; drops 2
        assert_eq!(computed.get(), 4);
        get(2);
        assert_eq!((computed.get(), cache.len()), (5, 2));

        // A budget below one keyframe keeps the newest only.
        let tiny = CandidateCache::with_budget(one / 2);
        for k in 0..3 {
            let c = tiny.get_or_compute(k, || Ok(sized(10))).unwrap();
            assert_eq!(c.len(), 10);
        }
        assert_eq!((tiny.len(), tiny.bytes()), (1, one));
    }
}
