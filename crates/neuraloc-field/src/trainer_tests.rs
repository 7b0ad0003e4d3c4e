//! Training on a small analytic scene (the inside of a box room with a sphere in it: exact
//! depths, colours and per-point descriptors that are smooth functions of position), checked
//! on held-out views; determinism, checkpoints, f16 storage.

use std::sync::OnceLock;

use super::*;
use crate::box_room::{BoxRoom, Sphere};
use crate::field::RenderOptions;
use crate::hash_grid::HashGridConfig;
use crate::rays::{ContextImage, ContextTargets, RayCamera, RayDirections};
use std::sync::Arc;

/// The scene: a 3 x 2.2 x 3 m room with a sphere standing off its centre.
const ROOM: BoxRoom = BoxRoom {
    min: [-1.5, -1.1, -1.5],
    max: [1.5, 1.1, 1.5],
    sphere: Some(SPHERE),
};
const SPHERE: Sphere = Sphere {
    centre: [0.25, 0.1, 0.35],
    radius: 0.45,
};
const DESC: usize = 8;
const CTX: usize = 4;
const W: usize = 24;
const H: usize = 18;

fn colour_at(p: [f32; 3]) -> [f32; 3] {
    [
        0.5 + 0.4 * (2.0 * p[0]).sin(),
        0.5 + 0.4 * (2.0 * p[1] + 1.0).cos(),
        0.5 + 0.3 * (1.5 * p[2]).sin(),
    ]
}

/// A smooth, position-dependent feature of `dim` dimensions (distinct frequencies per channel).
fn feature_at(p: [f32; 3], dim: usize, phase: f32) -> Vec<f32> {
    (0..dim)
        .map(|j| {
            let f = 1.0 + 0.37 * j as f32;
            (f * p[0] + 0.7 * f * p[1] - 0.5 * f * p[2] + phase + j as f32).sin()
        })
        .collect()
}

/// Unit world-space ray directions of a camera turned by `yaw` about the vertical (60 deg
/// horizontal field of view).
fn camera_rays(yaw: f32) -> Vec<[f32; 3]> {
    let (s, c) = yaw.sin_cos();
    let fwd = [s, 0.0, c];
    let right = [c, 0.0, -s];
    let down = [0.0, 1.0, 0.0];
    let f = 0.5 * W as f32 / (30f32.to_radians()).tan();
    let mut out = Vec::with_capacity(W * H);
    for v in 0..H {
        for u in 0..W {
            let x = (u as f32 + 0.5 - 0.5 * W as f32) / f;
            let y = (v as f32 + 0.5 - 0.5 * H as f32) / f;
            let d: Vec<f32> = (0..3)
                .map(|a| fwd[a] + x * right[a] + y * down[a])
                .collect();
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            out.push([d[0] / n, d[1] / n, d[2] / n]);
        }
    }
    out
}

/// Cameras on a circle around the sphere, looking roughly at it.
fn camera(i: usize, n: usize) -> ([f32; 3], f32) {
    let a = i as f32 / n as f32 * std::f32::consts::TAU;
    let centre = [
        SPHERE.centre[0] - 1.0 * a.sin(),
        -0.1 + 0.1 * (3.0 * a).sin(),
        SPHERE.centre[2] - 1.0 * a.cos(),
    ];
    (centre, a + 0.15 * (2.0 * a).sin())
}

fn frame(i: usize, n: usize) -> FrameRays {
    let (o, yaw) = camera(i, n);
    let dirs = camera_rays(yaw);
    let mut fr = FrameRays {
        pixels: RaySet::from_origin(o),
        keypoints: RaySet::from_origin(o),
    };
    for (k, d) in dirs.iter().enumerate() {
        let t = ROOM.cast(o, *d);
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        // A few pixels without depth, as real sensors have.
        fr.pixels.push(*d, if k % 17 == 3 { 0.0 } else { t });
        fr.pixels.push_colour(colour_at(p));
        fr.pixels.contexts.extend_stored(feature_at(p, CTX, 0.3));
        // Every third pixel is a "keypoint".
        if k % 3 == 0 {
            fr.keypoints.push(*d, t);
            fr.keypoints.push_descriptor(&feature_at(p, DESC, 0.0));
            fr.keypoints.contexts.extend_stored(feature_at(p, CTX, 0.3));
        }
    }
    fr
}

fn bounds() -> Aabb {
    ROOM.bounds(0.1).unwrap()
}

