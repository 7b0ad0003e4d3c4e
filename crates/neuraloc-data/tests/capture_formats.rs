//! The capture formats users bring (ScanNet's export, nerfstudio's transforms.json): a rendered
//! room written in each layout, following the format's own conventions (OpenGL camera axes,
//! millimetre depth, a depth image smaller than the colour one), read back: the same frames,
//! cameras and poses, and depth that lands on the same world points as the rendering's. Then
//! the errors each reader gives for what users get wrong.

mod common;

use std::path::Path;

use common::{assert_pose_eq, pose_text, write};
use image::{DynamicImage, ImageBuffer, Luma};
use nalgebra::Matrix4;
use neuraloc_data::synth::{SynthConfig, SyntheticScene};
use neuraloc_data::{detect, open, open_with, Dataset, Format, FrameInfo, ReadOptions, Role};
use neuraloc_geometry::Intrinsics;

/// A rendered room whose depth camera is its colour camera at half the size (a phone's LiDAR
/// is coarser than its camera), so that the readers' depth cameras are checked exactly.
fn scene() -> SyntheticScene {
    let k = neuraloc_data::synth::default_intrinsics(96, 72);
    let half = Intrinsics {
        fx: k.fx / 2.0,
        fy: k.fy / 2.0,
        cx: (k.cx + 0.5) / 2.0 - 0.5,
        cy: (k.cy + 0.5) / 2.0 - 0.5,
        width: 48,
        height: 36,
    };
    let mut config = SynthConfig::small(5).with_frames(3, 2);
    config.k_colour = k;
    config.k_depth = half;
    SyntheticScene::new(config).unwrap()
}

fn frames(scene: &SyntheticScene) -> Vec<FrameInfo> {
    scene
        .mapping()
        .iter()
        .chain(scene.query())
        .cloned()
        .collect()
}

/// Depth in `units_per_metre` as a 16-bit PNG.
fn write_depth_png(path: &Path, depth: &[f32], k: &Intrinsics, units_per_metre: f64) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(k.width, k.height, |x, y| {
        let z = depth[(y * k.width + x) as usize] as f64;
        Luma([(z * units_per_metre).round() as u16])
    });
    DynamicImage::ImageLuma16(img).save(path).unwrap();
}

fn matrix_text(k: &Intrinsics) -> String {
    format!(
        "{} 0 {} 0\n0 {} {} 0\n0 0 1 0\n0 0 0 1\n",
        k.fx, k.cx, k.fy, k.cy
    )
}

/// The scene in ScanNet's export layout, plus one frame the tracker lost (`-inf` pose).
fn write_scannet(root: &Path, scene: &SyntheticScene) {
    let all = frames(scene);
    for (i, info) in all.iter().enumerate() {
        let f = scene.load(info).unwrap();
        std::fs::create_dir_all(root.join("color")).unwrap();
        f.colour.save(root.join(format!("color/{i}.jpg"))).unwrap();
        write_depth_png(
            &root.join(format!("depth/{i}.png")),
            &f.depth,
            &info.k_depth,
            1000.0,
        );
        write(&root.join(format!("pose/{i}.txt")), &pose_text(&info.pose));
    }
    let lost = all.len();
    std::fs::copy(
        root.join("color/0.jpg"),
        root.join(format!("color/{lost}.jpg")),
    )
    .unwrap();
    std::fs::copy(
        root.join("depth/0.png"),
        root.join(format!("depth/{lost}.png")),
    )
    .unwrap();
    write(
        &root.join(format!("pose/{lost}.txt")),
        &"-inf -inf -inf -inf\n".repeat(4),
    );
    let k = &all[0];
    write(
        &root.join("intrinsic/intrinsic_color.txt"),
        &matrix_text(&k.k_colour),
    );
    write(
        &root.join("intrinsic/intrinsic_depth.txt"),
        &matrix_text(&k.k_depth),
    );
    let identity = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";
    write(&root.join("intrinsic/extrinsic_color.txt"), identity);
    write(&root.join("intrinsic/extrinsic_depth.txt"), identity);
}

/// OpenCV camera-to-world as nerfstudio writes it: OpenGL axes (y and z columns negated).
fn gl_matrix(info: &FrameInfo) -> Vec<Vec<f64>> {
    let m = info.pose.to_homogeneous()
        * Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0));
    (0..4)
        .map(|r| (0..4).map(|c| m[(r, c)]).collect())
        .collect()
}

