//! Pipeline tests on an exact synthetic room: a box whose walls carry a descriptor field
//! (high-frequency random Fourier features of the position) and a context field (low
//! frequency), keyframes around the centre, and queries whose keypoints are projections of wall
//! points with pixel and descriptor noise plus outliers. The neural map's renderer ray-casts the
//! box exactly, so these tests check the localization logic, not a trained field.

use super::candidates::{CandidateSettings, RayRenderer, RenderedRays};
use super::config::{LocalizeConfig, Variant};
use super::maps::{preload_candidates, ExplicitLocalizationMap, NeuralLocalizationMap};
use super::pipeline::{
    localize_carried, localize_features, localize_image, retrieve, Localization, LocalizationMap,
    LocalizeError, QueryFeatures, QueryFeaturizer,
};
use crate::geometry::metrics::pose_error;
use crate::geometry::{Intrinsics, Pose, RadialDistortion};
use crate::map::ExplicitMap;
use crate::map::{ExtractorInfo, FeatureInfo, Keyframe, MapHeader, MapKind, SceneBounds};
use nalgebra::{Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const HALF: [f64; 3] = [2.0, 1.2, 2.0];
const DG: usize = 32;
const DC: usize = 16;

/// Random Fourier features: a smooth vector field of the position with a chosen frequency.
struct Fourier {
    w: Vec<[f64; 3]>,
    b: Vec<f64>,
}

impl Fourier {
    fn new(rng: &mut ChaCha8Rng, dim: usize, freq: f64) -> Self {
        let w = (0..dim)
            .map(|_| std::array::from_fn(|_| rng.gen_range(-freq..freq)))
            .collect();
        let b = (0..dim)
            .map(|_| rng.gen_range(0.0..std::f64::consts::TAU))
            .collect();
        Self { w, b }
    }

    fn eval(&self, p: &Point3<f64>, out: &mut Vec<f32>) {
        let start = out.len();
        for (w, b) in self.w.iter().zip(&self.b) {
            out.push((w[0] * p.x + w[1] * p.y + w[2] * p.z + b).sin() as f32);
        }
        normalise(&mut out[start..]);
    }
}

fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

struct Room {
    desc: Fourier,
    ctx: Fourier,
}

impl Room {
    fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Self {
            desc: Fourier::new(&mut rng, DG, 40.0),
            ctx: Fourier::new(&mut rng, DC, 1.5),
        }
    }

    /// Distance from an inside point along a unit ray to the wall.
    fn hit(o: &Vector3<f64>, d: &Vector3<f64>) -> f64 {
        (0..3)
            .map(|a| {
                if d[a].abs() < 1e-12 {
                    f64::INFINITY
                } else {
                    ((HALF[a] * d[a].signum()) - o[a]) / d[a]
                }
            })
            .fold(f64::INFINITY, f64::min)
    }
}

impl RayRenderer for Room {
    fn descriptor_dim(&self) -> usize {
        DG
    }
    fn context_dim(&self) -> usize {
        DC
    }
    fn render_rays(
        &self,
        origin: [f32; 3],
        dirs: &[[f32; 3]],
        _distances: &[f32],
        _near: f32,
        far: f32,
    ) -> Result<RenderedRays, String> {
        let o = Vector3::new(origin[0] as f64, origin[1] as f64, origin[2] as f64);
        let mut r = RenderedRays::default();
        for d in dirs {
            let d = Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64).normalize();
            let t = Room::hit(&o, &d);
            let p = Point3::from(o + t * d);
            r.depth
                .push(if t <= far as f64 { t as f32 } else { f32::NAN });
            self.desc.eval(&p, &mut r.desc);
            self.ctx.eval(&p, &mut r.ctx);
        }
        Ok(r)
    }
    fn descriptors_at(
        &self,
        origin: [f32; 3],
        dirs: &[[f32; 3]],
        distances: &[f32],
    ) -> Result<Option<Vec<f32>>, String> {
        Ok(Some(descriptors_along(origin, dirs, distances, |_| self)))
    }
}

/// The descriptors at distance `distances[i]` along each ray `dirs[i]` from `origin`, each
/// from the room `room_at` names for that point.
fn descriptors_along<'r>(
    origin: [f32; 3],
    dirs: &[[f32; 3]],
    distances: &[f32],
    room_at: impl Fn(&Point3<f64>) -> &'r Room,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(dirs.len() * DG);
    for (d, &t) in dirs.iter().zip(distances) {
        let p = Point3::from(std::array::from_fn(|a| (origin[a] + t * d[a]) as f64));
        room_at(&p).desc.eval(&p, &mut out);
    }
    out
}

/// A look-alike of a room: the same walls, and the same points and descriptors where its
/// keyframes' candidates lie (so matching finds the same inliers as in the room itself), but
/// where `x > 0` its surface looks like another room's (other furniture, in the building's
/// terms) to anyone rendering it from elsewhere.
struct LookAlike {
    room: Room,
    other: Room,
    /// Whether it renders descriptors at given distances (pose verification can use it).
    renders_at_distances: bool,
}

impl RayRenderer for LookAlike {
    fn descriptor_dim(&self) -> usize {
        DG
    }
    fn context_dim(&self) -> usize {
        DC
    }
    fn render_rays(
        &self,
        origin: [f32; 3],
        dirs: &[[f32; 3]],
        distances: &[f32],
        near: f32,
        far: f32,
    ) -> Result<RenderedRays, String> {
        self.room.render_rays(origin, dirs, distances, near, far)
    }
    fn descriptors_at(
        &self,
        origin: [f32; 3],
        dirs: &[[f32; 3]],
        distances: &[f32],
    ) -> Result<Option<Vec<f32>>, String> {
        if !self.renders_at_distances {
            return Ok(None);
        }
        let room_at = |p: &Point3<f64>| if p.x > 0.0 { &self.other } else { &self.room };
        Ok(Some(descriptors_along(origin, dirs, distances, room_at)))
    }
}

fn intrinsics() -> Intrinsics {
    Intrinsics::new(120.0, 120.0, 79.5, 59.5, 160, 120).unwrap()
}