const N_TRAIN: usize = 16;

fn data() -> TrainingData {
    let frames = (0..N_TRAIN).map(|i| frame(i, N_TRAIN)).collect();
    TrainingData::new(frames, bounds(), DESC, CTX).unwrap()
}

fn small_field_config(data: &TrainingData) -> FieldConfig {
    let mut c = default_field_config(data);
    let grid = HashGridConfig {
        levels: 8,
        log2_table_size: 12,
        base_resolution: 8,
        finest_cell_size: 0.08,
        init_range: 1e-4,
    };
    c.geo_grid = grid.clone();
    c.sem_grid = grid;
    c.desc_hidden = 32;
    c.ctx_hidden = 16;
    c
}

fn small_train_config(data: &TrainingData, tr: f32, iterations: u64) -> TrainConfig {
    let mut t = TrainConfig::for_data(data, tr).with_iterations(iterations);
    t.rays_per_batch = 256;
    t.keypoints_per_batch = 48;
    t.context_rays_per_batch = 64;
    t.sampling.n_stratified = 16;
    t.seed = 7;
    t
}

const ITERS: u64 = 500;

/// One trained field shared by the tests that only read it.
fn trained() -> &'static (NeuralField, StepTerms) {
    static CELL: OnceLock<(NeuralField, StepTerms)> = OnceLock::new();
    CELL.get_or_init(|| {
        let data = data();
        let fc = small_field_config(&data);
        let tc = small_train_config(&data, fc.truncation, ITERS);
        let field = NeuralField::new(fc, *data.bounds(), 1).unwrap();
        let mut t = Trainer::new(field, tc).unwrap();
        let mut reports = 0;
        let last = t
            .train(&data, 100, None, |p| {
                assert!(p.iteration <= p.total);
                reports += 1;
            })
            .unwrap();
        assert_eq!(reports, 5);
        (t.into_field(), last)
    })
}

/// Held-out views between the training ones: `(origins, directions, depths, descriptors)`.
type Views = (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<f32>, Vec<f32>);

fn held_out() -> Views {
    let (mut o, mut d, mut t, mut g) = (vec![], vec![], vec![], vec![]);
    for i in 0..3 {
        // Half-way between training cameras.
        let (c, yaw) = camera(2 * (5 * i + 2) + 1, 2 * N_TRAIN);
        for dir in camera_rays(yaw) {
            let depth = ROOM.cast(c, dir);
            let p = [
                c[0] + depth * dir[0],
                c[1] + depth * dir[1],
                c[2] + depth * dir[2],
            ];
            o.push(c);
            d.push(dir);
            t.push(depth);
            g.extend(feature_at(p, DESC, 0.0));
        }
    }
    (o, d, t, g)
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    let nb = b.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (na * nb).max(1e-12)
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

#[test]
fn training_learns_depth_and_descriptors_of_held_out_views() {
    let (field, last) = trained();
    assert!(last.total.is_finite());
    let (o, d, depth, desc) = held_out();
    let opts = RenderOptions::for_field(field, 0.05, 4.5);
    let r = field.render_rays(&o, &d, &opts).unwrap();
    let hits = r.hit.iter().filter(|h| **h).count();
    assert!(
        hits as f32 > 0.95 * o.len() as f32,
        "{hits} of {} rays hit",
        o.len()
    );
    let errs: Vec<f32> = (0..o.len())
        .filter(|&i| r.hit[i])
        .map(|i| (r.depth[i] - depth[i]).abs())
        .collect();
    let med = median(errs.clone());
    let cos: Vec<f32> = (0..o.len())
        .filter(|&i| r.hit[i])
        .map(|i| {
            cosine(
                &r.descriptor[i * DESC..(i + 1) * DESC],
                &desc[i * DESC..(i + 1) * DESC],
            )
        })
        .collect();
    let mean_cos = cos.iter().sum::<f32>() / cos.len() as f32;
    eprintln!(
        "held-out: median depth error {:.2} cm, 90th pct {:.2} cm, mean descriptor cosine {:.3}",
        100.0 * med,
        100.0 * {
            let mut e = errs.clone();
            e.sort_by(f32::total_cmp);
            e[e.len() * 9 / 10]
        },
        mean_cos
    );
    assert!(med < 0.02, "median held-out depth error {med} m");
    assert!(mean_cos > 0.8, "mean descriptor cosine {mean_cos}");
}

#[test]
fn f16_parameters_render_the_same_depth() {
    let (field, _) = trained();
    let tensors: Vec<(String, Vec<f32>)> = field
        .tensors()
        .into_iter()
        .map(|(n, t)| {
            (
                n.to_string(),
                t.iter().map(|v| half::f16::from_f32(*v).to_f32()).collect(),
            )
        })
        .collect();
    let back = NeuralField::from_tensors(field.config().clone(), *field.bounds(), tensors).unwrap();
    let (o, d, _, _) = held_out();
    let opts = RenderOptions::for_field(field, 0.05, 4.5);
    let a = field.render_rays(&o, &d, &opts).unwrap();
    let b = back.render_rays(&o, &d, &opts).unwrap();
    let diffs: Vec<f32> = (0..o.len())
        .filter(|&i| a.hit[i] && b.hit[i])
        .map(|i| (a.depth[i] - b.depth[i]).abs())
        .collect();
    assert!(diffs.len() as f32 > 0.95 * o.len() as f32);
    let med = median(diffs.clone());
    assert!(med < 2e-3, "median depth change after f16 {med} m");
}

fn tiny_run(iterations: u64) -> (TrainingData, Trainer) {
    let data = data();
    let fc = small_field_config(&data);
    let mut tc = small_train_config(&data, fc.truncation, 20);
    tc.rays_per_batch = 64;
    tc.iterations = iterations;
    let field = NeuralField::new(fc, *data.bounds(), 1).unwrap();
    (data, Trainer::new(field, tc).unwrap())
}

#[test]
fn resumed_training_matches_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("field.ckpt");
    let (data, mut a) = tiny_run(6);
    a.train(&data, 1, Some((&ckpt, 3)), |_| {}).unwrap();
    let (_, mut b) = tiny_run(6);
    for _ in 0..3 {
        b.step(&data).unwrap();
    }
    // The checkpoint written at iteration 3 resumes to the same end state.
    let mut c = Trainer::resume(&ckpt).unwrap();
    assert_eq!(c.iteration(), 3);
    assert_eq!(c.field().blocks(), b.field().blocks());
    c.train(&data, 10, None, |_| {}).unwrap();
    assert_eq!(c.field().blocks(), a.field().blocks());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(leftovers.len(), 1, "temporary files left behind");
}