/// The scene as a nerfstudio dataset; `extra` is merged into the top-level object.
fn write_nerfstudio(
    root: &Path,
    scene: &SyntheticScene,
    units_per_metre: f64,
    extra: serde_json::Value,
) {
    let all = frames(scene);
    let mut list = Vec::new();
    for (i, info) in all.iter().enumerate() {
        let f = scene.load(info).unwrap();
        std::fs::create_dir_all(root.join("images")).unwrap();
        f.colour
            .save(root.join(format!("images/frame_{i:05}.png")))
            .unwrap();
        write_depth_png(
            &root.join(format!("depth/frame_{i:05}.png")),
            &f.depth,
            &info.k_depth,
            units_per_metre,
        );
        list.push(serde_json::json!({
            "file_path": format!("images/frame_{i:05}.png"),
            "depth_file_path": format!("depth/frame_{i:05}.png"),
            "transform_matrix": gl_matrix(info),
        }));
    }
    let k = all[0].k_colour;
    let mut top = serde_json::json!({
        "camera_model": "OPENCV",
        "fl_x": k.fx, "fl_y": k.fy, "cx": k.cx, "cy": k.cy, "w": k.width, "h": k.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": list,
    });
    if let serde_json::Value::Object(extra) = extra {
        top.as_object_mut().unwrap().extend(extra);
    }
    write(
        &root.join("transforms.json"),
        &serde_json::to_string_pretty(&top).unwrap(),
    );
}

/// Every frame of `read` is the scene's frame of the same order: cameras, pose, and depth
/// that back-projects onto the rendering's world points (to the depth's quantisation).
fn assert_same_frames(read: &dyn Dataset, scene: &SyntheticScene, max_point_error_m: f64) {
    let truth = frames(scene);
    let got: Vec<&FrameInfo> = read.all_frames();
    assert_eq!(got.len(), truth.len());
    for (g, t) in got.iter().zip(&truth) {
        assert_eq!(g.k_colour, t.k_colour, "{}", g.name);
        for (a, b) in [
            (g.k_depth.fx, t.k_depth.fx),
            (g.k_depth.cx, t.k_depth.cx),
            (g.k_depth.cy, t.k_depth.cy),
        ] {
            assert!((a - b).abs() < 1e-9, "{}: depth camera {a} vs {b}", g.name);
        }
        assert_pose_eq(&g.pose, &t.pose);
        let (fg, ft) = (read.load(g).unwrap(), scene.load(t).unwrap());
        let mut compared = 0;
        for (u, v) in [(3, 4), (24, 18), (40, 30), (10, 33)] {
            if let (Some(a), Some(b)) = (fg.world_point(u, v), ft.world_point(u, v)) {
                assert!(
                    (a - b).norm() < max_point_error_m,
                    "{} pixel ({u}, {v}): {a} vs {b}",
                    g.name
                );
                compared += 1;
            }
        }
        assert!(compared >= 3, "{}: too few valid depth pixels", g.name);
    }
}

#[test]
fn scannet_export_reads_back_as_the_rendered_room() {
    let scene = scene();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("scene0000_00");
    write_scannet(&root, &scene);
    assert_eq!(detect(&root).unwrap(), Format::ScanNet);
    let ds = open(&root, None, Some("all")).unwrap();
    assert!(
        ds.warnings.iter().any(|w| w.contains("skipped 1 frame")),
        "{:?}",
        ds.warnings
    );
    assert_same_frames(&ds, &scene, 1e-3);
    assert_eq!(ds.mapping()[0].sequence, "scene0000_00");
    // No split of its own: the block split.
    let names = |d: &neuraloc_data::DiskDataset| -> Vec<String> {
        d.all_frames()
            .iter()
            .map(|f| format!("{}{:?}", f.name, f.role))
            .collect()
    };
    let official = open(&root, None, None).unwrap();
    assert_eq!(
        names(&official),
        names(&open(&root, None, Some("blocks")).unwrap())
    );
}

#[test]
fn scannet_errors_name_the_file() {
    let scene = scene();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("scan");
    write_scannet(&root, &scene);
    std::fs::remove_file(root.join("intrinsic/intrinsic_depth.txt")).unwrap();
    let err = open(&root, None, None).unwrap_err().to_string();
    assert!(
        err.contains("intrinsic_depth.txt") && err.contains("missing"),
        "{err}"
    );
    write(&root.join("intrinsic/intrinsic_depth.txt"), "1 0 0\n");
    let err = open(&root, None, None).unwrap_err().to_string();
    assert!(
        err.contains("intrinsic_depth.txt") && err.contains("16 numbers"),
        "{err}"
    );
    write(
        &root.join("intrinsic/intrinsic_depth.txt"),
        &"0 0 0 0\n".repeat(4),
    );
    let err = open(&root, None, None).unwrap_err().to_string();
    assert!(
        err.contains("intrinsic_depth.txt") && err.contains("intrinsics"),
        "{err}"
    );
}

