//! Replays a corpus of damaged and foreign files through every reader of the project's file
//! formats: the .nlmap readers (header, neural map, explicit map, `open_map`), pose files,
//! camera.toml, split and name lists, and the dataset layouts whose listing files are parsed
//! (TUM rgb/depth/groundtruth lists, 12-Scenes info.txt, Replica trajectories). Each valid seed
//! file is truncated at many offsets, bit-flipped at seeded positions and replaced by foreign
//! files (PNG, JSON, zeros, random bytes, empty); every read must end in an error that names
//! the file (or succeed, when the damage left a valid file), never in a panic, which
//! `catch_unwind` turns into a test failure listing the reader and the input.

use nalgebra::{Point3, Translation3, UnitQuaternion};
use neuraloc::data::formats::CameraConfig;
use neuraloc::data::io::read_pose_file;
use neuraloc::data::split::{read_name_list, read_split_file};
use neuraloc::data::Format;
use neuraloc::geometry::{Intrinsics, Pose};
use neuraloc::localize::candidates::CandidateSettings;
use neuraloc::localize::open_map;
use neuraloc::map::ExplicitMap;
use neuraloc::map::{
    read_header, submap_info, ExtractorInfo, FeatureInfo, Keyframe, MapHeader, MapKind, NeuralMap,
    SceneBounds, Submap, Tensor,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

/// Damaged versions of `seed` and foreign files, each with a label.
fn corpus(seed: &[u8], rng: &mut ChaCha8Rng) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let n = seed.len();
    let mut cuts: Vec<usize> = (0..n.min(48)).collect();
    cuts.extend((0..32).map(|i| i * n / 32));
    cuts.extend([n.saturating_sub(1), n.saturating_sub(8)]);
    cuts.sort_unstable();
    cuts.dedup();
    for c in cuts.into_iter().filter(|&c| c < n) {
        out.push((format!("truncated at {c}"), seed[..c].to_vec()));
    }
    for _ in 0..48 {
        let mut v = seed.to_vec();
        let bit = rng.gen_range(0..n * 8);
        v[bit / 8] ^= 1 << (bit % 8);
        out.push((format!("bit {bit} flipped"), v));
    }
    let mut png = Vec::new();
    image::RgbImage::from_pixel(4, 3, image::Rgb([9, 8, 7]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    out.push(("a PNG".into(), png));
    out.push((
        "JSON".into(),
        br#"{"header": {"kind": "neural"}, "x": [1, 2]}"#.to_vec(),
    ));
    out.push(("zeros".into(), vec![0; 1024]));
    out.push((
        "random bytes".into(),
        (0..4096).map(|_| rng.gen()).collect(),
    ));
    out.push(("empty".into(), Vec::new()));
    out
}

/// A reader of the file at a path: `Err` with its message.
type Reader<'a> = Box<dyn Fn(&Path) -> Result<(), String> + 'a>;

/// Replays the corpus of `seed` through `read`, the file written at `file`; `names`: what the
/// error must mention (the file name, or for a dataset folder the folder or the file).
fn replay(
    label: &str,
    file: &Path,
    seed: &[u8],
    read: Reader,
    names: &[&str],
    problems: &mut Vec<String>,
) {
    std::fs::write(file, seed).unwrap();
    if let Err(e) = read(file) {
        problems.push(format!("{label}: the valid seed is refused: {e}"));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(label.len() as u64 * 7919);
    for (what, bytes) in corpus(seed, &mut rng) {
        std::fs::write(file, &bytes).unwrap();
        match catch_unwind(AssertUnwindSafe(|| read(file))) {
            Err(p) => {
                let why = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                problems.push(format!("{label}, {what}: PANIC {why}"));
            }
            Ok(Err(e)) if e.trim().is_empty() || !names.iter().any(|n| e.contains(n)) => {
                problems.push(format!("{label}, {what}: unclear error {e:?}"));
            }
            Ok(_) => {}
        }
    }
}

fn keyframes(n: usize, dim: usize) -> Vec<Keyframe> {
    (0..n)
        .map(|i| Keyframe {
            name: format!("frame-{i:06}"),
            pose: Pose::from_parts(
                Translation3::new(0.1 * i as f64, 0.0, 0.2),
                UnitQuaternion::from_euler_angles(0.0, 0.3 * i as f64, 0.0),
            ),
            intrinsics: Intrinsics::new(100.0, 100.0, 39.5, 29.5, 80, 60).unwrap(),
            global: (0..dim).map(|j| ((i * 7 + j) as f32).sin()).collect(),
            correction: None,
        })
        .collect()
}

fn header(kind: MapKind) -> MapHeader {
    let e = |name: &str, dim| ExtractorInfo {
        name: name.into(),
        dim,
    };
    MapHeader::new(
        kind,
        FeatureInfo {
            local: e("xfeat", 8),
            context: e("deeplab", 4),
            global: e("gem", 4),
        },
        SceneBounds::new([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]).unwrap(),
        neuraloc::map::MapHyper::default(),
    )
}

#[test]
fn damaged_and_foreign_files_are_clear_errors_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let mut problems = Vec::new();

    // Map files.
    let explicit = ExplicitMap {
        header: header(MapKind::Explicit),
        keyframes: keyframes(3, 4),
        points: (0..20)
            .map(|i| Point3::new(i as f32 * 0.05, 0.1, 0.3))
            .collect(),
        descriptors: (0..20 * 8).map(|i| (i as f32 * 0.37).cos()).collect(),
        point_keyframe: (0..20).map(|i| i % 3).collect(),
    };
    let path = dir.path().join("explicit.nlmap");
    explicit.save(&path).unwrap();
    let seed = std::fs::read(&path).unwrap();
    replay(
        "read_header(explicit)",
        &path,
        &seed,
        Box::new(|p| read_header(p).map(|_| ()).map_err(|e| e.to_string())),
        &["explicit.nlmap"],
        &mut problems,
    );
    replay(
        "ExplicitMap::load",
        &path,
        &seed,
        Box::new(|p| ExplicitMap::load(p).map(|_| ()).map_err(|e| e.to_string())),
        &["explicit.nlmap"],
        &mut problems,
    );
    replay(
        "open_map(explicit)",
        &path,
        &seed,
        Box::new(|p| {
            open_map(p, CandidateSettings::default())
                .map(|_| ())
                .map_err(|e| e.to_string())
        }),
        &["explicit.nlmap"],
        &mut problems,
    );

    let h = header(MapKind::Neural);
    let field_box = neuraloc::field::hash_grid::Aabb::new(
        h.bounds.min.map(|v| v as f32),
        h.bounds.max.map(|v| v as f32),
    )
    .unwrap();
    let field = neuraloc::field::field::FieldConfig::paper(8, 4, 0.1);
    let neural = NeuralMap {
        header: h,
        keyframes: keyframes(2, 4),
        submaps: vec![Submap {
            info: submap_info(field, field_box, 0..2, 2).unwrap(),
            field_tensors: vec![Tensor::new(
                "grid.0",
                vec![4, 2],
                (0..8).map(|i| i as f32).collect(),
            )],
            surface_points: (0..10)
                .map(|i| Point3::new(0.1 * i as f64 - 0.5, 0.0, 0.2))
                .collect(),
            keyframe_start: vec![0, 4, 10],
        }],
    };
    let path = dir.path().join("neural.nlmap");
    neural.save(&path).unwrap();
    let seed = std::fs::read(&path).unwrap();
    replay(
        "NeuralMap::load",
        &path,
        &seed,
        Box::new(|p| NeuralMap::load(p).map(|_| ()).map_err(|e| e.to_string())),
        &["neural.nlmap"],
        &mut problems,
    );

    // Dataset files read one at a time.
    let path = dir.path().join("frame-000000.pose.txt");
    let pose = b"1 0 0 0.5\n0 1 0 -0.25\n0 0 1 2\n0 0 0 1\n";
    replay(
        "read_pose_file",
        &path,
        pose,
        Box::new(|p| read_pose_file(p).map(|_| ()).map_err(|e| e.to_string())),
        &["frame-000000.pose.txt"],
        &mut problems,
    );
    let k = Intrinsics::new(525.0, 525.0, 319.5, 239.5, 640, 480).unwrap();
    let cam = CameraConfig {
        depth_scale: 1000.0,
        invalid_depth: vec![0, 65535],
        t_colour_depth: None,
        colour: k,
        depth: k,
    };
    let path = dir.path().join("camera.toml");
    replay(
        "CameraConfig::read",
        &path,
        cam.to_toml().as_bytes(),
        Box::new(|p| CameraConfig::read(p).map(|_| ()).map_err(|e| e.to_string())),
        &["camera.toml"],
        &mut problems,
    );
    let path = dir.path().join("split.txt");
    replay(
        "read_split_file",
        &path,
        b"mapping frame-000000\nquery frame-000001\n",
        Box::new(|p| read_split_file(p).map(|_| ()).map_err(|e| e.to_string())),
        &["split.txt"],
        &mut problems,
    );
    let path = dir.path().join("query.txt");
    replay(
        "read_name_list",
        &path,
        b"# names\nframe-000000\nframe-000003\n",
        Box::new(|p| read_name_list(p).map(|_| ()).map_err(|e| e.to_string())),
        &["query.txt"],
        &mut problems,
    );

    // Dataset layouts: one listing file damaged, the rest of the folder valid.
    let open = |fmt: Format| -> Reader {
        Box::new(move |p: &Path| {
            neuraloc::data::open(p.parent().unwrap(), Some(fmt), None)
                .map(|_| ())
                .map_err(|e| e.to_string())
        })
    };
    let tum = dir.path().join("tum");
    std::fs::create_dir_all(tum.join("rgb")).unwrap();
    std::fs::write(
        tum.join("depth.txt"),
        "# depth\n1.000 depth/1.000.png\n1.033 depth/1.033.png\n",
    )
    .unwrap();
    std::fs::write(
        tum.join("groundtruth.txt"),
        "# gt\n1.000 0 0 0 0 0 0 1\n1.033 0.01 0 0 0 0 0 1\n",
    )
    .unwrap();
    let rgb = b"# rgb\n1.000 rgb/1.000.png\n1.033 rgb/1.033.png\n";
    replay(
        "TUM rgb.txt",
        &tum.join("rgb.txt"),
        rgb,
        open(Format::Tum),
        &["rgb.txt", "tum"],
        &mut problems,
    );
    let gt = std::fs::read(tum.join("groundtruth.txt")).unwrap();
    std::fs::write(tum.join("rgb.txt"), rgb).unwrap();
    replay(
        "TUM groundtruth.txt",
        &tum.join("groundtruth.txt"),
        &gt,
        open(Format::Tum),
        &["groundtruth.txt", "tum"],
        &mut problems,
    );

    let twelve = dir.path().join("twelve");
    std::fs::create_dir_all(twelve.join("data")).unwrap();
    std::fs::write(twelve.join("split.txt"), "sequence0 [frames=0:2]\n").unwrap();
    let info = "m_versionNumber = 4\nm_sensorName = StructureSensor\nm_colorWidth = 640\nm_colorHeight = 480\n\
m_depthWidth = 640\nm_depthHeight = 480\nm_depthShift = 1000\n\
m_calibrationColorIntrinsic = 572 0 320 0 0 572 240 0 0 0 1 0 0 0 0 1\n\
m_calibrationColorExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n\
m_calibrationDepthIntrinsic = 572 0 320 0 0 572 240 0 0 0 1 0 0 0 0 1\n\
m_calibrationDepthExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\nm_frames.size = 3\n";
    replay(
        "12-Scenes info.txt",
        &twelve.join("info.txt"),
        info.as_bytes(),
        open(Format::TwelveScenes),
        &["info.txt", "twelve"],
        &mut problems,
    );

    let replica = dir.path().join("replica");
    std::fs::create_dir_all(replica.join("results")).unwrap();
    let traj = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0.1 0 1 0 0 0 0 1 0 0 0 0 1\n";
    replay(
        "Replica traj.txt",
        &replica.join("traj.txt"),
        traj.as_bytes(),
        open(Format::ReplicaNiceSlam),
        &["traj.txt", "replica"],
        &mut problems,
    );

    // Seeds of dataset folders without images may be refused (no frames): that is an error,
    // not a problem of the reader; only panics and unclear errors count for them.
    problems.retain(|p| {
        !(p.contains("valid seed is refused")
            && (p.starts_with("TUM") || p.starts_with("12-Scenes") || p.starts_with("Replica")))
    });
    assert!(
        problems.is_empty(),
        "{} problems:\n{}",
        problems.len(),
        problems.join("\n")
    );
}
