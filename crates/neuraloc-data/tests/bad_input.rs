//! Bad input gets a clear error that names the file and the problem, never a panic.

mod common;

use std::path::{Path, PathBuf};

use common::{write, write_colour, write_depth, write_seven_scenes_frame};
use neuraloc_data::{open, DataError, Dataset, Format};

/// A flat 7-Scenes folder of three good frames.
fn flat(tmp: &Path) -> PathBuf {
    let root = tmp.join("flat");
    for i in 0..3 {
        write_seven_scenes_frame(&root, i, "png", 1000, 0);
    }
    root
}

fn message_names(err: &DataError, file: &str, problem: &str) {
    let msg = err.to_string();
    assert!(msg.contains(file), "error does not name {file}: {msg}");
    assert!(
        msg.to_lowercase().contains(problem),
        "error does not say {problem:?}: {msg}"
    );
}

#[test]
fn missing_depth_image() {
    let tmp = tempfile::tempdir().unwrap();
    let root = flat(tmp.path());
    std::fs::remove_file(root.join("frame-000001.depth.png")).unwrap();
    let err = open(&root, None, Some("all")).unwrap_err();
    message_names(&err, "frame-000001.depth.png", "missing");
}

#[test]
fn corrupt_and_foreign_images() {
    let tmp = tempfile::tempdir().unwrap();
    let root = flat(tmp.path());
    let ds = open(&root, None, Some("all")).unwrap();
    // Truncated PNG.
    let path = root.join("frame-000001.color.png");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    let err = ds.load(&ds.mapping()[1]).unwrap_err();
    message_names(&err, "frame-000001.color.png", "decode");
    // A text file under an image name.
    std::fs::write(root.join("frame-000002.depth.png"), "not an image").unwrap();
    let err = ds.load(&ds.mapping()[2]).unwrap_err();
    message_names(&err, "frame-000002.depth.png", "decode");
    // A corrupt JPEG.
    let jpg = root.join("frame-000000.color.jpg");
    write_colour(&jpg, 640, 480);
    let bytes = std::fs::read(&jpg).unwrap();
    std::fs::write(&jpg, &bytes[..600]).unwrap();
    std::fs::remove_file(root.join("frame-000000.color.png")).unwrap();
    let ds = open(&root, None, Some("all")).unwrap();
    let err = ds.load(&ds.mapping()[0]).unwrap_err();
    message_names(&err, "frame-000000.color.jpg", "decode");
}

#[test]
fn depth_of_the_wrong_size_or_depth() {
    let tmp = tempfile::tempdir().unwrap();
    let root = flat(tmp.path());
    write_depth(&root.join("frame-000001.depth.png"), 320, 240, 1000, 0);
    // An 8-bit depth image loses the millimetres: refused.
    let eight: image::GrayImage = image::ImageBuffer::from_pixel(640, 480, image::Luma([7u8]));
    eight.save(root.join("frame-000002.depth.png")).unwrap();
    let ds = open(&root, None, Some("all")).unwrap();
    let err = ds.load(&ds.mapping()[1]).unwrap_err();
    message_names(&err, "frame-000001.depth.png", "320x240");
    assert!(matches!(err, DataError::ImageSize { .. }));
    let err = ds.load(&ds.mapping()[2]).unwrap_err();
    message_names(&err, "frame-000002.depth.png", "16-bit");
    // A colour image of the wrong size too.
    write_colour(&root.join("frame-000000.color.png"), 100, 50);
    let err = ds.load(&ds.mapping()[0]).unwrap_err();
    message_names(&err, "frame-000000.color.png", "100x50");
}

