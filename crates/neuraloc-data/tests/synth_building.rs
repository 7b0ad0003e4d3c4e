//! The synthetic building: its exact geometry (ray casting against the signed distance and
//! against the solid boxes, walls between rooms, doors to the corridor), the camera walk, the
//! near-duplicate rooms, determinism, the depth sensor model and the written dataset.
//! Tiny images and few frames: these run in seconds.

use nalgebra::{Point2, Point3, Vector3};
use neuraloc_data::synth::{
    Aabb, BuildingConfig, BuildingMetadata, DepthNoise, SceneGeometry, Side, Space,
    SyntheticBuilding, CORRIDOR_METRES_PER_VIEW, METADATA_FILE,
};
use neuraloc_data::{open, DataError, Dataset, Format, Role};

/// The single room's camera rules, which the building's walk keeps (metres).
const CLEARANCE: f64 = 0.3;
const MIN_VIEW_DISTANCE: f64 = 0.8;

fn building(seed: u64, rooms: usize, per_room: usize) -> SyntheticBuilding {
    SyntheticBuilding::new(
        BuildingConfig::new(seed, rooms, 64, 48).with_frames_per_room(per_room, per_room / 2),
    )
    .unwrap()
}

/// The first solid box a ray enters, by testing every box (slab method).
fn brute_force_hit(solids: &[Aabb], o: &Point3<f64>, d: &Vector3<f64>) -> Option<f64> {
    solids
        .iter()
        .filter_map(|b| {
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            for a in 0..3 {
                if d[a] == 0.0 {
                    if o[a] < b.min[a] || o[a] > b.max[a] {
                        return None;
                    }
                    continue;
                }
                let (p, q) = ((b.min[a] - o[a]) / d[a], (b.max[a] - o[a]) / d[a]);
                t0 = t0.max(p.min(q));
                t1 = t1.min(p.max(q));
            }
            (t0 <= t1 && t0 > 0.0).then_some(t0)
        })
        .min_by(f64::total_cmp)
}

/// Directions spread over the sphere (a spiral), some exactly horizontal.
fn directions(n: usize) -> Vec<Vector3<f64>> {
    (0..n)
        .map(|i| {
            let a = i as f64 * 2.399963;
            let z = if i % 5 == 0 {
                0.0
            } else {
                1.0 - 2.0 * (i as f64 + 0.5) / n as f64
            };
            let r = (1.0 - z * z).sqrt();
            Vector3::new(r * a.cos(), r * a.sin(), z)
        })
        .collect()
}

#[test]
fn raycast_agrees_with_signed_distance_and_the_solid_boxes() {
    let scene = building(5, 3, 4);
    let b = scene.building();
    let origins: Vec<Point3<f64>> = scene
        .mapping()
        .iter()
        .chain(scene.query())
        .map(|f| f.centre())
        .collect();
    let mut through_doors = 0;
    for o in &origins {
        for d in directions(150) {
            let hit = b
                .raycast(o, &d, 0.0)
                .expect("a closed building: every ray hits");
            assert!(b.signed_distance(&hit.point).abs() < 1e-9, "{hit:?}");
            // Free all along the ray before the hit, never farther from a surface than the hit.
            for k in 0..20 {
                let t = hit.t * k as f64 / 20.0;
                let s = b.signed_distance(&(o + d * t));
                assert!(
                    s > 0.0 && s <= hit.t - t + 1e-9,
                    "t {t} of {}: sdf {s}",
                    hit.t
                );
            }
            let brute = brute_force_hit(b.solids(), o, &d).unwrap();
            assert!((brute - hit.t).abs() < 1e-9, "{brute} vs {}", hit.t);
            // The normal faces the ray.
            assert!(hit.normal.dot(&d) < 0.0);
            if b.room_at(o) != b.room_at(&hit.point) {
                through_doors += 1;
            }
        }
    }
    assert!(through_doors > 0, "no view sees out of its room");
}

