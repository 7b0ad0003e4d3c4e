//! The map file's tests: round trips of both kinds, and refusal of truncated, corrupted,
//! foreign and other-version files (each error naming the file). `features()` and
//! `keyframes()` are fixtures for the other modules' tests too.

use std::fs;
use std::path::{Path, PathBuf};

use super::container::ContainerWriter;
use super::*;
use nalgebra::Point3;
use nalgebra::{Translation3, UnitQuaternion};
use neuraloc_features::global::Vlad;
use neuraloc_geometry::{Intrinsics, Pose, RadialDistortion};

pub(crate) fn features() -> FeatureInfo {
    FeatureInfo {
        local: ExtractorInfo {
            name: "xfeat".into(),
            dim: 64,
        },
        context: ExtractorInfo {
            name: "deeplabv3_mnv2_pascal".into(),
            dim: 256,
        },
        global: ExtractorInfo {
            name: "gem".into(),
            dim: 8,
        },
    }
}

pub(crate) fn keyframes() -> Vec<Keyframe> {
    (0..3)
        .map(|i| Keyframe {
            name: format!("frame-{i:06}"),
            pose: Pose::from_parts(
                Translation3::new(0.1 * i as f64, -0.2, 1.5),
                UnitQuaternion::from_euler_angles(0.1, 0.2 * i as f64, -0.3),
            ),
            intrinsics: Intrinsics::new(525.0, 525.0, 320.0, 240.0, 640, 480).unwrap(),
            global: (0..8).map(|j| (i * 8 + j) as f32 / 24.0 - 0.5).collect(),
            // One keyframe with a correction, the others without (both must round trip).
            correction: (i == 1).then(|| {
                Pose::from_parts(
                    Translation3::new(0.01, -0.02, 0.005),
                    UnitQuaternion::from_euler_angles(0.002, -0.001, 0.003),
                )
            }),
        })
        .collect()
}

fn tensors(seed: usize) -> Vec<Tensor> {
    let grid: Vec<f32> = (0..2 * 16 * 2)
        .map(|i| (((i + seed) * 37 % 101) as f32 - 50.0) * 1e-4)
        .collect();
    let w: Vec<f32> = (0..32 * 4)
        .map(|i| ((i + seed) as f32 * 0.731).sin())
        .collect();
    vec![
        Tensor::new("geo.grid", vec![2, 16, 2], grid),
        Tensor::new("geo.mlp.w0", vec![32, 4], w),
    ]
}

fn aabb(min: [f32; 3], max: [f32; 3]) -> neuraloc_field::hash_grid::Aabb {
    neuraloc_field::hash_grid::Aabb::new(min, max).unwrap()
}

/// Two submaps: the first owns keyframes 0 and 1 (the second of which observed nothing), the
/// second keyframe 2; their boxes overlap, as neighbouring rooms' do.
fn sample_map() -> NeuralMap {
    let bounds = SceneBounds::new([-1.0, -0.5, 0.0], [2.0, 1.5, 3.0]).unwrap();
    let header = MapHeader::new(MapKind::Neural, features(), bounds, MapHyper::default());
    let field = neuraloc_field::field::FieldConfig::paper(64, 256, 0.1);
    let curve = |i: usize, n: usize| {
        let t = i as f64 / (n - 1) as f64;
        Point3::new(-1.0 + 2.0 * t, 1.5 - 2.0 * t * t, 3.0 * (1.0 - t))
    };
    let first = Submap {
        info: submap_info(
            field.clone(),
            aabb([-1.0, -0.5, 0.0], [1.0, 1.5, 3.0]),
            0..2,
            2,
        )
        .unwrap(),
        field_tensors: tensors(0),
        surface_points: (0..20).map(|i| curve(i, 20)).collect(),
        keyframe_start: vec![0, 20, 20],
    };
    let second = Submap {
        info: submap_info(field, aabb([0.5, -0.5, 0.0], [2.0, 1.5, 3.0]), 2..3, 3).unwrap(),
        field_tensors: tensors(5),
        surface_points: (0..30)
            .map(|i| Point3::new(0.5 + 0.05 * i as f64, 0.0, 1.0))
            .collect(),
        keyframe_start: vec![0, 30],
    };
    NeuralMap {
        header,
        keyframes: keyframes(),
        submaps: vec![first, second],
    }
}