#[test]
fn bad_poses() {
    let cases = [
        ("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "non-finite"),
        ("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "orthonormal"),
        ("0 0 0 0\n0 0 0 0\n0 0 0 0\n0 0 0 1\n", "singular"),
        ("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "reflection"),
        ("1 0 0\n0 1 0\n", "16 numbers"),
        ("1 0 0 x\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not a number"),
    ];
    for (text, problem) in cases {
        let tmp = tempfile::tempdir().unwrap();
        let root = flat(tmp.path());
        write(&root.join("frame-000002.pose.txt"), text);
        let err = open(&root, None, Some("all")).unwrap_err();
        message_names(&err, "frame-000002.pose.txt", problem);
    }
}

#[test]
fn empty_and_unknown_folders() {
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = open(&empty, None, None).unwrap_err();
    message_names(&err, "empty", "empty");
    let err = open(&empty, Some(Format::SevenScenesFlat), None).unwrap_err();
    message_names(&err, "empty", "no frames");
    let other = tmp.path().join("other");
    write(&other.join("notes.txt"), "hello");
    let err = open(&other, None, None).unwrap_err();
    message_names(&err, "other", "unknown dataset format");
    let err = open(&tmp.path().join("nowhere"), None, None).unwrap_err();
    message_names(&err, "nowhere", "missing");
}

#[test]
fn unknown_split_and_bad_split_files() {
    let tmp = tempfile::tempdir().unwrap();
    let root = flat(tmp.path());
    let err = open(&root, None, Some("kitchen-dev")).unwrap_err();
    message_names(&err, "kitchen-dev", "unknown split");
    let split = tmp.path().join("split.txt");
    write(&split, "mapping frame-000000\nquery frame-000099\n");
    let err = open(&root, None, Some(split.to_str().unwrap())).unwrap_err();
    message_names(&err, "split.txt", "frame-000099");
    write(&split, "train frame-000000\n");
    let err = open(&root, None, Some(split.to_str().unwrap())).unwrap_err();
    message_names(&err, "split.txt:1", "unknown role");
}

#[test]
fn bad_camera_toml() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("mine");
    let good = "depth_scale = 1000.0\n[colour]\nfx = 500.0\nfy = 500.0\ncx = 319.5\ncy = 239.5\n\
                width = 640\nheight = 480\n[depth]\nfx = 500.0\nfy = 500.0\ncx = 319.5\n\
                cy = 239.5\nwidth = 640\nheight = 480\n";
    write(&root.join("mapping.txt"), "x\n");
    for (text, problem) in [
        (
            good.replace("depth_scale = 1000.0", "depth_scale = -1.0"),
            "depth_scale",
        ),
        (
            good.replace(
                "fx = 500.0\nfy = 500.0\ncx = 319.5\ncy = 239.5\nwidth = 640",
                "fx = 0.0\nfy = 500.0\ncx = 319.5\ncy = 239.5\nwidth = 640",
            ),
            "focal",
        ),
        (good.replace("[depth]", "[dpth]"), "dpth"),
        (
            format!(
                "t_colour_depth = [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n{good}"
            ),
            "orthonormal",
        ),
    ] {
        write(&root.join("camera.toml"), &text);
        let err = open(&root, None, None).unwrap_err();
        message_names(&err, "camera.toml", problem);
    }
    // A frame listed in mapping.txt but absent.
    write(&root.join("camera.toml"), good);
    let err = open(&root, None, None).unwrap_err();
    message_names(&err, "x.color.png", "missing");
}

#[test]
fn frames_of_another_dataset_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let root = flat(tmp.path());
    let ds = open(&root, None, Some("all")).unwrap();
    let scene =
        neuraloc_data::SyntheticScene::new(neuraloc_data::SynthConfig::small(1).with_frames(2, 1))
            .unwrap();
    let err = ds.load(&scene.mapping()[0]).unwrap_err();
    assert!(matches!(err, DataError::ForeignFrame { .. }), "{err}");
    let err = scene.load(&ds.mapping()[0]).unwrap_err();
    assert!(matches!(err, DataError::ForeignFrame { .. }), "{err}");
    let other =
        neuraloc_data::SyntheticScene::new(neuraloc_data::SynthConfig::small(2).with_frames(5, 1))
            .unwrap();
    assert!(scene.load(&other.mapping()[4]).is_err());
}