/// A camera at `centre` looking horizontally at angle `a` (world y points down).
fn camera(centre: Vector3<f64>, a: f64, tilt: f64) -> Pose {
    let z = Vector3::new(a.cos(), 0.0, a.sin());
    let y = Vector3::new(0.0, 1.0, 0.0);
    let x = y.cross(&z);
    let r =
        Rotation3::from_basis_unchecked(&[x, y, z]) * Rotation3::from_euler_angles(tilt, 0.0, 0.0);
    Pose::from_parts(
        Translation3::from(centre),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// A global descriptor of the viewing direction: keyframes that look the same way match.
fn global_of(pose: &Pose) -> Vec<f32> {
    let z = pose.rotation * Vector3::z();
    let a = z.z.atan2(z.x);
    let mut g: Vec<f32> = (1..=4)
        .flat_map(|k| [(k as f64 * a).cos() as f32, (k as f64 * a).sin() as f32])
        .collect();
    normalise(&mut g);
    g
}

fn keyframes(n: usize) -> Vec<Keyframe> {
    (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            let pose = camera(Vector3::new(0.3 * a.cos(), 0.0, 0.3 * a.sin()), a, 0.0);
            Keyframe {
                name: format!("kf{i}"),
                pose,
                intrinsics: intrinsics(),
                global: global_of(&pose),
                correction: None,
            }
        })
        .collect()
}

fn wall_points(rng: &mut ChaCha8Rng, n: usize) -> Vec<Point3<f64>> {
    (0..n)
        .map(|_| {
            let axis = rng.gen_range(0..3);
            let mut p: [f64; 3] = std::array::from_fn(|a| rng.gen_range(-HALF[a]..HALF[a]));
            p[axis] = if rng.gen::<bool>() {
                HALF[axis]
            } else {
                -HALF[axis]
            };
            Point3::from(p)
        })
        .collect()
}

fn features_info() -> FeatureInfo {
    FeatureInfo {
        local: ExtractorInfo {
            name: "synthetic".into(),
            dim: DG,
        },
        context: ExtractorInfo {
            name: "synthetic".into(),
            dim: DC,
        },
        global: ExtractorInfo {
            name: "synthetic".into(),
            dim: 8,
        },
    }
}

fn bounds() -> SceneBounds {
    SceneBounds::new([-HALF[0], -HALF[1], -HALF[2]], HALF).unwrap()
}

/// The scene's detectable points: mapping keeps them as surface points, queries detect them.
fn landmarks() -> Vec<Point3<f64>> {
    wall_points(&mut ChaCha8Rng::seed_from_u64(11), 40_000)
}

/// Landmarks visible in a camera (in front, inside the image; the room is convex, so nothing
/// occludes), in random order.
fn visible(pose: &Pose, rng: &mut ChaCha8Rng) -> Vec<(Point2<f64>, Point3<f64>)> {
    let k = intrinsics();
    let inv = pose.inverse();
    let mut v: Vec<_> = landmarks()
        .into_iter()
        .filter_map(|p| {
            let px = k.project(&(inv * p))?;
            k.contains(&px).then_some((px, p))
        })
        .collect();
    for i in (1..v.len()).rev() {
        v.swap(i, rng.gen_range(0..=i));
    }
    v
}

/// The landmarks grouped by the keyframes that see them (a landmark seen by two keyframes is
/// listed twice), and where each keyframe's group starts: the layout of a neural map's points.
fn points_per_keyframe(kfs: &[Keyframe]) -> (Vec<Point3<f64>>, Vec<u32>) {
    let k = intrinsics();
    let all = landmarks();
    let (mut points, mut start) = (Vec::new(), vec![0u32]);
    for kf in kfs {
        let inv = kf.pose.inverse();
        points.extend(all.iter().filter(|p| {
            k.project(&(inv * **p))
                .is_some_and(|px: Point2<f64>| k.contains(&px))
        }));
        start.push(points.len() as u32);
    }
    (points, start)
}

fn neural_map(room_seed: u64) -> NeuralLocalizationMap {
    neural_map_with_cache(room_seed, CandidateSettings::default().cache_bytes)
}

fn neural_map_with_cache(room_seed: u64, cache_bytes: usize) -> NeuralLocalizationMap {
    let kfs = keyframes(8);
    room_map(kfs.clone(), &kfs, room_seed, cache_bytes)
}

/// The room's neural map with keyframes `kfs` (their points are lifted with `kfs`' poses
/// from `truth`'s, so that recorded poses may differ from where the points were seen).
fn room_map(
    kfs: Vec<Keyframe>,
    truth: &[Keyframe],
    room_seed: u64,
    cache_bytes: usize,
) -> NeuralLocalizationMap {
    let (points, start) = points_per_keyframe(truth);
    NeuralLocalizationMap::new(
        kfs,
        points,
        start,
        Box::new(Room::new(room_seed)),
        CandidateSettings {
            max_candidates: 2500,
            cache_bytes,
            ..Default::default()
        },
    )
    .unwrap()
}

/// The baseline: for each keyframe, the wall points behind a grid of its pixels, each with
/// a noisy descriptor (what an extractor would have stored).
fn explicit_map(room: &Room) -> ExplicitLocalizationMap {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let kfs = keyframes(8);
    let (mut points, mut descriptors, mut point_keyframe) = (Vec::new(), Vec::new(), Vec::new());
    for (i, kf) in kfs.iter().enumerate() {
        for (_, p) in visible(&kf.pose, &mut rng).into_iter().take(1500) {
            points.push(Point3::new(p.x as f32, p.y as f32, p.z as f32));
            let start = descriptors.len();
            room.desc.eval(&p, &mut descriptors);
            descriptors[start..]
                .iter_mut()
                .for_each(|v| *v += rng.gen_range(-0.02..0.02));
            normalise(&mut descriptors[start..]);
            point_keyframe.push(i as u32);
        }
    }
    ExplicitLocalizationMap::new(ExplicitMap {
        header: MapHeader::new(
            MapKind::Explicit,
            features_info(),
            bounds(),
            crate::map::MapHyper::default(),
        ),
        keyframes: kfs,
        points,
        descriptors,
        point_keyframe,
    })
}

/// A query: projections of wall points seen by `pose`, with pixel noise and noisy features,
/// plus `outliers` keypoints with random features.
fn query(room: &Room, pose: &Pose, n: usize, outliers: usize, seed: u64) -> QueryFeatures {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut q = QueryFeatures {
        desc_dim: DG,
        ctx_dim: DC,
        global: global_of(pose),
        ..Default::default()
    };
    let seen = visible(pose, &mut rng);
    for i in 0..n + outliers {
        let (px, p) = if i < n {
            seen[i % seen.len()]
        } else {
            let px = Point2::new(rng.gen_range(0.0..159.0), rng.gen_range(0.0..119.0));
            (px, Point3::origin())
        };
        let (s, c) = (q.desc.len(), q.ctx.len());
        if i < n {
            room.desc.eval(&p, &mut q.desc);
            room.ctx.eval(&p, &mut q.ctx);
            q.desc[s..]
                .iter_mut()
                .for_each(|v| *v += rng.gen_range(-0.03..0.03));
            q.ctx[c..]
                .iter_mut()
                .for_each(|v| *v += rng.gen_range(-0.03..0.03));
        } else {
            q.desc.extend((0..DG).map(|_| rng.gen_range(-1.0f32..1.0)));
            q.ctx.extend((0..DC).map(|_| rng.gen_range(-1.0f32..1.0)));
        }
        normalise(&mut q.desc[s..]);
        normalise(&mut q.ctx[c..]);
        q.keypoints.push([
            (px.x + rng.gen_range(-0.5..0.5)) as f32,
            (px.y + rng.gen_range(-0.5..0.5)) as f32,
        ]);
    }
    q
}

fn query_poses() -> Vec<Pose> {
    (0..10)
        .map(|i| {
            let a = 0.37 + i as f64 * 0.61;
            camera(Vector3::new(0.5 * a.sin(), 0.1, -0.4 * a.cos()), a, 0.1)
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn run_all(
    map: &dyn LocalizationMap,
    room: &Room,
    cfg: &LocalizeConfig,
) -> (Vec<f64>, Vec<f64>, usize) {
    let (mut t, mut r, mut failures) = (Vec::new(), Vec::new(), 0);
    for (i, pose) in query_poses().iter().enumerate() {
        let q = query(room, pose, 300, 150, 100 + i as u64);
        let out = localize_features(map, &q, &intrinsics(), cfg).unwrap();
        match out.pose {
            Some(est) => {
                let e = pose_error(&est, pose);
                t.push(e.trans_cm);
                r.push(e.rot_deg);
            }
            None => {
                failures += 1;
                t.push(f64::INFINITY);
                r.push(f64::INFINITY);
            }
        }
    }
    (t, r, failures)
}

#[test]
fn neural_map_localizes_every_query_in_the_synthetic_room() {
    let map = neural_map(5);
    let room = Room::new(5);
    let cfg = LocalizeConfig::default();
    let (t, r, failures) = run_all(&map, &room, &cfg);
    assert_eq!(failures, 0, "t {t:?}");
    assert!(
        median(t.clone()) < 1.5,
        "median t {} cm: {t:?}",
        median(t.clone())
    );
    assert!(
        median(r.clone()) < 0.5,
        "median r {} deg: {r:?}",
        median(r.clone())
    );
    assert!(map.cached_candidates().0 >= 1);
}

#[test]
fn a_bounded_candidate_cache_changes_no_pose_and_preloading_fills_it() {
    let room = Room::new(5);
    let cfg = LocalizeConfig::default();
    // One byte: every keyframe is rendered again each time it is needed.
    let uncached = neural_map_with_cache(5, 1);
    let full = neural_map(5);
    assert_eq!(run_all(&uncached, &room, &cfg), run_all(&full, &room, &cfg));
    assert_eq!(uncached.cached_candidates().0, 1);

    let all = neural_map(5);
    assert_eq!(preload_candidates(&all), Ok(8));
    let (held, bytes) = all.cached_candidates();
    assert_eq!(held, 8);
    // Room for about two and a half keyframes: preloading stops at the first eviction.
    let room_for = neural_map_with_cache(5, bytes * 5 / 16);
    let rendered = preload_candidates(&room_for).unwrap();
    let (held, held_bytes) = room_for.cached_candidates();
    assert!(
        (2..=5).contains(&rendered) && (1..rendered).contains(&held),
        "{rendered} {held}"
    );
    assert!(held_bytes <= bytes * 5 / 16);
}

#[test]
fn explicit_map_localizes_with_the_same_pipeline() {
    let room = Room::new(5);
    let map = explicit_map(&room);
    let (t, _, failures) = run_all(&map, &room, &LocalizeConfig::default());
    assert_eq!(failures, 0, "t {t:?}");
    assert!(median(t) < 1.5);
}

#[test]
fn each_ablation_variant_switches_off_what_it_names() {
    let room = Room::new(5);
    let neural = neural_map(5);
    // Every variant's localizations of the same queries.
    let run = |v: Variant| -> Vec<Localization> {
        let cfg = LocalizeConfig::default().with_variant(v);
        query_poses()
            .iter()
            .enumerate()
            .map(|(i, pose)| {
                let q = query(&room, pose, 300, 150, 100 + i as u64);
                localize_features(&neural, &q, &intrinsics(), &cfg).unwrap()
            })
            .collect()
    };
    let all: Vec<(Variant, Vec<Localization>)> =
        Variant::ALL.iter().map(|&v| (v, run(v))).collect();
    let of = |v: Variant| &all.iter().find(|(w, _)| *w == v).unwrap().1;
    let total = |v: Variant, f: fn(&Localization) -> usize| of(v).iter().map(f).sum::<usize>();
    let max_score = |v: Variant| {
        of(v)
            .iter()
            .flat_map(|l| l.correspondences.iter().map(|c| c.score))
            .fold(f32::MIN, f32::max)
    };
    let one_to_one = |v: Variant| {
        of(v).iter().all(|l| {
            let ids: std::collections::HashSet<_> =
                l.correspondences.iter().map(|c| c.point_id).collect();
            ids.len() == l.correspondences.len()
        })
    };
    assert!(of(Variant::Full).iter().all(|l| l.pose.is_some()));
    // The context term: without it a score is a descriptor cosine alone, at most 1; with it
    // the best matches score above 1 (cos g + alpha cos f).
    assert!(
        max_score(Variant::Full) > 1.0,
        "{}",
        max_score(Variant::Full)
    );
    for v in [Variant::DescriptorsNn, Variant::DescriptorsGraph] {
        assert!(max_score(v) <= 1.0 + 1e-5, "{v:?}: {}", max_score(v));
    }
    // The context filter only removes edges.
    let edges = |l: &Localization| l.edges;
    assert!(total(Variant::NoContextFilter, edges) >= total(Variant::Full, edges));
    // The assignment is one-to-one and keeps at most as many matches as nearest neighbours.
    let matches = |l: &Localization| l.matches;
    for v in [
        Variant::Full,
        Variant::DescriptorsGraph,
        Variant::NoContextFilter,
    ] {
        assert!(one_to_one(v), "{v:?}");
    }
    assert!(total(Variant::NoGraphMatching, matches) >= total(Variant::Full, matches));
    assert!(total(Variant::DescriptorsNn, matches) >= total(Variant::DescriptorsGraph, matches));
    // No keyframe correction: none is applied, and the matches are those of the method.
    assert!(of(Variant::NoKeyframeCorrection)
        .iter()
        .all(|l| l.correction.is_none()));
    assert_eq!(
        total(Variant::NoKeyframeCorrection, matches),
        total(Variant::Full, matches)
    );
    // No guided matching: the stage does not run; with it, no pose is lost.
    let guided = |v: Variant| of(v).iter().all(|l| l.stage_ms.contains_key("guided"));
    assert!(guided(Variant::Full));
    assert!(of(Variant::NoGuidedMatching)
        .iter()
        .all(|l| !l.stage_ms.contains_key("guided")));
    let posed = |l: &Localization| usize::from(l.pose.is_some());
    assert!(total(Variant::Full, posed) >= total(Variant::NoGuidedMatching, posed));
}

#[test]
fn a_query_of_another_scene_fails_cleanly() {
    // The map's field and the query's features disagree everywhere: no pose, no panic.
    let map = neural_map(5);
    let other = Room::new(99);
    let pose = query_poses()[0];
    let out = localize_features(
        &map,
        &query(&other, &pose, 300, 0, 1),
        &intrinsics(),
        &LocalizeConfig::default(),
    )
    .unwrap();
    if let Some(est) = out.pose {
        // RANSAC may fit garbage with few inliers; then it must at least be far off.
        assert!(pose_error(&est, &pose).trans_cm > 5.0 || out.inliers < 30);
    } else {
        assert!(out.failure.is_some());
    }
}

#[test]
fn no_keypoints_is_a_counted_failure_and_bad_features_are_errors() {
    let map = neural_map(5);
    let cfg = LocalizeConfig::default();
    let k = intrinsics();
    let empty = QueryFeatures {
        desc_dim: DG,
        ctx_dim: DC,
        global: vec![1.0; 8],
        ..Default::default()
    };
    let out = localize_features(&map, &empty, &k, &cfg).unwrap();
    assert!(out.pose.is_none() && out.failure.unwrap().contains("keypoints"));
    let room = Room::new(5);
    let mut q = query(&room, &query_poses()[0], 50, 0, 3);
    q.desc_dim = 16;
    assert!(matches!(
        localize_features(&map, &q, &k, &cfg),
        Err(LocalizeError::Features(_))
    ));
    let mut q = query(&room, &query_poses()[0], 50, 0, 3);
    q.keypoints[3][0] = f32::NAN;
    assert!(matches!(
        localize_features(&map, &q, &k, &cfg),
        Err(LocalizeError::Features(_))
    ));
    let mut q = query(&room, &query_poses()[0], 50, 0, 3);
    q.ctx.truncate(10);
    assert!(matches!(
        localize_features(&map, &q, &k, &cfg),
        Err(LocalizeError::Features(_))
    ));
}

#[test]
fn an_image_that_does_not_fit_the_intrinsics_is_an_error() {
    struct Never;
    impl QueryFeaturizer for Never {
        fn featurize(
            &self,
            _: &image::RgbImage,
            _: &Intrinsics,
            _: bool,
        ) -> Result<QueryFeatures, LocalizeError> {
            panic!("must not be reached")
        }
    }
    let map = neural_map(5);
    let img = image::RgbImage::new(64, 48);
    let e = localize_image(
        &map,
        &Never,
        &img,
        &intrinsics(),
        &LocalizeConfig::default(),
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("64x48") && e.to_string().contains("160x120"),
        "{e}"
    );
}

#[test]
fn a_vlad_map_encodes_the_query_with_its_codebook() {
    use neuraloc_features::global::{KMeansOptions, Vlad};
    // Each keyframe's VLAD from the descriptors of the wall points it sees, as mapping does.
    let room = Room::new(5);
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let kfs = keyframes(8);
    let per_kf: Vec<Vec<f32>> = kfs
        .iter()
        .map(|kf| {
            let mut d = Vec::new();
            for (_, p) in visible(&kf.pose, &mut rng).into_iter().take(400) {
                room.desc.eval(&p, &mut d);
            }
            d
        })
        .collect();
    let all: Vec<f32> = per_kf.concat();
    let opts = KMeansOptions {
        k: 8,
        iterations: 10,
        max_samples: 10_000,
        seed: 1,
    };
    let vlad = Vlad::train(&all, DG, opts).unwrap();
    let mut vkfs = kfs.clone();
    for (kf, d) in vkfs.iter_mut().zip(&per_kf) {
        kf.global = vlad.encode(d).unwrap();
    }
    let (points, start) = points_per_keyframe(&vkfs);
    let map = NeuralLocalizationMap::new(
        vkfs,
        points,
        start,
        Box::new(Room::new(5)),
        CandidateSettings {
            max_candidates: 2500,
            ..Default::default()
        },
    )
    .unwrap()
    .with_vlad(Some(vlad.clone()));
    let cfg = LocalizeConfig {
        top_k: 1,
        ..Default::default()
    };
    // A query made of keyframe 5's own descriptors retrieves keyframe 5, whatever the
    // featurizer's own (here: misleading, GeM-like) global descriptor says.
    let mut q = query(&room, &kfs[5].pose, 0, 0, 1);
    q.desc = per_kf[5].clone();
    q.keypoints = vec![[10.0, 10.0]; per_kf[5].len() / DG];
    q.ctx = vec![0.25; q.keypoints.len() * DC];
    q.global = global_of(&kfs[1].pose);
    let g = super::pipeline::query_global(&map, &q, q.keypoints.len()).unwrap();
    assert_eq!(g.len(), 8 * DG);
    let out = localize_features(&map, &q, &intrinsics(), &cfg).unwrap();
    assert_eq!(out.retrieved[0].0, 5, "{:?}", out.retrieved);
    assert!(out.retrieved[0].1 > 0.99);
    // Without the codebook the same map would have compared the featurizer's descriptor.
    let plain = neural_map(5);
    let out = localize_features(&plain, &q, &intrinsics(), &cfg).unwrap();
    assert_eq!(out.retrieved[0].0, 1);
    // And real queries localize through VLAD retrieval.
    let (t, _, failures) = run_all(&map, &room, &LocalizeConfig::default());
    assert!(failures <= 1, "t {t:?}");
    assert!(median(t.clone()) < 1.5, "{t:?}");
}

#[test]
fn distorted_queries_are_undistorted_with_the_maps_lens_or_the_configured_one() {
    let room = Room::new(5);
    let k = intrinsics();
    let lens = RadialDistortion::new(-0.25, 0.0);
    // Median translation error (cm, failures infinite) over the queries, observed through
    // the lens.
    let median_error = |map: &dyn LocalizationMap, cfg: &LocalizeConfig| -> f64 {
        let t = query_poses()
            .iter()
            .enumerate()
            .map(|(i, pose)| {
                let mut q = query(&room, pose, 300, 150, 100 + i as u64);
                for kp in &mut q.keypoints {
                    let p = lens.distort(&k, &Point2::new(kp[0] as f64, kp[1] as f64));
                    *kp = [p.x as f32, p.y as f32];
                }
                localize_features(map, &q, &k, cfg)
                    .unwrap()
                    .pose
                    .map_or(f64::INFINITY, |est| pose_error(&est, pose).trans_cm)
            })
            .collect();
        median(t)
    };
    let cfg = LocalizeConfig::default();
    let pinhole_map = neural_map(5);
    let lens_map = neural_map(5).with_colour_distortion(lens);
    let mut given = cfg.clone();
    given.query_distortion = crate::config_value::Auto::Value([lens.k1, lens.k2]);

    let (ignored, from_map, from_config) = (
        median_error(&pinhole_map, &cfg),
        median_error(&lens_map, &cfg),
        median_error(&pinhole_map, &given),
    );
    assert!(
        from_map < 1.5 && from_config < 1.5,
        "{from_map} {from_config}"
    );
    assert!(ignored > 2.0 * from_map, "{ignored} vs {from_map}");

    // The map's lens is the mapping camera's: another camera is taken as a pinhole one.
    assert_eq!(lens_map.query_distortion(&k), lens);
    let other = Intrinsics::new(130.0, 130.0, 79.5, 59.5, 160, 120).unwrap();
    assert!(lens_map.query_distortion(&other).is_none());
    // A configured lens that folds over inside the image is a configuration error.
    let mut folding = cfg.clone();
    folding.query_distortion = crate::config_value::Auto::Value([-3.0, 0.0]);
    let q = query(&room, &query_poses()[0], 300, 0, 1);
    let e = localize_features(&pinhole_map, &q, &k, &folding).unwrap_err();
    assert!(e.to_string().contains("query_distortion"), "{e}");
}

/// [`room_map`] with the default cache.
fn neural_map_of(kfs: Vec<Keyframe>, truth: &[Keyframe], room_seed: u64) -> NeuralLocalizationMap {
    room_map(
        kfs,
        truth,
        room_seed,
        CandidateSettings::default().cache_bytes,
    )
}

fn small_motion(t: [f64; 3], r: [f64; 3]) -> Pose {
    Pose::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
    )
}

#[test]
fn the_keyframes_correction_is_applied_unless_switched_off() {
    let room = Room::new(5);
    let c = small_motion([0.02, -0.01, 0.03], [0.004, -0.002, 0.003]);
    let mut kfs = keyframes(8);
    for k in &mut kfs {
        k.correction = Some(c);
    }
    let map = neural_map_of(kfs, &keyframes(8), 5);
    let on = LocalizeConfig::default();
    let off = LocalizeConfig::default().with_variant(Variant::NoKeyframeCorrection);
    for (i, pose) in query_poses().iter().enumerate().take(4) {
        let q = query(&room, pose, 300, 150, 100 + i as u64);
        let a = localize_features(&map, &q, &intrinsics(), &on).unwrap();
        let b = localize_features(&map, &q, &intrinsics(), &off).unwrap();
        // Every keyframe has the same correction, so any inlier-weighted blend is it.
        let applied = a.correction.unwrap();
        assert!((applied.to_homogeneous() - c.to_homogeneous()).abs().max() < 1e-12);
        assert_eq!(b.correction, None);
        let want = c * b.pose.unwrap();
        let d = (a.pose.unwrap().to_homogeneous() - want.to_homogeneous())
            .abs()
            .max();
        assert!(d < 1e-9, "query {i}: {d}");
    }
}

/// A featurizer for images whose first pixel's red value names a keyframe of [`keyframes`]:
/// the room's features as seen from that keyframe's true pose.
struct KeyframeImages {
    room: Room,
    truth: Vec<Keyframe>,
}

impl QueryFeaturizer for KeyframeImages {
    fn featurize(
        &self,
        image: &image::RgbImage,
        _: &Intrinsics,
        _: bool,
    ) -> Result<QueryFeatures, LocalizeError> {
        let i = image.get_pixel(0, 0)[0] as usize;
        Ok(query(
            &self.room,
            &self.truth[i].pose,
            300,
            100,
            40 + i as u64,
        ))
    }
}

#[test]
fn keyframe_corrections_recover_an_offset_of_the_recorded_poses_and_refuse_wrong_ones() {
    use crate::mapping::keyframe_corrections::measure_corrections;
    let truth = keyframes(8);
    let k = intrinsics();
    let image = |i: usize| {
        let mut img = image::RgbImage::new(k.width, k.height);
        img.put_pixel(0, 0, image::Rgb([i as u8, 0, 0]));
        Ok(img)
    };
    let featurizer = KeyframeImages {
        room: Room::new(5),
        truth: truth.clone(),
    };
    let cfg = LocalizeConfig::default();
    let mut done = 0;

    // Exact recorded poses: nothing to correct beyond the localization noise.
    let exact = neural_map_of(truth.clone(), &truth, 5);
    let (c, report) =
        measure_corrections(&exact, &featurizer, &image, &cfg, 0.1, &mut |_| done += 1).unwrap();
    assert_eq!((done, report.keyframes, report.corrected), (8, 8, 8));
    assert!(report.median_translation_cm < 0.5, "{report:?}");
    assert!(c.iter().all(|c| c.is_some()));

    // Recorded poses that the points do not share (moved by `offset` in the world): each
    // keyframe's correction is that offset, so that corrected poses are the recorded frame's.
    let offset = small_motion([0.03, 0.0, -0.02], [0.0, 0.01, 0.0]);
    let recorded: Vec<Keyframe> = truth
        .iter()
        .map(|k| Keyframe {
            pose: offset * k.pose,
            ..k.clone()
        })
        .collect();
    let moved = neural_map_of(recorded, &truth, 5);
    let (c, report) =
        measure_corrections(&moved, &featurizer, &image, &cfg, 0.1, &mut |_| ()).unwrap();
    assert_eq!(report.corrected, 8, "{report:?}");
    let misses: Vec<_> = c
        .iter()
        .enumerate()
        .map(|(i, c)| pose_error(&(c.unwrap() * truth[i].pose), &(offset * truth[i].pose)))
        .collect();
    // Each keyframe's correction carries its own localization noise (about 0.5 cm here, as
    // with exact poses); the 3.6 cm offset is what they share.
    assert!(
        median(misses.iter().map(|e| e.trans_cm).collect()) < 0.7,
        "{misses:?}"
    );
    assert!(
        misses.iter().all(|e| e.trans_cm < 1.8 && e.rot_deg < 0.5),
        "{misses:?}"
    );

    // An offset beyond the bound is a wrong self-localization, not a bias: refused.
    let (c, report) =
        measure_corrections(&moved, &featurizer, &image, &cfg, 0.01, &mut |_| ()).unwrap();
    assert_eq!((report.corrected, report.refused), (0, 8), "{report:?}");
    assert!(c.iter().all(|c| c.is_none()));
}

#[test]
fn guided_matching_keeps_every_pose_and_its_refining_round_matches_within_its_radius() {
    let map = neural_map(5);
    let room = Room::new(5);
    let guided = LocalizeConfig::default();
    assert!(guided.guided_matching, "on by default");
    let plain = guided.clone().with_variant(Variant::NoGuidedMatching);
    let k = intrinsics();
    let diagonal = ((k.width * k.width + k.height * k.height) as f64).sqrt();
    let refining_radius =
        guided.ransac_threshold_px * diagonal / 800.0 * super::guided::REFINING_RADIUS_SHARE;
    let (mut refined, mut errors, mut plain_errors) = (0, Vec::new(), Vec::new());
    for (i, pose) in query_poses().iter().enumerate() {
        let q = query(&room, pose, 300, 150, 100 + i as u64);
        let a = localize_features(&map, &q, &k, &plain).unwrap();
        let b = localize_features(&map, &q, &k, &guided).unwrap();
        assert!(!a.stage_ms.contains_key("guided"));
        assert!(b.stage_ms.contains_key("guided"));
        assert_eq!(a.guided_matches, 0);
        let found = b.pose.expect("guided matching keeps the pose");
        assert_eq!(
            b.correspondences.iter().filter(|c| c.inlier).count(),
            b.inliers
        );
        let used = if b.guided_matches > 0 {
            b.guided_matches
        } else {
            b.matches
        };
        assert_eq!(b.correspondences.len(), used);
        if b.guided_matches > 0 {
            // The refining round matched each keypoint among the points that the pose before
            // it projected within its radius; the final pose is that pose refined.
            refined += 1;
            let cam_from_world = found.inverse();
            let near = b
                .correspondences
                .iter()
                .filter(|c| {
                    let p = cam_from_world * Point3::from(c.point);
                    let u = Point2::new(k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy);
                    let px = Point2::new(c.pixel[0] as f64, c.pixel[1] as f64);
                    (u - px).norm() <= refining_radius + 0.5
                })
                .count();
            assert!(
                near as f64 >= 0.95 * b.correspondences.len() as f64,
                "{near} of {} within the refining radius",
                b.correspondences.len()
            );
        }
        errors.push(pose_error(&found, pose).trans_cm);
        plain_errors.push(pose_error(&a.pose.unwrap(), pose).trans_cm);
    }
    assert!(refined > 0, "the refining round never ran");
    assert!(median(errors.clone()) < 1.5, "{errors:?}");
    assert!(
        median(errors.clone()) <= median(plain_errors.clone()),
        "{errors:?} against {plain_errors:?}"
    );
}

#[test]
fn a_prior_pose_is_tried_first_and_retrieval_decides_when_its_keyframes_fail() {
    use super::pipeline::{keyframes_near, localize_features_near, PriorOutcome};
    let map = neural_map(5);
    let room = Room::new(5);
    let cfg = LocalizeConfig::default();
    let k = intrinsics();
    let mut kept = 0;
    for (i, pose) in query_poses().iter().enumerate() {
        let mut q = query(&room, pose, 300, 150, 100 + i as u64);
        // Retrieval is fooled on purpose: the global descriptor of the opposite view.
        let away = *pose * UnitQuaternion::from_euler_angles(0.0, std::f64::consts::PI, 0.0);
        q.global = global_of(&away);
        // The prior near the truth: its keyframes (those that look the same way) give the
        // pose, and retrieval is skipped.
        let prior = *pose * Pose::translation(0.05, 0.0, 0.03);
        let (_, near) = keyframes_near(&map, &prior, &q.global, cfg.top_k).unwrap();
        let out = localize_features_near(&map, &q, &k, &cfg, Some(&prior)).unwrap();
        assert_eq!(out.retrieved.len(), near.len());
        assert_eq!(out.retrieved[0].0, near[0].0, "the nearest keyframe first");
        let e = pose_error(out.pose.as_ref().expect("a pose near the prior"), pose);
        assert!(e.trans_cm < 5.0 && e.rot_deg < 2.0, "query {i}: {e:?}");
        if out.prior == Some(PriorOutcome::Kept) {
            kept += 1;
            assert_eq!(out.submap_attempts.len(), 1);
        }
    }
    assert!(kept >= 8, "{kept} of 10 kept the prior's keyframes");

    // A prior that looks the other way: its keyframes see other walls, so retrieval (here
    // honest) decides, and the answer is as good as without a prior.
    for (i, pose) in query_poses().iter().enumerate().take(4) {
        let q = query(&room, pose, 300, 150, 200 + i as u64);
        let wrong = *pose * UnitQuaternion::from_euler_angles(0.0, std::f64::consts::PI, 0.0);
        let out = localize_features_near(&map, &q, &k, &cfg, Some(&wrong)).unwrap();
        assert_eq!(out.prior, Some(PriorOutcome::FellBack), "query {i}");
        assert!(out.submap_attempts.len() >= 2);
        let e = pose_error(out.pose.as_ref().expect("retrieval's pose"), pose);
        assert!(e.trans_cm < 5.0 && e.rot_deg < 2.0, "query {i}: {e:?}");
        let plain = localize_features(&map, &q, &k, &cfg).unwrap();
        assert_eq!(plain.prior, None);
        assert_eq!(plain.inliers, out.inliers);
    }
    // A prior that is not finite is ignored, not an error.
    let nan = Pose::translation(f64::NAN, 0.0, 0.0);
    assert!(keyframes_near(&map, &nan, &[], 4).is_none());
}

#[test]
fn poses_from_look_alike_submaps_are_told_apart_by_what_the_submap_shows() {
    use super::maps::ResidentSubmap;
    // Submap 0 looks like the room where matching looks (the same candidates, so the same
    // inliers, and it is retrieved first: a tie goes to it) but not elsewhere; submap 1 is
    // the room itself.
    let kfs = keyframes(8);
    let (points, start) = points_per_keyframe(&kfs);
    let submap = |renderer: Box<dyn RayRenderer>, first: usize| {
        ResidentSubmap::new(
            renderer,
            points.clone(),
            start.clone(),
            first..first + 8,
            0,
            0,
        )
        .unwrap()
    };
    let look_alike = |renders_at_distances| LookAlike {
        room: Room::new(5),
        other: Room::new(6),
        renders_at_distances,
    };
    let held = |twin: Box<dyn RayRenderer>| {
        let keyframes: Vec<Keyframe> = kfs.iter().chain(&kfs).cloned().collect();
        let submaps = vec![submap(twin, 0), submap(Box::new(Room::new(5)), 8)];
        let settings = CandidateSettings {
            max_candidates: 2500,
            ..Default::default()
        };
        NeuralLocalizationMap::held(keyframes, submaps, settings).unwrap()
    };
    let map = held(Box::new(look_alike(true)));
    let room = Room::new(5);
    let cfg = LocalizeConfig::default();
    let mut checked = 0;
    for (i, pose) in query_poses().iter().enumerate() {
        let q = query(&room, pose, 300, 150, 300 + i as u64);
        let out = localize_features(&map, &q, &intrinsics(), &cfg).unwrap();
        let [a, b] = out.submap_attempts[..] else {
            panic!(
                "query {i}: both submaps retrieve alike, so both are tried: {:?}",
                out.submap_attempts
            );
        };
        assert_eq!((a.submap, b.submap), (0, 1), "query {i}");
        assert_eq!(a.inliers, b.inliers, "query {i}: the same matches in both");
        let (ga, gb) = (a.agreement.unwrap(), b.agreement.unwrap());
        // A query that sees only the part where the two are the same cannot tell them apart.
        let sees_the_difference = (gb - ga) > 0.05;
        if sees_the_difference {
            assert_eq!(out.submap, Some(1), "query {i}: {ga} vs {gb}");
            checked += 1;
        }
        assert!(
            gb >= ga - 1e-3,
            "query {i}: the room agrees at least as well, {ga} vs {gb}"
        );
        let e = pose_error(out.pose.as_ref().unwrap(), pose);
        assert!(e.trans_cm < 5.0 && e.rot_deg < 2.0, "query {i}: {e:?}");
        assert!(out.stage_ms.contains_key("verification"));
    }
    assert!(
        checked >= 4,
        "{checked} of 10 queries see where the look-alike differs"
    );

    // A renderer that cannot render at given distances leaves the choice to the inliers: the
    // tie goes to the submap retrieved first.
    let map = held(Box::new(look_alike(false)));
    let q = query(&room, &query_poses()[0], 300, 150, 300);
    let out = localize_features(&map, &q, &intrinsics(), &cfg).unwrap();
    assert_eq!(out.submap, Some(0));
    assert!(out.submap_attempts.iter().all(|a| a.agreement.is_none()));
}

/// A map of submaps of one room (8 keyframes each): the first as it is, each next one's
/// keyframe descriptors as if the keyframes were turned by the next angle of `turns`
/// (radians), so that they retrieve worse.
fn turned_submaps(turns: &[f64]) -> NeuralLocalizationMap {
    let kfs = keyframes(8);
    let (points, start) = points_per_keyframe(&kfs);
    let submap = |first: usize| {
        super::maps::ResidentSubmap::new(
            Box::new(Room::new(5)),
            points.clone(),
            start.clone(),
            first..first + 8,
            0,
            0,
        )
        .unwrap()
    };
    let mut keyframes: Vec<Keyframe> = kfs.clone();
    for &turn in turns {
        keyframes.extend(kfs.iter().cloned().map(|mut k| {
            let turn = Rotation3::from_axis_angle(&Vector3::y_axis(), turn);
            k.global = global_of(&Pose::from_parts(
                k.pose.translation,
                UnitQuaternion::from_rotation_matrix(&turn) * k.pose.rotation,
            ));
            k
        }));
    }
    let submaps = (0..=turns.len()).map(|i| submap(8 * i)).collect();
    let settings = CandidateSettings {
        max_candidates: 2500,
        ..Default::default()
    };
    NeuralLocalizationMap::held(keyframes, submaps, settings).unwrap()
}

#[test]
fn an_attempt_also_matches_the_best_keyframes_of_the_submaps_it_shares_a_seam_with() {
    // Two submaps over the same room, their keyframes alike: retrieval ranks each keyframe of
    // one beside its twin of the other.
    let held = || turned_submaps(&[0.0]);
    let q = query(&Room::new(5), &query_poses()[0], 300, 150, 300);
    let cfg = LocalizeConfig::default();
    let answer = |map: &NeuralLocalizationMap| {
        let out = localize_features(map, &q, &intrinsics(), &cfg).unwrap();
        let e = pose_error(out.pose.as_ref().expect("a pose"), &query_poses()[0]);
        assert!(e.trans_cm < 5.0 && e.rot_deg < 2.0, "{e:?}");
        assert_eq!(out.retrieved.len(), cfg.top_k);
        let submap = out.submap.unwrap();
        assert_eq!(
            map.submap_of(out.retrieved[0].0),
            submap,
            "its own keyframe first"
        );
        let own = out
            .retrieved
            .iter()
            .filter(|(k, _)| map.submap_of(*k) == submap)
            .count();
        (own, out.retrieved)
    };
    // Apart, an attempt holds its own submap's keyframes only.
    assert_eq!(answer(&held()).0, cfg.top_k);
    // Sharing a seam, it holds the ranking's first keyframes of both.
    let seams = vec![vec![1], vec![0]];
    let (own, retrieved) = answer(&held().with_seams(seams.clone()));
    assert!(own < cfg.top_k, "{retrieved:?}");
    // A look-alike is never a seam.
    let look = vec![vec![1], vec![0]];
    let map = held()
        .with_look_alikes(look, vec![Vec::new(); 2])
        .with_seams(seams);
    assert_eq!(answer(&map).0, cfg.top_k);
}

#[test]
fn a_look_alike_that_repeats_a_submap_rigidly_is_tried_from_the_carried_pose() {
    // Two submaps of the same room (the motion between them is the identity), the second a
    // known look-alike of the first.
    let held = || turned_submaps(&[std::f64::consts::PI / 8.0]);
    let q = query(&Room::new(5), &query_poses()[0], 300, 150, 300);
    let cfg = LocalizeConfig {
        submap_retrieval_margin: 0.0,
        submap_confident_inlier_ratio: 0.0,
        ..LocalizeConfig::default()
    };
    let first = localize_features(&held(), &q, &intrinsics(), &cfg)
        .unwrap()
        .submap_attempts[0];
    let other = 1 - first.submap;
    let with_motion = |motion: Pose| {
        let mut look = vec![Vec::new(); 2];
        look[first.submap].push(other);
        look[other].push(first.submap);
        let mut motions = vec![Vec::new(); 2];
        motions[first.submap].push((other, motion));
        motions[other].push((first.submap, motion.inverse()));
        let map = held().with_look_alikes(look, motions);
        localize_features(&map, &q, &intrinsics(), &cfg).unwrap()
    };

    // Carried by the right motion, the pose is refined in the look-alike without a retrieval
    // of its own: it stands on the first pose's evidence, and both are about the truth.
    let out = with_motion(Pose::identity());
    let attempts = &out.submap_attempts;
    assert_eq!(attempts.len(), 2, "{attempts:?}");
    assert_eq!(attempts[0].carried_from, None);
    assert_eq!(attempts[1].submap, other);
    assert_eq!(attempts[1].carried_from, Some(first.submap));
    assert_eq!(attempts[1].matched_inliers, attempts[0].matched_inliers);
    assert!(attempts[1].inliers >= LocalizeConfig::default().min_inliers);
    let e = pose_error(out.pose.as_ref().unwrap(), &query_poses()[0]);
    assert!(e.trans_cm < 2.0 && e.rot_deg < 1.0, "{e:?}");

    // Carried 100 m up, no candidate is in view: a whole attempt is made instead.
    let away = Pose::from_parts(
        Translation3::new(0.0, 100.0, 0.0),
        UnitQuaternion::identity(),
    );
    let attempts = with_motion(away).submap_attempts;
    assert_eq!(attempts.len(), 2, "{attempts:?}");
    assert_eq!(attempts[1].submap, other);
    assert_eq!(attempts[1].carried_from, None);
}

#[test]
fn a_carried_pose_refined_round_by_round_ends_where_the_rounds_at_once_end() {
    // The search gives a carried pose one round before the poses are compared and the rest
    // when it wins: that must be the pose the rounds give in one go.
    let map = turned_submaps(&[std::f64::consts::PI / 8.0]);
    let truth = query_poses()[0];
    let q = query(&Room::new(5), &truth, 300, 150, 300);
    let (k, cfg) = (intrinsics(), LocalizeConfig::default());
    let m = q.keypoints.len().min(cfg.max_keypoints);
    // Off by the motion's error, a few pixels in this small image.
    let seed = Pose::from_parts(
        Translation3::new(0.005, 0.0, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.2f64.to_radians()),
    ) * truth;
    // The second submap's best-retrieved keyframes.
    let retrieved = retrieve(&map, &q.global, map.num_keyframes());
    let template = Localization {
        retrieved: retrieved.into_iter().filter(|r| r.0 >= 8).take(3).collect(),
        submap: Some(1),
        ..Default::default()
    };
    let carried = |from: &Pose, rounds: (usize, usize), out: Localization| {
        localize_carried(&map, &q, &k, &cfg, &cfg.graph, m, from, rounds, out).unwrap()
    };
    let (whole, whole_from) = carried(&seed, (2, 0), template.clone());
    let (first, from) = carried(&seed, (1, 0), template.clone());
    let (rest, rest_from) = carried(&from.unwrap(), (1, first.inliers), template.clone());
    // Here the second round explains more keypoints than the first (120 against 117).
    let split_from = rest_from.expect("the second round is kept");
    let split = rest;
    assert_eq!(split.pose, whole.pose);
    assert_eq!(split.inliers, whole.inliers);
    assert_eq!(Some(split_from), whole_from);
    let e = pose_error(whole.pose.as_ref().unwrap(), &truth);
    assert!(e.trans_cm < 2.0 && e.rot_deg < 1.0, "{e:?}");
    // A round that explains no more keypoints than `beat` is not kept.
    let (none, none_from) = carried(&seed, (2, usize::MAX), template);
    assert!(none.pose.is_none() && none_from.is_none(), "{none:?}");
}

#[test]
fn a_pose_that_explains_few_of_its_matches_does_not_end_the_search() {
    // Two submaps of the same room; the second one's keyframes retrieve as if turned by half
    // the keyframes' spacing, so one submap retrieves better than the other, outside a zero
    // margin, and only a weak first pose makes the query try the other.
    let map = turned_submaps(&[std::f64::consts::PI / 8.0]);
    let q = query(&Room::new(5), &query_poses()[0], 300, 150, 300);
    let cfg = |ratio: f64| LocalizeConfig {
        submap_retrieval_margin: 0.0,
        submap_confident_inlier_ratio: ratio,
        ..LocalizeConfig::default()
    };
    let out = localize_features(&map, &q, &intrinsics(), &cfg(0.0)).unwrap();
    assert_eq!(out.submap_attempts.len(), 1, "{:?}", out.submap_attempts);
    let first = out.submap_attempts[0];
    assert!(first.matched_inliers >= LocalizeConfig::default().submap_confident_inliers);
    let share = first.matched_inliers as f64 / out.matches as f64;
    assert!(share > 0.1 && share < 0.9, "{share}");

    // Just below the pose's share it is confident; just above, the next submap is tried.
    let out = localize_features(&map, &q, &intrinsics(), &cfg(share - 0.01)).unwrap();
    assert_eq!(out.submap_attempts.len(), 1);
    let out = localize_features(&map, &q, &intrinsics(), &cfg(share + 0.01)).unwrap();
    let tried: Vec<usize> = out.submap_attempts.iter().map(|a| a.submap).collect();
    assert_eq!(tried, [first.submap, 1 - first.submap]);
    assert!(out.pose.is_some());
}

#[test]
fn a_confident_pose_is_compared_with_its_submaps_look_alikes_and_one_submap_alone_can_be_asked() {
    // Three submaps of the same room: the second and third retrieve worse than the first
    // (turned keyframe descriptors), outside a zero margin, and only the third is a known
    // look-alike of the first.
    let held = || turned_submaps(&[std::f64::consts::PI / 8.0, std::f64::consts::PI / 6.0]);
    let q = query(&Room::new(5), &query_poses()[0], 300, 150, 300);
    let cfg = LocalizeConfig {
        submap_retrieval_margin: 0.0,
        submap_confident_inlier_ratio: 0.0,
        ..LocalizeConfig::default()
    };
    let tried = |map: &NeuralLocalizationMap| -> Vec<usize> {
        let out = localize_features(map, &q, &intrinsics(), &cfg).unwrap();
        assert!(out.pose.is_some());
        out.submap_attempts.iter().map(|a| a.submap).collect()
    };
    let alone = tried(&held());
    assert_eq!(alone.len(), 1, "{alone:?}");
    let first = alone[0];
    let other = (0..3).find(|&s| s != first && s != 1).unwrap();
    let mut look = vec![Vec::new(); 3];
    look[first].push(other);
    look[other].push(first);
    assert_eq!(
        tried(&held().with_look_alikes(look, vec![Vec::new(); 3])),
        [first, other]
    );

    // Asked in one submap, the query is localized there with that submap's keyframes only.
    let map = held();
    for s in 0..3 {
        let out =
            super::pipeline::localize_features_in_submap(&map, &q, &intrinsics(), &cfg, s).unwrap();
        assert_eq!(out.submap, Some(s));
        assert!(out.retrieved.iter().all(|(k, _)| map.submap_of(*k) == s));
        assert_eq!(out.retrieved.len(), cfg.top_k.min(8));
        assert!(
            super::pipeline::is_confident(&out, &cfg),
            "{:?}",
            out.submap_attempts
        );
    }
}

#[test]
fn while_every_pose_is_weak_the_search_goes_on_down_the_ranking() {
    // Four submaps of the same room, retrieved ever worse (turned keyframe descriptors),
    // outside a zero margin; one submap tried unless the poses are weak.
    let map = turned_submaps(&[
        std::f64::consts::PI / 8.0,
        std::f64::consts::PI / 6.0,
        std::f64::consts::PI / 4.0,
    ]);
    let q = query(&Room::new(5), &query_poses()[0], 300, 150, 300);
    let tried = |ratio: f64, when_weak: usize| -> Vec<usize> {
        let cfg = LocalizeConfig {
            submaps_tried: 1,
            submaps_tried_when_weak: when_weak,
            submap_retrieval_margin: 0.0,
            submap_confident_inlier_ratio: ratio,
            ..LocalizeConfig::default()
        };
        let out = localize_features(&map, &q, &intrinsics(), &cfg).unwrap();
        assert!(out.pose.is_some());
        out.submap_attempts.iter().map(|a| a.submap).collect()
    };
    // A confident first pose ends the search whatever the cap.
    let first = tried(0.0, 4);
    assert_eq!(first.len(), 1, "{first:?}");
    // No pose can explain all its matches: every pose is weak, and the search tries as many
    // submaps as the cap allows (a cap below `submaps_tried` adds none), each once, in the
    // ranking's order.
    assert_eq!(tried(1.0, 0), first);
    let weak = tried(1.0, 3);
    assert_eq!(weak.len(), 3, "{weak:?}");
    assert_eq!(weak[0], first[0]);
    let mut distinct = weak.clone();
    distinct.sort_unstable();
    distinct.dedup();
    assert_eq!(distinct.len(), 3, "{weak:?}");
    assert_eq!(tried(1.0, 10).len(), 4);
}