#[test]
fn bad_checkpoints_are_refused_with_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("field.ckpt");
    let (data, mut t) = tiny_run(1);
    t.step(&data).unwrap();
    t.save_checkpoint(&path).unwrap();
    let good = std::fs::read(&path).unwrap();

    let mut other = good.clone();
    other[8..12].copy_from_slice(&(CHECKPOINT_VERSION + 1).to_le_bytes());
    std::fs::write(&path, &other).unwrap();
    let e = Trainer::resume(&path).err().unwrap().to_string();
    assert!(e.contains("version") && e.contains("field.ckpt"), "{e}");

    let mut corrupt = good.clone();
    let mid = corrupt.len() / 2;
    corrupt[mid] ^= 0x40;
    std::fs::write(&path, &corrupt).unwrap();
    let e = Trainer::resume(&path).err().unwrap().to_string();
    assert!(e.contains("checksum"), "{e}");

    std::fs::write(&path, &good[..good.len() - 100]).unwrap();
    assert!(Trainer::resume(&path).is_err());

    std::fs::write(&path, b"P6\n2 2\n255\n............").unwrap();
    let e = Trainer::resume(&path).err().unwrap().to_string();
    assert!(e.contains("magic"), "{e}");

    let e = Trainer::resume(&dir.path().join("missing.ckpt"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("missing.ckpt"), "{e}");
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let (data, mut a) = tiny_run(3);
    let (_, mut b) = tiny_run(3);
    a.train(&data, 10, None, |_| {}).unwrap();
    b.train(&data, 10, None, |_| {}).unwrap();
    assert_eq!(a.field().blocks(), b.field().blocks());
}

