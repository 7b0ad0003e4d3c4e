//! The synthetic scene: exact depth (reprojection under 1 mm), colour in the colour camera,
//! determinism, trajectories, and the round trip through the own-data format on disk.

mod common;

use nalgebra::{Point2, Point3};
use neuraloc_data::synth::default_intrinsics;
use neuraloc_data::{open, Dataset, Format, SynthConfig, SyntheticScene};

#[test]
fn depth_reprojects_exactly() {
    let scene = SyntheticScene::new(SynthConfig::small(7)).unwrap();
    let m = scene.mapping();
    for (a, b) in [(0, 1), (5, 6), (10, 12)] {
        let fa = scene.load(&m[a]).unwrap();
        let fb = scene.load(&m[b]).unwrap();
        let (median, n) = common::median_reprojection_disagreement(&fa, &fb, 1);
        assert!(n > 2000, "{a}->{b}: only {n} pixels compared");
        assert!(median < 1e-3, "{a}->{b}: median {median} m");
    }
    // A query against its neighbouring mapping view.
    let fq = scene.load(&scene.query()[0]).unwrap();
    let f0 = scene.load(&m[0]).unwrap();
    let (median, n) = common::median_reprojection_disagreement(&fq, &f0, 1);
    assert!(n > 1000 && median < 1e-3, "query: {median} m over {n}");
}

#[test]
fn depth_is_the_analytic_surface() {
    let scene = SyntheticScene::new(SynthConfig::small(3)).unwrap();
    let f = scene.load(&scene.mapping()[2]).unwrap();
    assert!(
        f.depth.iter().all(|&z| z > 0.0),
        "a closed room has depth everywhere"
    );
    for (u, v) in [(0, 0), (80, 60), (159, 119), (13, 101)] {
        let p = f.world_point(u, v).unwrap();
        assert!(scene.room().signed_distance(&p).abs() < 1e-5);
    }
    // Cameras are in free space, clear of every surface.
    for info in scene.mapping().iter().chain(scene.query()) {
        assert!(
            scene.room().signed_distance(&info.centre()) > 0.25,
            "{}",
            info.name
        );
    }
}

#[test]
fn same_seed_same_scene_other_seed_other_scene() {
    let a = SyntheticScene::new(SynthConfig::small(11).with_frames(4, 2)).unwrap();
    let b = SyntheticScene::new(SynthConfig::small(11).with_frames(4, 2)).unwrap();
    let c = SyntheticScene::new(SynthConfig::small(12).with_frames(4, 2)).unwrap();
    assert_eq!(a.room(), b.room());
    assert_ne!(a.room(), c.room());
    let fa = a.load(&a.query()[1]).unwrap();
    let fb = b.load(&b.query()[1]).unwrap();
    assert_eq!(fa.colour, fb.colour);
    assert_eq!(fa.depth, fb.depth);
    assert_eq!(a.mapping()[3].pose, b.mapping()[3].pose);
}

#[test]
fn textures_are_rich() {
    let scene = SyntheticScene::new(SynthConfig::small(5).with_frames(4, 2)).unwrap();
    let img = scene.load_colour(&scene.mapping()[0]).unwrap();
    // Strong local gradients all over the image, not a flat wall: count 8x8 tiles with
    // contrast.
    let mut textured = 0;
    let mut tiles = 0;
    for ty in 0..15 {
        for tx in 0..20 {
            let mut lo = 255u8;
            let mut hi = 0u8;
            for y in 0..8 {
                for x in 0..8 {
                    let p = img.get_pixel(tx * 8 + x, ty * 8 + y);
                    let l = ((p[0] as u32 + p[1] as u32 + p[2] as u32) / 3) as u8;
                    lo = lo.min(l);
                    hi = hi.max(l);
                }
            }
            tiles += 1;
            if hi - lo > 25 {
                textured += 1;
            }
        }
    }
    assert!(
        textured * 10 > tiles * 6,
        "{textured} of {tiles} tiles have contrast"
    );
}