#[test]
fn walls_separate_rooms_and_doors_join_them_to_the_corridor() {
    let scene = building(11, 6, 2);
    let b = scene.building();
    let north: Vec<_> = b
        .rooms
        .iter()
        .filter(|r| r.plan.side == Side::North)
        .collect();
    let south: Vec<_> = b
        .rooms
        .iter()
        .filter(|r| r.plan.side == Side::South)
        .collect();
    assert_eq!((north.len(), south.len()), (3, 3));
    let eye_height = 2.3; // above the furniture (at most 2 m), below every ceiling
    for pair in north.windows(2) {
        let (a, next) = (pair[0], pair[1]);
        // From room a's centre toward the next room's centre: a partition wall in between.
        let o = Point3::new(a.origin[0], a.origin[1], eye_height);
        let target = Point3::new(next.origin[0], next.origin[1], eye_height);
        let hit = b.raycast(&o, &(target - o).normalize(), 0.0).unwrap();
        assert!(hit.point.x <= a.bounds.max[0] + 1e-9, "{hit:?}");
        assert_eq!(b.room_at(&(hit.point + hit.normal * 1e-6)), Some(a.id));
    }
    for r in &north {
        // Across the corridor beside the door: the room's wall stops the ray.
        let beside = if r.door.min[0] - r.bounds.min[0] > 0.3 {
            r.door.min[0] - 0.15
        } else {
            r.door.max[0] + 0.15
        };
        let o = Point3::new(beside, r.bounds.min[1] + 0.5, 1.0);
        let hit = b.raycast(&o, &Vector3::new(0.0, -1.0, 0.0), 0.0).unwrap();
        assert!((hit.point.y - r.bounds.min[1]).abs() < 1e-9, "{hit:?}");
        // Through the door: the ray reaches the corridor (and beyond it, the far wall or a
        // south room through its door).
        let door_x = 0.5 * (r.door.min[0] + r.door.max[0]);
        let o = Point3::new(door_x, r.bounds.min[1] + 0.5, 1.0);
        let hit = b.raycast(&o, &Vector3::new(0.0, -1.0, 0.0), 0.0).unwrap();
        assert!(hit.point.y <= b.corridor.min[1] + 1e-9, "{hit:?}");
        // And back: from the corridor through the door into the room.
        let o = Point3::new(door_x, 0.0, 1.0);
        let hit = b.raycast(&o, &Vector3::new(0.0, 1.0, 0.0), 0.0).unwrap();
        assert!(hit.point.y > r.bounds.min[1], "{hit:?}");
        assert_eq!(b.room_at(&(hit.point + hit.normal * 1e-6)), Some(r.id));
        assert!(b.room_at(&o).is_none() && b.in_corridor(&o));
    }
    // A wall hit belongs to the space it faces.
    let o = Point3::new(1.0, 0.0, 1.2);
    let hit = b.raycast(&o, &Vector3::new(0.0, 0.0, 1.0), 0.0).unwrap();
    assert_eq!(b.surface_space(hit.surface), (Space::Corridor, 5));
    assert!((hit.t - (b.corridor.max[2] - 1.2)).abs() < 1e-12);
}