#[test]
fn keyframe_point_offsets_must_partition_the_points() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.nlmap");
    for bad in [
        vec![0, 20],
        vec![1, 20, 20],
        vec![0, 30, 20],
        vec![0, 20, 19],
    ] {
        let mut map = sample_map();
        map.submaps[0].keyframe_start = bad.clone();
        let err = map.save(&path).unwrap_err().to_string();
        assert!(
            err.contains("bad.nlmap") && err.contains("offsets"),
            "{bad:?}: {err}"
        );
        assert!(!path.exists(), "no file is written");
    }
    // Submaps must own the keyframes in order, each once.
    let mut map = sample_map();
    map.submaps[1].info.keyframes = [1, 3];
    let err = map.save(&path).unwrap_err().to_string();
    assert!(err.contains("submap 1"), "{err}");
    let mut map = sample_map();
    map.submaps.pop();
    let err = map.save(&path).unwrap_err().to_string();
    assert!(err.contains("2 of the map's 3 keyframes"), "{err}");
    assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn round_trip_within_f16() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scene.nlmap");
    let map = sample_map();
    let bytes = map.save(&path).unwrap();
    assert_eq!(bytes, fs::metadata(&path).unwrap().len());
    let back = NeuralMap::load(&path).unwrap();
    assert_eq!(back.header, map.header);
    assert_eq!(back.submaps.len(), 2);
    for (sa, sb) in map.submaps.iter().zip(&back.submaps) {
        assert_eq!(sa.info, sb.info);
        assert_eq!(sa.field_tensors.len(), sb.field_tensors.len());
        for (a, b) in sa.field_tensors.iter().zip(&sb.field_tensors) {
            assert_eq!(a.name, b.name);
            assert_eq!(a.shape, b.shape);
            for (x, y) in a.data.iter().zip(&b.data) {
                // f16 keeps 11 significant bits; tiny values are subnormal with a fixed step.
                assert!((x - y).abs() <= x.abs() * 1e-3 + 1e-7, "{x} vs {y}");
            }
        }
        let tol = sa.info.bounds.quantization_error() + 1e-12;
        assert_eq!(sa.surface_points.len(), sb.surface_points.len());
        for (a, b) in sa.surface_points.iter().zip(&sb.surface_points) {
            assert!((a - b).norm() <= tol, "{a} vs {b}");
        }
        assert_eq!(sa.keyframe_start, sb.keyframe_start);
    }
    assert_eq!(back.keyframes.len(), 3);
    for (a, b) in map.keyframes.iter().zip(&back.keyframes) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.intrinsics, b.intrinsics);
        assert!(
            (a.pose.to_homogeneous() - b.pose.to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        for (x, y) in a.global.iter().zip(&b.global) {
            assert!((x - y).abs() < 1e-3);
        }
        assert_eq!(a.correction.is_some(), b.correction.is_some());
        if let (Some(ca), Some(cb)) = (a.correction, b.correction) {
            let d = (ca.to_homogeneous() - cb.to_homogeneous()).abs().max();
            assert!(d < 1e-12, "{ca} vs {cb}");
        }
    }
    assert_eq!(back.keyframe_points(0).len(), 20);
    assert!(back.keyframe_points(1).is_empty());
    assert_eq!(back.keyframe_points(2).len(), 30);
    assert!(back.keyframe_points(3).is_empty(), "out of range");
    assert_eq!(back.submap_of(2), Some(1));
    // No temporary file is left beside the map.
    let names: Vec<_> = fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(names.len(), 1);
    assert_eq!(read_header(&path).unwrap().kind, MapKind::Neural);
}

#[test]
fn submaps_are_read_one_at_a_time_and_each_is_verified_on_its_own() {
    let (_dir, path, bytes) = written();
    let file = NeuralMapFile::open(&path).unwrap();
    assert_eq!(file.version(), FORMAT_VERSION);
    assert_eq!(file.submaps().len(), 2);
    assert_eq!(file.num_surface_points(1), 30);
    let second = file.load_submap(1).unwrap();
    assert_eq!(second.keyframe_points(0).len(), 30);
    // Read again after its pages were handed back: the same points, and the checksums pass.
    let again = file.load_submap(1).unwrap();
    assert_eq!(again.keyframe_points(0), second.keyframe_points(0));
    assert!(file.load_submap(2).is_err());
    drop(file);
    // Damage the first submap's points: the index still opens, the second submap still reads,
    // the first is refused with the file's name.
    let index = serde_index(&bytes);
    let first_points = index["sections"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "submap.0.points.q16")
        .unwrap()["offset"]
        .as_u64()
        .unwrap() as usize;
    let mut b = bytes.clone();
    b[20 + first_points + 3] ^= 0x40;
    fs::write(&path, &b).unwrap();
    let file = NeuralMapFile::open(&path).unwrap();
    assert!(file.load_submap(1).is_ok());
    let err = file.load_submap(0).unwrap_err();
    assert!(matches!(err, MapFileError::Checksum { .. }), "{err}");
    assert_names_file(&err, &path);
    assert!(NeuralMap::load(&path).is_err());
}