#[test]
fn queries_lie_between_mapping_views() {
    let scene = SyntheticScene::new(SynthConfig::small(9)).unwrap();
    for q in scene.query() {
        let nearest = scene
            .mapping()
            .iter()
            .map(|m| (m.centre() - q.centre()).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(nearest > 1e-3, "{} duplicates a mapping view", q.name);
        assert!(nearest < 0.8, "{} is {nearest} m from the map", q.name);
    }
}

#[test]
fn colour_lives_in_the_colour_camera() {
    // Colour camera: another resolution and focal length than the depth camera.
    let k_colour = default_intrinsics(200, 150);
    let k_colour = neuraloc_geometry::Intrinsics {
        fx: k_colour.fx * 1.2,
        fy: k_colour.fy * 1.2,
        ..k_colour
    };
    let mut config = SynthConfig::small(21)
        .with_frames(3, 1)
        .with_colour_camera(k_colour);
    config.supersampling = 1;
    let scene = SyntheticScene::new(config).unwrap();
    let f = scene.load(&scene.mapping()[1]).unwrap();
    assert_eq!(f.colour.dimensions(), (200, 150));
    assert_eq!(f.depth.len(), 160 * 120);
    // A depth pixel's world point, projected with the colour camera, shows that point's texture.
    let mismatch = |k: &neuraloc_geometry::Intrinsics| {
        let mut total = 0.0;
        let mut n = 0;
        for v in (4..116).step_by(7) {
            for u in (4..156).step_by(7) {
                let p = f.world_point(u, v).unwrap();
                let pc = f.info.pose.inverse() * p;
                let px = k.project(&pc).unwrap();
                if !f.info.k_colour.contains(&px) {
                    continue;
                }
                let c = f.colour.get_pixel(px.x.round() as u32, px.y.round() as u32);
                let origin = Point3::from(f.info.pose.translation.vector);
                let dir = (p - origin).normalize();
                let hit = scene.room().raycast(&origin, &dir, 0.0).unwrap();
                let truth = scene.surface_colour(&hit);
                total += (0..3)
                    .map(|i| (c[i] as f64 - truth[i] as f64 * 255.0).abs())
                    .sum::<f64>();
                n += 1;
            }
        }
        total / n as f64
    };
    let right = mismatch(&f.info.k_colour);
    let wrong = mismatch(&f.info.k_depth);
    assert!(
        right < 0.25 * wrong,
        "colour K: {right:.1}, depth K: {wrong:.1}"
    );
    let _ = Point2::new(0.0, 0.0);
}

#[test]
fn written_scene_reads_back_as_own_data() {
    let dir = tempfile::tempdir().unwrap();
    let k_colour = default_intrinsics(96, 72);
    let config = SynthConfig::new(4, 64, 48)
        .with_frames(3, 2)
        .with_colour_camera(k_colour);
    let scene = SyntheticScene::new(config).unwrap();
    scene.write(dir.path()).unwrap();
    let ds = open(dir.path(), None, None).unwrap();
    assert_eq!(ds.format(), Format::Own);
    assert_eq!((ds.mapping().len(), ds.query().len()), (3, 2));
    for (disk, mem) in ds
        .mapping()
        .iter()
        .chain(ds.query())
        .zip(scene.mapping().iter().chain(scene.query()))
    {
        assert_eq!(disk.name, mem.name);
        assert_eq!(disk.k_colour, mem.k_colour);
        assert_eq!(disk.k_depth, mem.k_depth);
        assert!(
            (disk.pose.to_homogeneous() - mem.pose.to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        let a = ds.load(disk).unwrap();
        let b = scene.load(mem).unwrap();
        assert_eq!(a.colour, b.colour);
        let worst = a
            .depth
            .iter()
            .zip(&b.depth)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(worst <= 0.5 / 5000.0 + 1e-6, "depth quantisation {worst}");
    }
}

#[test]
fn derived_bounds_and_depth_range_fit_the_room() {
    let scene = SyntheticScene::new(SynthConfig::small(2).with_frames(12, 4)).unwrap();
    let stats = neuraloc_data::stats::dataset_stats(&scene, Default::default()).unwrap();
    let room = scene.room().bounds;
    for a in 0..3 {
        let size = room.max[a] - room.min[a];
        assert!(
            (stats.bounds.min[a] - room.min[a]).abs() < 0.1 * size,
            "axis {a}: {stats:?}"
        );
        assert!(
            (stats.bounds.max[a] - room.max[a]).abs() < 0.1 * size,
            "axis {a}: {stats:?}"
        );
    }
    assert!(stats.depth.min > 0.2 && stats.depth.max < 8.0 && stats.depth.valid_fraction == 1.0);
    assert!(stats.trajectory_length > 3.0, "{}", stats.trajectory_length);
}

#[test]
fn displaced_depth_camera() {
    // A Kinect-like 2.5 cm baseline with a slight rotation, and a different colour camera.
    let t_colour_depth = nalgebra::Isometry3::new(
        nalgebra::Vector3::new(0.025, 0.002, 0.0),
        nalgebra::Vector3::new(0.0, 0.01, 0.0),
    );
    let config = SynthConfig::small(8)
        .with_frames(6, 2)
        .with_colour_camera(default_intrinsics(120, 90))
        .with_extrinsic(t_colour_depth);
    let scene = SyntheticScene::new(config).unwrap();
    let a = scene.load(&scene.mapping()[0]).unwrap();
    let b = scene.load(&scene.mapping()[1]).unwrap();
    let (median, n) = common::median_reprojection_disagreement(&a, &b, 1);
    assert!(n > 2000 && median < 1e-3, "{median} over {n}");
    // Depth points are surface points seen from the depth camera's own centre.
    let centre = Point3::from(a.info.pose_depth().translation.vector);
    let p = a.world_point(80, 60).unwrap();
    let hit = scene
        .room()
        .raycast(&centre, &(p - centre).normalize(), 0.0)
        .unwrap();
    assert!((hit.point - p).norm() < 1e-5);
    // The extrinsic survives the own-data round trip.
    let dir = tempfile::tempdir().unwrap();
    scene.write(dir.path()).unwrap();
    let ds = open(dir.path(), None, None).unwrap();
    let info = &ds.mapping()[0];
    assert!(
        (info.t_colour_depth.to_homogeneous() - t_colour_depth.to_homogeneous())
            .abs()
            .max()
            < 1e-9
    );
    assert_eq!(info.k_colour.width, 120);
}