#[test]
fn cameras_keep_clearance_and_sit_in_the_room_their_metadata_names() {
    let scene = building(2, 4, 6);
    let b = scene.building();
    let meta = scene.metadata();
    let frames: Vec<_> = scene.mapping().iter().chain(scene.query()).collect();
    assert_eq!(meta.frames.len(), frames.len());
    for (f, record) in frames.iter().zip(&meta.frames) {
        assert_eq!(f.name, record.name);
        assert_eq!(f.role, record.role);
        assert_eq!(scene.room_of(f), record.room);
        let c = f.centre();
        assert!(b.is_free(&c, CLEARANCE - 1e-9), "{} at {c}", f.name);
        assert_eq!(b.room_at(&c), record.room, "{}", f.name);
        if record.room.is_none() {
            assert!(b.in_corridor(&c), "{}", f.name);
        }
        let axis = f.pose.rotation * Vector3::z();
        let ahead = b.raycast(&c, &axis, 0.0).unwrap();
        assert!(
            ahead.t >= MIN_VIEW_DISTANCE,
            "{} looks at a wall {} m away",
            f.name,
            ahead.t
        );
    }
    for r in 0..4 {
        let count = |role: Role| {
            meta.frames
                .iter()
                .filter(|f| f.role == role && f.room == Some(r))
                .count()
        };
        assert_eq!((count(Role::Mapping), count(Role::Query)), (6, 3));
    }
    // A corridor view every 0.75 m of the stretch cameras may stand in, a query for every
    // other room.
    let corridor = |role: Role| {
        meta.frames
            .iter()
            .filter(|f| f.role == role && f.room.is_none())
            .count()
    };
    let stretch = b.corridor.max[0] - b.corridor.min[0] - 2.0 * (CLEARANCE + 0.3);
    assert_eq!(
        corridor(Role::Mapping),
        (stretch / CORRIDOR_METRES_PER_VIEW).ceil() as usize
    );
    assert_eq!(corridor(Role::Query), 3);
    // Every corridor query has a mapping view within 0.6 m looking its way (optical axes
    // within 45 degrees): seen from farther, the near walls change scale too much to match.
    for q in scene.query().iter().filter(|q| scene.room_of(q).is_none()) {
        let axis = |f: &neuraloc_data::FrameInfo| f.pose.rotation * Vector3::z();
        let near_alike = scene.mapping().iter().any(|m| {
            scene.room_of(m).is_none()
                && (m.centre() - q.centre()).norm() < 0.6
                && axis(m).dot(&axis(q)) > 45f64.to_radians().cos()
        });
        assert!(
            near_alike,
            "{}: no mapping view near it looks its way",
            q.name
        );
    }
    // Queries overlap the map but do not repeat it.
    for q in scene.query() {
        let nearest = scene
            .mapping()
            .iter()
            .filter(|m| scene.room_of(m) == scene.room_of(q))
            .map(|m| (m.centre() - q.centre()).norm())
            .fold(f64::INFINITY, f64::min);
        let limit = if scene.room_of(q).is_some() { 1.2 } else { 2.5 };
        assert!(nearest > 1e-3 && nearest < limit, "{}: {nearest} m", q.name);
    }
}