#[test]
fn bad_training_data_is_refused() {
    let b = bounds();
    let mut f = frame(0, 4);
    f.pixels.depths.iter_mut().for_each(|d| *d = 0.0);
    f.keypoints.depths.iter_mut().for_each(|d| *d = 0.0);
    let e = TrainingData::new(vec![f], b, DESC, CTX)
        .unwrap_err()
        .to_string();
    assert!(e.contains("valid depth"), "{e}");

    let mut f = frame(0, 4);
    let RayDirections::Stored(d) = &mut f.pixels.directions else {
        panic!("the test scene stores its directions");
    };
    d[5] = [0.0, 0.0, 2.0];
    let e = TrainingData::new(vec![f], b, DESC, CTX)
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame 0 pixels") && e.contains("ray 5"), "{e}");

    let mut f = frame(0, 4);
    f.pixels.depths[2] = f32::NAN;
    assert!(TrainingData::new(vec![f], b, DESC, CTX).is_err());

    let mut f = frame(0, 4);
    f.keypoints.descriptors.pop();
    assert!(TrainingData::new(vec![f], b, DESC, CTX).is_err());

    let empty = Aabb {
        min: [0.0; 3],
        max: [0.0; 3],
    };
    assert!(TrainingData::new(vec![frame(0, 4)], empty, DESC, CTX).is_err());

    // Data with other feature dimensions than the field's.
    let data = TrainingData::new(vec![frame(0, 4)], b, DESC, CTX).unwrap();
    let fc = small_field_config(&data);
    let mut fc2 = fc.clone();
    fc2.desc_dim = DESC + 2;
    let field = NeuralField::new(fc2, b, 0).unwrap();
    let mut t = Trainer::new(field, small_train_config(&data, fc.truncation, 2)).unwrap();
    let e = t.step(&data).unwrap_err().to_string();
    assert!(e.contains("feature dimensions"), "{e}");
}

#[test]
fn mesh_lies_on_the_surface_and_writes_a_valid_ply() {
    let (field, _) = trained();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scene.ply");
    let mesh = crate::mesh::write_ply(field, 0.05, &path).unwrap();
    assert!(
        mesh.triangles.len() > 1000,
        "{} triangles",
        mesh.triangles.len()
    );
    assert_eq!(mesh.colours.len(), mesh.vertices.len());
    // Most vertices lie on the true surface; unobserved space behind the walls may add some.
    let near = mesh
        .vertices
        .iter()
        .filter(|v| ROOM.sdf(**v).abs() < 0.02)
        .count();
    assert!(
        near as f32 > 0.6 * mesh.vertices.len() as f32,
        "{near} of {} vertices near the surface",
        mesh.vertices.len()
    );
    // The visible part of the sphere is meshed.
    let on_sphere = mesh
        .vertices
        .iter()
        .filter(|v| SPHERE.sdf(**v).abs() < 0.02)
        .count();
    assert!(on_sphere > 200, "{on_sphere} vertices on the sphere");
    let bytes = std::fs::read(&path).unwrap();
    let text = String::from_utf8_lossy(&bytes[..300.min(bytes.len())]).to_string();
    assert!(text.starts_with("ply\nformat binary_little_endian 1.0\n"));
    assert!(text.contains(&format!("element vertex {}\n", mesh.vertices.len())));
    let header_len = text.find("end_header\n").unwrap() + "end_header\n".len();
    assert_eq!(
        bytes.len(),
        header_len + 15 * mesh.vertices.len() + 13 * mesh.triangles.len()
    );
    assert!(mesh
        .triangles
        .iter()
        .flatten()
        .all(|&i| (i as usize) < mesh.vertices.len()));
    assert!(crate::mesh::extract(field, 0.0).is_err());
    assert!(crate::mesh::extract(field, 1e-5).is_err());
}

/// A context image that is a table: pixel (u, _) holds row u.
struct Table {
    rows: Vec<f32>,
    dim: usize,
}

impl ContextImage for Table {
    fn dim(&self) -> usize {
        self.dim
    }
    fn sample(&self, u: f64, _v: f64, out: &mut [f32]) {
        let i = u as usize;
        out.copy_from_slice(&self.rows[i * self.dim..(i + 1) * self.dim]);
    }
    fn all_finite(&self) -> bool {
        self.rows.iter().all(|x| x.is_finite())
    }
}

/// The same targets, read from an image when a ray is drawn instead of stored per ray.
fn sampled(set: &mut RaySet) {
    let ContextTargets::Stored(rows) = std::mem::take(&mut set.contexts) else {
        panic!("the test scene stores its contexts");
    };
    let pixels = (0..set.len()).map(|i| [i as f32, 0.0]).collect();
    set.contexts = ContextTargets::Sampled {
        image: std::sync::Arc::new(Table { rows, dim: CTX }),
        pixels,
    };
}