/// The index of a version 4 file, as JSON.
fn serde_index(bytes: &[u8]) -> serde_json::Value {
    let n = bytes.len();
    let len = u64::from_le_bytes(bytes[n - 40..n - 32].try_into().unwrap()) as usize;
    serde_json::from_slice(&bytes[n - 40 - len..n - 40]).unwrap()
}

#[test]
fn a_version_3_map_loads_as_one_submap() {
    // A version 3 file as that version wrote it: one field recorded in the header, the
    // surface points quantized in the scene bounds, one checksum at the end.
    let bounds = SceneBounds::new([-1.0, -0.5, 0.0], [2.0, 1.5, 3.0]).unwrap();
    let field = neuraloc_field::field::FieldConfig::paper(64, 256, 0.1);
    let field_bounds = aabb([-1.0, -0.5, 0.0], [2.0, 1.5, 3.0]);
    let mut header = MapHeader::new(MapKind::Neural, features(), bounds, MapHyper::default());
    header.hyper.field = Some(field.clone());
    header.hyper.field_bounds = Some(field_bounds);
    let points: Vec<Point3<f64>> = (0..10)
        .map(|i| Point3::new(0.1 * i as f64, 0.2, 1.0))
        .collect();
    let kfs = keyframes();
    let globals: Vec<f32> = kfs.iter().flat_map(|k| k.global.clone()).collect();
    let grid = &tensors(0)[0];
    let mut payload: Vec<u8> = Vec::new();
    let mut sections = Vec::new();
    let mut push = |name: &str, dtype: &str, shape: Vec<usize>, bytes: Vec<u8>| {
        sections.push(serde_json::json!({
            "name": name, "dtype": dtype, "shape": shape, "offset": payload.len()
        }));
        payload.extend(bytes);
    };
    let f16 = |v: &[f32]| -> Vec<u8> {
        v.iter()
            .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
            .collect()
    };
    push("keyframes.global", "f16", vec![3, 8], f16(&globals));
    push("field.geo.grid", "f16", grid.shape.clone(), f16(&grid.data));
    push(
        "points.keyframe_start",
        "u32",
        vec![4],
        [0u32, 4, 4, 10]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
    );
    let q: Vec<u8> = points
        .iter()
        .flat_map(|p| bounds.quantize(p))
        .flat_map(|v| v.to_le_bytes())
        .collect();
    push("points.q16", "u16", vec![10, 3], q);
    let metas: Vec<serde_json::Value> = kfs
        .iter()
        .map(|k| {
            serde_json::json!({
                "name": k.name,
                "pose_wxyz_t": neuraloc_geometry::pose::pose_to_wxyz_t(&k.pose),
                "intrinsics": k.intrinsics,
            })
        })
        .collect();
    let json = serde_json::to_vec(&serde_json::json!({
        "header": header, "keyframes": metas, "sections": sections
    }))
    .unwrap();
    let mut bytes = MAGIC.to_vec();
    bytes.extend(3u32.to_le_bytes());
    bytes.extend((json.len() as u64).to_le_bytes());
    bytes.extend(&json);
    bytes.extend(&payload);
    use sha2::Digest;
    let digest = sha2::Sha256::digest(&bytes);
    bytes.extend(digest);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.nlmap");
    fs::write(&path, &bytes).unwrap();

    let map = NeuralMap::load(&path).unwrap();
    assert_eq!(map.submaps.len(), 1);
    let s = &map.submaps[0];
    assert_eq!(s.info.field, field);
    assert_eq!(s.info.field_bounds, field_bounds);
    assert_eq!(s.info.keyframes, [0, 3]);
    assert_eq!(map.keyframe_points(0).len(), 4);
    assert_eq!(map.keyframe_points(2).len(), 6);
    for (a, b) in points.iter().zip(&s.surface_points) {
        assert!((a - b).norm() <= bounds.quantization_error() + 1e-12);
    }
    assert_eq!(s.field_tensor("geo.grid").unwrap().shape, grid.shape);
    // The header no longer carries the field: the submap does.
    assert!(map.header.hyper.field.is_none());
    // Saved again, it is a version 4 map with the same content.
    let new = dir.path().join("new.nlmap");
    map.save(&new).unwrap();
    let again = NeuralMap::load(&new).unwrap();
    assert_eq!(again.submaps[0].info, s.info);
    assert_eq!(NeuralMapFile::open(&new).unwrap().version(), FORMAT_VERSION);
    // A damaged version 3 file is refused by its checksum.
    bytes[30] ^= 1;
    fs::write(&path, &bytes).unwrap();
    assert!(NeuralMap::load(&path).is_err());
}