#[test]
fn duplicated_rooms_have_the_same_layout_and_walls_and_furniture_of_their_own() {
    let mut pairs = 0;
    for seed in [1, 8] {
        let scene = building(seed, 5, 2);
        let b = scene.building();
        let meta = scene.metadata();
        let duplicates = meta.duplicates();
        assert_eq!(duplicates.len(), 1, "seed {seed}");
        for (o, c) in duplicates {
            pairs += 1;
            let (orig, copy) = (&b.rooms[o], &b.rooms[c]);
            assert_eq!(meta.rooms[c].duplicate_of, Some(o));
            assert_eq!(orig.plan.side, copy.plan.side);
            assert_eq!(orig.plan.furniture, copy.plan.furniture);
            assert_eq!(orig.plan.half_extent, copy.plan.half_extent);
            assert_eq!(orig.plan.door_offset, copy.plan.door_offset);
            assert_eq!(orig.plan.style_seed, copy.plan.style_seed);
            let relative = |r: &neuraloc_data::synth::BuildingRoom, x: &Aabb| -> Vec<f64> {
                (0..3)
                    .flat_map(|a| [x.min[a] - r.origin[a], x.max[a] - r.origin[a]])
                    .collect()
            };
            for (x, y) in [(orig.bounds, copy.bounds), (orig.door, copy.door)] {
                for (p, q) in relative(orig, &x).iter().zip(relative(copy, &y)) {
                    assert!((p - q).abs() < 1e-9);
                }
            }
            // The same view in both rooms shows the same walls, floor and ceiling and the
            // same furniture boxes textured differently (looking away from the door, so that
            // the corridor does not show).
            let info = scene.mapping()[0].clone();
            let k = info.k_colour;
            let look = |r: &neuraloc_data::synth::BuildingRoom| {
                let away = if r.plan.side == Side::North {
                    1.0
                } else {
                    -1.0
                };
                let eye = r.to_world(&Point3::new(0.0, -0.4 * away, 1.4));
                let target = r.to_world(&Point3::new(0.3, away, 1.1));
                let z = (target - eye).normalize();
                let x = z.cross(&Vector3::z()).normalize();
                let y = z.cross(&x);
                let rot =
                    nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[
                        x, y, z,
                    ]));
                nalgebra::Isometry3::from_parts(
                    nalgebra::Translation3::from(eye.coords),
                    nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
                )
            };
            let a = scene.render_colour(&look(orig), &k);
            let twin = scene.render_colour(&look(copy), &k);
            let diff: f64 = a
                .as_raw()
                .iter()
                .zip(twin.as_raw())
                .map(|(p, q)| (*p as f64 - *q as f64).abs())
                .sum::<f64>()
                / a.as_raw().len() as f64;
            let changed = a
                .pixels()
                .zip(twin.pixels())
                .filter(|(p, q)| p.0.iter().zip(q.0).any(|(x, y)| x.abs_diff(y) > 2))
                .count() as f64
                / (a.width() * a.height()) as f64;
            // Walls, floor and ceiling (most of the view) agree; the furniture does not.
            assert!(
                (0.05..0.6).contains(&changed),
                "seed {seed}: rooms {o} and {c} differ in {changed} of the pixels"
            );
            // While two rooms that are not duplicates look different.
            let other = b.rooms.iter().find(|r| r.id != o && r.id != c).unwrap();
            let d = scene.render_colour(&look(other), &k);
            let diff_other: f64 = a
                .as_raw()
                .iter()
                .zip(d.as_raw())
                .map(|(p, q)| (*p as f64 - *q as f64).abs())
                .sum::<f64>()
                / a.as_raw().len() as f64;
            assert!(diff_other > 10.0, "{diff_other}");
            assert!(
                diff < 0.5 * diff_other,
                "twins {diff}, other rooms {diff_other}"
            );
        }
    }
    assert_eq!(pairs, 2);
    // Fewer than four rooms: no duplicates; twelve rooms: two pairs.
    assert!(building(3, 3, 1).metadata().duplicates().is_empty());
    assert_eq!(building(3, 12, 1).metadata().duplicates().len(), 2);
}

#[test]
fn same_seed_same_frames_other_seed_other_frames() {
    let a = building(21, 2, 2);
    let b = building(21, 2, 2);
    let c = building(22, 2, 2);
    assert_eq!(a.mapping(), b.mapping());
    assert_eq!(a.query(), b.query());
    assert_eq!(a.metadata(), b.metadata());
    assert_ne!(a.metadata().rooms, c.metadata().rooms);
    let (fa, fb, fc) = (
        a.load(&a.mapping()[1]).unwrap(),
        b.load(&b.mapping()[1]).unwrap(),
        c.load(&c.mapping()[1]).unwrap(),
    );
    assert_eq!(fa.colour, fb.colour);
    assert_eq!(fa.depth, fb.depth);
    assert_ne!(fa.colour, fc.colour);
    // Byte-identical files.
    let (da, db) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    a.write(da.path()).unwrap();
    b.write(db.path()).unwrap();
    let mut names: Vec<String> = a
        .mapping()
        .iter()
        .chain(a.query())
        .flat_map(|f| ["color.png", "depth.png", "pose.txt"].map(|ext| format!("{}.{ext}", f.name)))
        .collect();
    names.extend(["mapping.txt", "query.txt", "camera.toml", METADATA_FILE].map(String::from));
    for name in names {
        let x = std::fs::read(da.path().join(&name)).unwrap();
        let y = std::fs::read(db.path().join(&name)).unwrap();
        assert!(x == y, "{name} differs");
    }
}