#[test]
fn context_targets_sampled_at_draw_time_train_exactly_like_stored_ones() {
    let (stored, mut a) = tiny_run(4);
    let mut frames = stored.frames().to_vec();
    for f in &mut frames {
        sampled(&mut f.pixels);
        sampled(&mut f.keypoints);
    }
    let lazy = TrainingData::new(frames, bounds(), DESC, CTX).unwrap();
    let (_, mut b) = tiny_run(4);
    for _ in 0..4 {
        let (ta, tb) = (a.step(&stored).unwrap(), b.step(&lazy).unwrap());
        assert_eq!(ta.context.total, tb.context.total);
        assert!(ta.context.total > 0.0, "the batches train the context");
        assert_eq!(ta.keypoints.total, tb.keypoints.total);
    }
    assert_eq!(a.field().blocks(), b.field().blocks());

    // A sampled set is validated like a stored one.
    let mut bad = stored.frames()[0].clone();
    sampled(&mut bad.pixels);
    if let ContextTargets::Sampled { pixels, .. } = &mut bad.pixels.contexts {
        pixels.pop();
    }
    let err = TrainingData::new(vec![bad], bounds(), DESC, CTX).unwrap_err();
    assert!(err.to_string().contains("context pixels"), "{err}");
}

/// A camera that is a table: pixel i is ray i of a stored list.
struct DirectionTable(Vec<[f32; 3]>);

impl RayCamera for DirectionTable {
    fn direction(&self, pixel: u32) -> [f32; 3] {
        self.0[pixel as usize]
    }
}

/// The same rays, their directions drawn through a camera's pixels instead of stored.
fn through_camera(set: &RaySet) -> RaySet {
    let RayDirections::Stored(dirs) = &set.directions else {
        panic!("the test scene stores its directions");
    };
    RaySet {
        directions: RayDirections::Through {
            camera: Arc::new(DirectionTable(dirs.clone())),
            pixels: (0..dirs.len() as u32).collect(),
        },
        ..set.clone()
    }
}

#[test]
fn directions_through_a_camera_train_exactly_like_stored_ones() {
    let (stored, mut a) = tiny_run(4);
    let mut frames = stored.frames().to_vec();
    for f in &mut frames {
        f.pixels = through_camera(&f.pixels);
        f.keypoints = through_camera(&f.keypoints);
    }
    let s = &frames[0].pixels;
    assert!(s.heap_bytes() < stored.frames()[0].pixels.heap_bytes());
    assert_eq!(s.direction(7), stored.frames()[0].pixels.direction(7));
    let lazy = TrainingData::new(frames.clone(), bounds(), DESC, CTX).unwrap();
    let (_, mut b) = tiny_run(4);
    for _ in 0..4 {
        let (ta, tb) = (a.step(&stored).unwrap(), b.step(&lazy).unwrap());
        assert_eq!(ta.geometry.total, tb.geometry.total);
        assert_eq!(ta.keypoints.total, tb.keypoints.total);
    }
    assert_eq!(a.field().blocks(), b.field().blocks());

    // A camera's rays are validated like stored ones: one that is not a unit vector is named.
    let mut bad = frames[0].clone();
    if let RayDirections::Through { camera, pixels } = &mut bad.pixels.directions {
        let mut dirs: Vec<[f32; 3]> = pixels.iter().map(|&p| camera.direction(p)).collect();
        dirs[9] = [0.0, 2.0, 0.0];
        *camera = Arc::new(DirectionTable(dirs));
    }
    let err = TrainingData::new(vec![bad], bounds(), DESC, CTX).unwrap_err();
    assert!(
        err.to_string().contains("ray 9 direction has norm 2"),
        "{err}"
    );
}

#[test]
fn the_checksum_fed_in_pieces_is_the_checksum_of_the_whole() {
    let bytes: Vec<u8> = (0..1000u32).map(|i| (i * 7919 % 251) as u8).collect();
    let whole = checksum(&bytes);
    for cuts in [
        vec![],
        vec![3],
        vec![1, 2, 3, 4, 13],
        vec![8, 16, 999],
        vec![500, 501, 502],
    ] {
        let mut c = Checksum::new();
        let mut start = 0;
        for &cut in cuts.iter().chain([&bytes.len()]) {
            c.update(&bytes[start..cut]);
            start = cut;
        }
        assert_eq!(c.finish(), whole, "cut at {cuts:?}");
    }
    // A changed byte changes it.
    let mut other = bytes.clone();
    other[997] ^= 1;
    assert_ne!(checksum(&other), whole);
}