fn written() -> (tempfile::TempDir, PathBuf, Vec<u8>) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scene.nlmap");
    sample_map().save(&path).unwrap();
    let bytes = fs::read(&path).unwrap();
    (dir, path, bytes)
}

fn assert_names_file(err: &MapFileError, path: &Path) {
    let msg = err.to_string();
    assert!(msg.contains(&path.display().to_string()), "{msg}");
}

#[test]
fn refuses_truncated_files() {
    let (_dir, path, bytes) = written();
    for cut in [3, 10, 40, bytes.len() / 2, bytes.len() - 1] {
        fs::write(&path, &bytes[..cut]).unwrap();
        let err = NeuralMap::load(&path).unwrap_err();
        assert!(
            matches!(err, MapFileError::Truncated { .. }),
            "cut {cut}: {err}"
        );
        assert_names_file(&err, &path);
    }
}

#[test]
fn refuses_bit_flips_anywhere() {
    let (_dir, path, bytes) = written();
    // Flip one bit in the header, the payload and the checksum (not the magic/version:
    // those have their own errors, tested below).
    for pos in [25, bytes.len() / 2, bytes.len() - 40, bytes.len() - 1] {
        let mut b = bytes.clone();
        b[pos] ^= 0x10;
        fs::write(&path, &b).unwrap();
        let err = NeuralMap::load(&path).unwrap_err();
        assert!(
            matches!(err, MapFileError::Checksum { .. }),
            "pos {pos}: {err}"
        );
        assert_names_file(&err, &path);
    }
}

#[test]
fn refuses_other_versions_foreign_files_and_wrong_kinds() {
    let (dir, path, bytes) = written();
    let mut b = bytes.clone();
    b[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
    fs::write(&path, &b).unwrap();
    let err = NeuralMap::load(&path).unwrap_err();
    assert!(
        matches!(err, MapFileError::Version { found, .. } if found == FORMAT_VERSION + 1),
        "{err}"
    );
    assert!(err.to_string().contains("version"));
    assert_names_file(&err, &path);

    let foreign = dir.path().join("image.png");
    fs::write(
        &foreign,
        b"\x89PNG\r\n\x1a\n0000000000000000000000000000000000000000",
    )
    .unwrap();
    let err = NeuralMap::load(&foreign).unwrap_err();
    assert!(matches!(err, MapFileError::NotAMap { .. }), "{err}");
    assert_names_file(&err, &foreign);
    fs::write(&foreign, b"").unwrap();
    assert!(matches!(
        NeuralMap::load(&foreign).unwrap_err(),
        MapFileError::NotAMap { .. }
    ));

    let missing = dir.path().join("missing.nlmap");
    let err = NeuralMap::load(&missing).unwrap_err();
    assert!(matches!(err, MapFileError::Io { .. }));
    assert_names_file(&err, &missing);

    // A well-formed container of the other kind.
    let header = MapHeader::new(
        MapKind::Explicit,
        features(),
        SceneBounds::new([0.0; 3], [1.0; 3]).unwrap(),
        MapHyper::default(),
    );
    let other = dir.path().join("explicit.nlmap");
    ContainerWriter::create(&other)
        .unwrap()
        .finish(&header, &keyframes(), &[])
        .unwrap();
    let err = NeuralMap::load(&other).unwrap_err();
    assert!(matches!(err, MapFileError::WrongKind { .. }), "{err}");
}

#[test]
fn refuses_unstorable_values_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.nlmap");
    let mut map = sample_map();
    map.submaps[0].field_tensors[0].data[3] = f32::NAN;
    assert!(matches!(
        map.save(&path).unwrap_err(),
        MapFileError::Invalid { .. }
    ));
    let mut map = sample_map();
    map.submaps[1].field_tensors[1].data[0] = 1e6; // beyond f16
    assert!(map.save(&path).is_err());
    let mut map = sample_map();
    map.submaps[1].field_tensors[1].shape = vec![3, 3];
    assert!(map.save(&path).is_err());
    let mut map = sample_map();
    map.keyframes[1].global.pop();
    assert!(map.save(&path).is_err());
    assert!(fs::read_dir(dir.path()).unwrap().next().is_none());
}