#[test]
fn depth_is_exact_without_noise_and_kinect_like_with_it() {
    let exact = building(4, 3, 4);
    let noisy = SyntheticBuilding::new(
        exact
            .config()
            .clone()
            .with_depth_noise(Some(DepthNoise::kinect())),
    )
    .unwrap();
    let smooth_model = DepthNoise {
        disparity: None,
        ..DepthNoise::kinect()
    };
    let smooth =
        SyntheticBuilding::new(exact.config().clone().with_depth_noise(Some(smooth_model)))
            .unwrap();
    let b = exact.building();
    let kinect = DepthNoise::kinect();
    let (mut invalid, mut beyond, mut total) = (0usize, 0usize, 0usize);
    let (mut sum_sq, mut n) = (0.0, 0usize);
    let (mut smooth_sq, mut smooth_n) = (0.0, 0usize);
    // Rooms and corridor views (the corridor sees beyond 5 m).
    for info in exact.mapping() {
        let frame = exact.load(info).unwrap();
        assert_eq!(exact.load_depth(info).unwrap(), frame.depth);
        let k = info.k_depth;
        let pose = info.pose_depth();
        let o = Point3::from(pose.translation.vector);
        for v in 0..k.height {
            for u in 0..k.width {
                let d = pose.rotation * k.ray_direction(&Point2::new(u as f64, v as f64));
                let t = b.raycast(&o, &d, 0.0).unwrap().t;
                let i = (v * k.width + u) as usize;
                assert_eq!(frame.depth[i], t as f32, "exact depth at ({u}, {v})");
            }
        }
        let sensor = noisy.load_depth(info).unwrap();
        let sensor_smooth = smooth.load_depth(info).unwrap();
        assert_eq!(
            sensor,
            noisy.load(info).unwrap().depth,
            "the noise is seeded"
        );
        for (i, (&z, &m)) in frame.depth.iter().zip(&sensor).enumerate() {
            total += 1;
            let z = z as f64;
            if z > kinect.max_range {
                beyond += 1;
                assert_eq!(m, 0.0);
            }
            if m == 0.0 {
                invalid += 1;
                continue;
            }
            let q = kinect.disparity.unwrap().step(z);
            let sigma2 = kinect.sigma(z).powi(2) + q * q / 12.0;
            sum_sq += (m as f64 - z).powi(2) / sigma2;
            n += 1;
            let ms = sensor_smooth[i] as f64;
            if ms > 0.0 {
                smooth_sq += ((ms - z) / kinect.sigma(z)).powi(2);
                smooth_n += 1;
            }
        }
    }
    let rms = (sum_sq / n as f64).sqrt();
    let smooth_rms = (smooth_sq / smooth_n as f64).sqrt();
    assert!((0.8..1.2).contains(&rms), "error / expected sigma: {rms}");
    assert!(
        (0.9..1.1).contains(&smooth_rms),
        "error / sigma without steps: {smooth_rms}"
    );
    assert!(beyond > 0, "no view sees beyond the sensor's range");
    assert!(
        invalid > beyond,
        "grazing pixels are invalid too ({invalid} of {total})"
    );
    assert!(invalid < total / 2, "{invalid} of {total} invalid");
    // Other frames, other noise.
    let (a, c) = (&exact.mapping()[0], &exact.mapping()[1]);
    let (na, nc) = (noisy.load_depth(a).unwrap(), noisy.load_depth(c).unwrap());
    let (ea, ec) = (exact.load_depth(a).unwrap(), exact.load_depth(c).unwrap());
    let residual =
        |m: &[f32], e: &[f32]| -> Vec<f32> { m.iter().zip(e).map(|(m, e)| m - e).collect() };
    assert_ne!(residual(&na, &ea), residual(&nc, &ec));
}

#[test]
fn the_single_room_takes_the_same_depth_noise() {
    let config = neuraloc_data::SynthConfig::new(3, 64, 48).with_frames(3, 1);
    let exact = neuraloc_data::SyntheticScene::new(config.clone()).unwrap();
    let noisy =
        neuraloc_data::SyntheticScene::new(config.with_depth_noise(Some(DepthNoise::kinect())))
            .unwrap();
    let info = &exact.mapping()[0];
    let (e, n) = (
        exact.load_depth(info).unwrap(),
        noisy.load_depth(info).unwrap(),
    );
    assert_eq!(e, exact.render_depth(&info.pose_depth(), &info.k_depth));
    assert_eq!(n, noisy.load(info).unwrap().depth);
    let moved = e
        .iter()
        .zip(&n)
        .filter(|(e, n)| n > &&0.0 && e != n)
        .count();
    assert!(moved > e.len() / 2, "{moved} of {} pixels noisy", e.len());
    let worst = e
        .iter()
        .zip(&n)
        .filter(|(_, n)| **n > 0.0)
        .map(|(e, n)| ((e - n) / (e * e)).abs())
        .fold(0.0, f32::max);
    assert!(worst < 0.05, "error / z^2 up to {worst} per metre");
}