#[test]
fn nerfstudio_reads_back_in_opencv_axes_with_a_coarser_depth_camera() {
    let scene = scene();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("capture");
    // nerfstudio's default unit: millimetres.
    write_nerfstudio(&root, &scene, 1000.0, serde_json::json!({}));
    assert_eq!(detect(&root).unwrap(), Format::Nerfstudio);
    let ds = open(&root, None, Some("all")).unwrap();
    assert_same_frames(&ds, &scene, 1e-3);
    assert_eq!(ds.mapping()[0].name, "images/frame_00000");

    // The unit from the file, else from the option.
    let fine = tmp.path().join("fine");
    write_nerfstudio(
        &fine,
        &scene,
        5000.0,
        serde_json::json!({"depth_unit_scale_factor": 0.0002}),
    );
    assert_same_frames(&open(&fine, None, Some("all")).unwrap(), &scene, 3e-4);
    let option = tmp.path().join("option");
    write_nerfstudio(&option, &scene, 4000.0, serde_json::json!({}));
    let read = ReadOptions {
        depth_unit_m: Some(0.00025),
    };
    assert_same_frames(
        &open_with(&option, None, Some("all"), &read).unwrap(),
        &scene,
        3e-4,
    );
}

#[test]
fn nerfstudio_split_and_per_frame_cameras_come_from_the_file() {
    let scene = scene();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("capture");
    write_nerfstudio(
        &root,
        &scene,
        1000.0,
        serde_json::json!({
            "train_filenames": ["images/frame_00000.png", "images/frame_00002.png",
                                "images/frame_00004.png"],
            "test_filenames": ["images/frame_00001.png"],
            "k1": -0.05,
        }),
    );
    // Frame 3 gets its own camera (a zoomed frame).
    let path = root.join("transforms.json");
    let mut top: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    top["frames"][3]["fl_x"] = serde_json::json!(80.0);
    write(&path, &top.to_string());
    let ds = open(&root, None, None).unwrap();
    let names = |fs: &[FrameInfo]| fs.iter().map(|f| f.name.clone()).collect::<Vec<_>>();
    assert_eq!(
        names(ds.mapping()),
        [
            "images/frame_00000",
            "images/frame_00002",
            "images/frame_00004"
        ]
    );
    assert_eq!(names(ds.query()), ["images/frame_00001"]);
    assert_eq!(ds.query()[0].role, Role::Query);
    assert!(
        ds.warnings.iter().any(|w| w.contains("k1")),
        "{:?}",
        ds.warnings
    );
    let all = open(&root, None, Some("all")).unwrap();
    let zoomed = all.frame("images/frame_00003").unwrap();
    assert_eq!(zoomed.k_colour.fx, 80.0);
    assert!((zoomed.k_depth.fx - 40.0).abs() < 1e-12);
    assert_ne!(all.frame("images/frame_00002").unwrap().k_colour.fx, 80.0);
}

#[test]
fn nerfstudio_errors_name_the_field() {
    let scene = scene();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("capture");
    write_nerfstudio(&root, &scene, 1000.0, serde_json::json!({}));
    let path = root.join("transforms.json");
    let original: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let with = |edit: &dyn Fn(&mut serde_json::Value)| -> String {
        let mut v = original.clone();
        edit(&mut v);
        write(&path, &v.to_string());
        open(&root, None, None).unwrap_err().to_string()
    };
    let err = with(&|v| {
        v["frames"][1]
            .as_object_mut()
            .unwrap()
            .remove("depth_file_path");
    });
    assert!(
        err.contains("frames[1].depth_file_path is missing"),
        "{err}"
    );
    let err = with(&|v| v["camera_model"] = "OPENCV_FISHEYE".into());
    assert!(err.contains("OPENCV_FISHEYE"), "{err}");
    let err = with(&|v| v["frames"][2]["transform_matrix"][0][0] = 3.0.into());
    assert!(err.contains("frames[2].transform_matrix"), "{err}");
    let err = with(&|v| v["frames"][0]["depth_file_path"] = "depth/frame_00000.npy".into());
    assert!(err.contains("16-bit PNG"), "{err}");
    let err = with(&|v| v["w"] = "wide".into());
    assert!(err.contains("w: not a number"), "{err}");
    let err = with(&|v| {
        v.as_object_mut().unwrap().remove("fl_x");
    });
    assert!(err.contains("fl_x is missing"), "{err}");
    let err = with(&|v| v["depth_unit_scale_factor"] = (-1.0).into());
    assert!(err.contains("depth unit must be positive"), "{err}");
    write(&path, "{\"frames\": [");
    let err = open(&root, None, None).unwrap_err().to_string();
    assert!(err.contains("transforms.json"), "{err}");
}