#[test]
fn vlad_codebook_round_trips_and_must_fit_the_descriptors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vlad.nlmap");
    let mut map = sample_map();
    // 2 centres of the 64-d local descriptors would give 128-d keyframe descriptors; the
    // sample keyframes have 8-d ones, so a map saying 4 x 2 fits only with 2-d locals.
    map.header.features.local.dim = 2;
    let centres: Vec<f32> = (0..8).map(|i| i as f32 * 0.25 - 1.0).collect();
    map.header.vlad = Some(Vlad::from_centres(centres.clone(), 2).unwrap());
    map.save(&path).unwrap();
    let back = NeuralMap::load(&path).unwrap();
    assert_eq!(back.header.vlad.as_ref().unwrap().centres(), &centres[..]);
    assert_eq!(read_header(&path).unwrap().vlad, map.header.vlad);
    assert_eq!(back.submaps.len(), map.submaps.len());

    // A codebook that does not produce the keyframes' dimension is refused on write.
    map.header.vlad = Some(Vlad::from_centres(centres[..6].to_vec(), 2).unwrap());
    let bad = dir.path().join("bad.nlmap");
    let e = map.save(&bad).unwrap_err();
    assert!(e.to_string().contains("VLAD"), "{e}");
    assert!(!bad.exists());
}

#[test]
fn colour_distortion_round_trips_and_a_folding_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lens.nlmap");
    let mut map = sample_map();
    assert!(map.header.colour_distortion.is_none());
    map.header.colour_distortion = RadialDistortion::new(-0.065, 0.01);
    map.save(&path).unwrap();
    let back = NeuralMap::load(&path).unwrap();
    assert_eq!(back.header.colour_distortion, map.header.colour_distortion);
    // Without one, the header says nothing (maps from before it existed read as pinhole).
    let plain = dir.path().join("plain.nlmap");
    sample_map().save(&plain).unwrap();
    assert!(read_header(&plain).unwrap().colour_distortion.is_none());
    // A model with no inverse inside the keyframes' images cannot be used.
    map.header.colour_distortion = RadialDistortion::new(-3.0, 0.0);
    let bad = dir.path().join("folding.nlmap");
    let e = map
        .save(&bad)
        .and_then(|_| NeuralMap::load(&bad).map(|_| 0))
        .unwrap_err();
    assert!(e.to_string().contains("folds over"), "{e}");
}

#[test]
fn bounds_are_validated_and_quantize_in_range() {
    assert!(SceneBounds::new([0.0; 3], [1.0, 0.0, 1.0]).is_err());
    assert!(SceneBounds::new([0.0; 3], [1.0, f64::NAN, 1.0]).is_err());
    assert!(SceneBounds::new([0.0; 3], [1.0, 5000.0, 1.0]).is_err());
    let b = SceneBounds::new([-1.0; 3], [1.0; 3]).unwrap();
    assert_eq!(b.quantize(&Point3::new(-5.0, 0.0, 5.0)), [0, 32768, 65535]);
    let p = Point3::new(0.123, -0.456, 0.789);
    assert!((b.dequantize(b.quantize(&p)) - p).norm() <= b.quantization_error());
}

// The explicit baseline map.
fn explicit_sample() -> ExplicitMap {
    let n = 20;
    let header = MapHeader::new(
        MapKind::Explicit,
        features(),
        SceneBounds::new([-1.0; 3], [1.0; 3]).unwrap(),
        MapHyper::default(),
    );
    ExplicitMap {
        header,
        keyframes: keyframes(),
        points: (0..n)
            .map(|i| Point3::new(i as f32 * 0.01, -0.5, 0.25))
            .collect(),
        descriptors: (0..n * 64)
            .map(|i| (i as f32 * 0.37).cos() * 0.125)
            .collect(),
        point_keyframe: (0..n as u32).map(|i| i % 3).collect(),
    }
}