#[test]
fn written_building_reads_back_with_its_metadata() {
    let scene = building(6, 2, 2);
    let dir = tempfile::tempdir().unwrap();
    scene.write(dir.path()).unwrap();
    let ds = open(dir.path(), None, None).unwrap();
    assert_eq!(ds.format(), Format::Own);
    assert_eq!(ds.mapping().len(), scene.mapping().len());
    assert_eq!(ds.query().len(), scene.query().len());
    let scale = scene.depth_encoding().scale;
    for (disk, mem) in ds.mapping().iter().zip(scene.mapping()) {
        assert_eq!(disk.name, mem.name);
        assert_eq!(disk.depth_encoding.scale, scale);
        let (a, b) = (ds.load(disk).unwrap(), scene.load(mem).unwrap());
        assert_eq!(a.colour, b.colour);
        let worst = a
            .depth
            .iter()
            .zip(&b.depth)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(
            worst as f64 <= 0.5 / scale + 1e-6,
            "depth quantisation {worst}"
        );
    }
    let text = std::fs::read_to_string(dir.path().join(METADATA_FILE)).unwrap();
    // serde_json's default float parser may be an ulp off (its `float_roundtrip` feature is
    // exact): compare the numbers with a tolerance, everything else exactly.
    let parsed: BuildingMetadata = serde_json::from_str(&text).unwrap();
    let as_value = |m: &BuildingMetadata| serde_json::to_value(m).unwrap();
    assert_close(&as_value(&parsed), &as_value(&scene.metadata()));
    // The text itself holds the exact values (shortest round-trip decimals).
    let meta = scene.metadata();
    assert!(text.contains(&format!("\"wall_thickness\": {:?},", meta.wall_thickness)));
    assert!(text.contains(&format!("{:?}", meta.rooms[1].bounds.min[1])));
    let raw: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert!(raw["frames"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f["room"].is_null()));
    assert_eq!(raw["rooms"][1]["door"]["max"][2], 2.1);
}

fn assert_close(a: &serde_json::Value, b: &serde_json::Value) {
    use serde_json::Value;
    match (a, b) {
        (Value::Number(x), Value::Number(y)) if x.is_f64() || y.is_f64() => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-12 * x.abs().max(1.0), "{x} vs {y}");
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len());
            x.iter().zip(y).for_each(|(x, y)| assert_close(x, y));
        }
        (Value::Object(x), Value::Object(y)) => {
            assert_eq!(x.keys().collect::<Vec<_>>(), y.keys().collect::<Vec<_>>());
            x.iter()
                .zip(y)
                .for_each(|((_, x), (_, y))| assert_close(x, y));
        }
        _ => assert_eq!(a, b),
    }
}

#[test]
fn bad_settings_are_errors() {
    let err = |config: BuildingConfig| match SyntheticBuilding::new(config) {
        Err(DataError::Setting(message)) => message,
        other => panic!("expected a setting error, got {other:?}"),
    };
    assert!(err(BuildingConfig::new(0, 0, 64, 48)).contains("rooms"));
    assert!(err(BuildingConfig::new(0, 33, 64, 48)).contains("rooms"));
    assert!(err(BuildingConfig::new(0, 2, 64, 48).with_frames_per_room(0, 0)).contains("mapping"));
    assert!(
        err(BuildingConfig::new(0, 2, 64, 48).with_frames_per_room(5, 100_000)).contains("query")
    );
    let mut bad_noise = DepthNoise::kinect();
    bad_noise.max_range = -1.0;
    assert!(
        err(BuildingConfig::new(0, 2, 64, 48).with_depth_noise(Some(bad_noise)))
            .contains("depth noise")
    );
}