#[test]
fn round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("explicit.nlmap");
    let map = explicit_sample();
    let bytes = map.save(&path).unwrap();
    // f32 descriptors dominate: 20 x 64 x 4 bytes.
    assert!(bytes > 20 * 64 * 4);
    let back = ExplicitMap::load(&path).unwrap();
    assert_eq!(back.header, map.header);
    assert_eq!(back.points, map.points);
    assert_eq!(back.descriptors, map.descriptors);
    assert_eq!(back.point_keyframe, map.point_keyframe);
    assert_eq!(back.descriptor(3), map.descriptor(3));
    assert_eq!(back.keyframes.len(), 3);
    // The neural loader refuses it by kind, with the file name.
    let err = NeuralMap::load(&path).unwrap_err();
    assert!(matches!(err, MapFileError::WrongKind { .. }), "{err}");
    assert!(err.to_string().contains("explicit.nlmap"));
}

#[test]
fn refuses_inconsistent_maps() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.nlmap");
    let mut map = explicit_sample();
    map.point_keyframe[0] = 7;
    assert!(map.save(&path).is_err());
    let mut map = explicit_sample();
    map.descriptors.pop();
    assert!(map.save(&path).is_err());
    let mut map = explicit_sample();
    map.descriptors[5] = f32::INFINITY;
    assert!(map.save(&path).is_err());
    assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
}

#[test]
fn look_alike_submaps_are_kept_in_the_index_and_a_bad_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut map = sample_map();
    map.submaps[0].info.look_alikes = vec![1];
    map.submaps[1].info.look_alikes = vec![0];
    let path = dir.path().join("look.nlmap");
    map.save(&path).unwrap();
    let file = NeuralMapFile::open(&path).unwrap();
    assert_eq!(file.submaps()[0].look_alikes, [1]);
    assert_eq!(file.submaps()[1].look_alikes, [0]);
    assert_eq!(
        NeuralMap::load(&path).unwrap().submaps[1].info.look_alikes,
        [0]
    );

    // A submap naming itself, or one the map does not have, is refused by name.
    for bad in [vec![0], vec![2]] {
        let mut map = sample_map();
        map.submaps[0].info.look_alikes = bad.clone();
        let err = map.save(&dir.path().join("bad.nlmap")).unwrap_err();
        assert!(err.to_string().contains("look-alike"), "{bad:?}: {err}");
        assert!(!dir.path().join("bad.nlmap").exists());
    }
}

#[test]
fn motions_to_look_alikes_are_kept_in_the_index_and_a_bad_one_is_refused() {
    use crate::map::LookAlikeMotion;
    let dir = tempfile::tempdir().unwrap();
    let motion = Pose::from_parts(
        Translation3::new(6.0, 0.0, -0.5),
        UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0),
    );
    let with = |m0: Vec<LookAlikeMotion>| {
        let mut map = sample_map();
        map.submaps[0].info.look_alikes = vec![1];
        map.submaps[1].info.look_alikes = vec![0];
        map.submaps[0].info.look_alike_motions = m0;
        map.submaps[1].info.look_alike_motions = vec![LookAlikeMotion::new(0, &motion.inverse())];
        map
    };
    let path = dir.path().join("motion.nlmap");
    with(vec![LookAlikeMotion::new(1, &motion)])
        .save(&path)
        .unwrap();
    let file = NeuralMapFile::open(&path).unwrap();
    let read = file.submaps()[0].look_alike_motions[0].motion().unwrap();
    assert_eq!(file.submaps()[0].look_alike_motions[0].submap, 1);
    assert!((read.translation.vector - motion.translation.vector).norm() < 1e-12);
    assert!(read.rotation.angle_to(&motion.rotation) < 1e-9);

    // A motion to a submap that is not a look-alike, or one that is not finite, is refused.
    let mut nan = LookAlikeMotion::new(1, &motion);
    nan.motion_wxyz_t[4] = f64::NAN;
    for (bad, why) in [
        (
            LookAlikeMotion::new(0, &motion),
            "not one of its look-alikes",
        ),
        (nan, "motion to look-alike submap 1"),
    ] {
        let err = with(vec![bad])
            .save(&dir.path().join("bad.nlmap"))
            .unwrap_err();
        assert!(err.to_string().contains(why), "{err}");
        assert!(!dir.path().join("bad.nlmap").exists());
    }
}
