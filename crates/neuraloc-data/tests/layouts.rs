//! Every reader on a tiny folder written in its dataset's published layout: frame counts per
//! role, both intrinsics, depth scale and invalid values, pose convention, and detection.

mod common;

use std::path::Path;

use common::{
    assert_pose_eq, pose, pose_line, pose_text, write, write_colour, write_depth,
    write_seven_scenes_frame,
};
use neuraloc_data::{detect, open, Dataset, Format, Role};

/// A 7-Scenes frame whose depth is 1.5 m, with the invalid value 65535 at pixel (0, 0).
fn seven_scenes_frame(dir: &Path, i: usize, ext: &str) {
    write_seven_scenes_frame(dir, i, ext, 1500, 65535);
}

#[test]
fn seven_scenes_sequences() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("chess");
    for seq in 1..=3 {
        for i in 0..2 {
            seven_scenes_frame(&root.join(format!("seq-{seq:02}")), i, "png");
        }
    }
    write(&root.join("TrainSplit.txt"), "sequence1\nsequence3\n");
    write(&root.join("TestSplit.txt"), "sequence2\n");
    assert_eq!(detect(&root).unwrap(), Format::SevenScenes);
    let ds = open(&root, None, None).unwrap();
    assert_eq!((ds.mapping().len(), ds.query().len()), (4, 2));
    assert!(ds.query().iter().all(|f| f.sequence == "seq-02"));
    assert_eq!(ds.mapping()[2].name, "seq-03/frame-000000");
    let f = &ds.query()[1];
    assert_eq!(
        (f.k_colour.fx, f.k_depth.fx, f.k_depth.cx),
        (525.0, 585.0, 320.0)
    );
    assert_pose_eq(&f.pose, &pose(1));
    let frame = ds.load(f).unwrap();
    assert_eq!(frame.depth_at(5, 5), Some(1.5));
    assert_eq!(frame.depth_at(0, 0), None, "65535 is invalid");
}

#[test]
fn seven_scenes_flat_with_splits() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("flat");
    for i in [0, 5, 100, 110] {
        seven_scenes_frame(&root, i, "jpg");
    }
    assert_eq!(detect(&root).unwrap(), Format::SevenScenesFlat);
    let ds = open(&root, None, Some("redkitchen-dev")).unwrap();
    let names =
        |fs: &[neuraloc_data::FrameInfo]| fs.iter().map(|f| f.name.clone()).collect::<Vec<_>>();
    assert_eq!(names(ds.mapping()), ["frame-000000", "frame-000005"]);
    assert_eq!(names(ds.query()), ["frame-000100", "frame-000110"]);
    let frame = ds.load(&ds.query()[0]).unwrap();
    assert_eq!(frame.colour.dimensions(), (640, 480));
    // A custom split file.
    let split = tmp.path().join("my-split.txt");
    write(
        &split,
        "# roles\nmapping frame-000100\nquery frame-000005\n",
    );
    let ds = open(&root, None, Some(split.to_str().unwrap())).unwrap();
    assert_eq!(names(ds.mapping()), ["frame-000100"]);
    assert_eq!(names(ds.query()), ["frame-000005"]);
}

#[test]
fn twelve_scenes_with_inf_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("apt1").join("kitchen");
    let data = root.join("data");
    write(
        &root.join("info.txt"),
        "m_versionNumber = 4\nm_sensorName = StructureSensor\nm_colorWidth = 1296\n\
         m_colorHeight = 968\nm_depthWidth = 640\nm_depthHeight = 480\nm_depthShift = 1000\n\
         m_calibrationColorIntrinsic = 1170.19 0 647.75 0 0 1170.19 483.75 0 0 0 1 0 0 0 0 1 \n\
         m_calibrationColorExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 \n\
         m_calibrationDepthIntrinsic = 572 0 320 0 0 572 240 0 0 0 1 0 0 0 0 1 \n\
         m_calibrationDepthExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 \n\
         m_frames.size = 5\n",
    );
    write(
        &root.join("split.txt"),
        "sequence0 [frames=2]  [start=0 ; end=1]\nsequence1 [frames=3]  [start=2 ; end=4]\n",
    );
    for i in 0..5 {
        write_colour(&data.join(format!("frame-{i:06}.color.jpg")), 1296, 968);
        write_depth(
            &data.join(format!("frame-{i:06}.depth.png")),
            640,
            480,
            2000,
            0,
        );
        let text = if i == 3 || i == 1 {
            "-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n"
                .to_string()
        } else {
            pose_text(&pose(i))
        };
        write(&data.join(format!("frame-{i:06}.pose.txt")), &text);
    }
    assert_eq!(detect(&root).unwrap(), Format::TwelveScenes);
    let ds = open(&root, None, None).unwrap();
    assert_eq!(
        ds.query().len(),
        1,
        "sequence0 queries, INF frame 1 skipped"
    );
    assert_eq!(ds.mapping().len(), 2, "frames 2 and 4; INF frame 3 skipped");
    assert_eq!(ds.warnings().len(), 1, "one warning for all INF poses");
    assert!(ds.warnings()[0].contains('2'), "{:?}", ds.warnings());
    let f = &ds.mapping()[1];
    assert_eq!(f.name, "frame-000004");
    assert_eq!(
        (f.k_colour.width, f.k_colour.height, f.k_colour.fx),
        (1296, 968, 1170.19)
    );
    assert_eq!(
        (
            f.k_depth.width,
            f.k_depth.height,
            f.k_depth.fx,
            f.k_depth.cy
        ),
        (640, 480, 572.0, 240.0)
    );
    assert_pose_eq(&f.pose, &pose(4));
    let frame = ds.load(f).unwrap();
    assert_eq!(frame.depth_at(1, 1), Some(2.0));
    assert_eq!(frame.colour.dimensions(), (1296, 968));
}

#[test]
fn replica_semantic_nerf() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("office_0");
    for (s, n) in [(1, 3), (2, 2)] {
        let seq = root.join(format!("Sequence_{s}"));
        let mut traj = String::new();
        for i in 0..n {
            write_colour(&seq.join("rgb").join(format!("rgb_{i}.png")), 640, 480);
            write_depth(
                &seq.join("depth").join(format!("depth_{i}.png")),
                640,
                480,
                1234,
                0,
            );
            traj.push_str(&pose_line(&pose(10 * s + i)));
        }
        write(&seq.join("traj_w_c.txt"), &traj);
    }
    assert_eq!(detect(&root).unwrap(), Format::ReplicaSemanticNerf);
    let ds = open(&root, None, None).unwrap();
    assert_eq!((ds.mapping().len(), ds.query().len()), (3, 2));
    let q = &ds.query()[1];
    assert_eq!(q.name, "Sequence_2/rgb_1");
    assert_pose_eq(&q.pose, &pose(21));
    assert_eq!(
        (q.k_colour.fx, q.k_colour.cx, q.k_colour.cy),
        (320.0, 319.5, 239.5)
    );
    assert_eq!(q.k_depth, q.k_colour);
    assert_eq!(ds.load(q).unwrap().depth_at(3, 3), Some(1.234));
    // One sequence given alone.
    let single = open(&root.join("Sequence_1"), None, Some("all")).unwrap();
    assert_eq!(single.mapping().len(), 3);
}

#[test]
fn replica_nice_slam() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("room0");
    let mut traj = String::new();
    for i in 0..3 {
        write_colour(
            &root.join("results").join(format!("frame{i:06}.jpg")),
            1200,
            680,
        );
        write_depth(
            &root.join("results").join(format!("depth{i:06}.png")),
            1200,
            680,
            13107,
            0,
        );
        traj.push_str(&pose_line(&pose(i)));
    }
    write(&root.join("traj.txt"), &traj);
    assert_eq!(detect(&root).unwrap(), Format::ReplicaNiceSlam);
    let ds = open(&root, None, None).unwrap();
    assert_eq!(
        ds.mapping().len(),
        1,
        "block split: frame 0 maps, 1 and 2 are not used"
    );
    let ds = open(&root, None, Some("all")).unwrap();
    let f = &ds.mapping()[2];
    assert_eq!(f.name, "frame000002");
    assert_pose_eq(&f.pose, &pose(2));
    assert_eq!(
        (
            f.k_colour.width,
            f.k_colour.height,
            f.k_colour.fx,
            f.k_colour.cx,
            f.k_colour.cy
        ),
        (1200, 680, 600.0, 599.5, 339.5)
    );
    let z = ds.load(f).unwrap().depth_at(10, 10).unwrap();
    assert!((z - 2.0).abs() < 1e-6, "13107 / 6553.5 = 2 m, got {z}");
}

#[test]
fn tum_rgbd_association() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("rgbd_dataset_freiburg2_desk");
    let mut rgb = String::from("# color images\n# file: 'x.bag'\n# timestamp filename\n");
    let mut depth = String::from("# depth maps\n# file: 'x.bag'\n# timestamp filename\n");
    let mut gt = String::from(
        "# ground truth trajectory\n# file: 'x.bag'\n# timestamp tx ty tz qx qy qz qw\n",
    );
    for i in 0..4 {
        let t = 1311868164.0 + i as f64 * 0.1;
        rgb.push_str(&format!("{t:.6} rgb/{t:.6}.png\n"));
        write_colour(&root.join(format!("rgb/{t:.6}.png")), 640, 480);
        // Depth 12 ms later; the last colour image has its depth 40 ms away: unpaired.
        let td = t + if i == 3 { 0.04 } else { 0.012 };
        depth.push_str(&format!("{td:.6} depth/{td:.6}.png\n"));
        write_depth(&root.join(format!("depth/{td:.6}.png")), 640, 480, 5000, 0);
        let p = pose(i);
        let q = p.rotation.into_inner();
        let tr = p.translation.vector;
        gt.push_str(&format!(
            "{:.4} {} {} {} {} {} {} {}\n",
            t + 0.005,
            tr.x,
            tr.y,
            tr.z,
            q.i,
            q.j,
            q.k,
            q.w
        ));
    }
    write(&root.join("rgb.txt"), &rgb);
    write(&root.join("depth.txt"), &depth);
    write(&root.join("groundtruth.txt"), &gt);
    assert_eq!(detect(&root).unwrap(), Format::Tum);
    let ds = open(&root, None, Some("all")).unwrap();
    assert_eq!(ds.mapping().len(), 3);
    assert_eq!(ds.warnings().len(), 1);
    let f = &ds.mapping()[2];
    assert_pose_eq(&f.pose, &pose(2));
    assert_eq!(
        (f.k_colour.fx, f.k_colour.fy, f.k_colour.cx, f.k_colour.cy),
        (520.9, 521.0, 325.1, 249.7)
    );
    assert_eq!(
        ds.load(f).unwrap().depth_at(1, 1),
        Some(1.0),
        "5000 per metre"
    );
    // The sensor comes from the folder name: a renamed folder is refused with a reason.
    let renamed = tmp.path().join("desk");
    std::fs::rename(&root, &renamed).unwrap();
    let err = open(&renamed, None, None).unwrap_err().to_string();
    assert!(err.contains("freiburg"), "{err}");
}

#[test]
fn own_data_with_extrinsic() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("mine");
    write(
        &root.join("camera.toml"),
        "depth_scale = 4000.0\ninvalid_depth = [0, 9999]\n\
         t_colour_depth = [[1, 0, 0, 0.025], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n\
         [colour]\nfx = 600.0\nfy = 601.0\ncx = 319.0\ncy = 241.0\nwidth = 640\nheight = 480\n\
         [depth]\nfx = 365.0\nfy = 366.0\ncx = 160.0\ncy = 120.0\nwidth = 320\nheight = 240\n",
    );
    for (i, name) in ["a/0001", "a/0002", "b/0001"].iter().enumerate() {
        write_colour(&root.join(format!("{name}.color.jpg")), 640, 480);
        write_depth(
            &root.join(format!("{name}.depth.png")),
            320,
            240,
            6000,
            9999,
        );
        write(&root.join(format!("{name}.pose.txt")), &pose_text(&pose(i)));
    }
    write(&root.join("mapping.txt"), "a/0001\na/0002\n");
    write(&root.join("query.txt"), "b/0001\n");
    assert_eq!(detect(&root).unwrap(), Format::Own);
    let ds = open(&root, None, None).unwrap();
    assert_eq!((ds.mapping().len(), ds.query().len()), (2, 1));
    let q = &ds.query()[0];
    assert_eq!(q.role, Role::Query);
    assert_eq!(q.sequence, "b");
    assert_eq!(
        (q.k_colour.fy, q.k_depth.width, q.k_depth.fx),
        (601.0, 320, 365.0)
    );
    assert_eq!(q.t_colour_depth.translation.vector.x, 0.025);
    assert_pose_eq(&q.pose, &pose(2));
    // The depth camera sits 2.5 cm to the left of the colour camera: its pose includes it.
    let d = q.pose_depth().translation.vector - q.pose.translation.vector;
    assert!((d.norm() - 0.025).abs() < 1e-12);
    let frame = ds.load(q).unwrap();
    assert_eq!(frame.depth_at(4, 4), Some(1.5));
    assert_eq!(frame.depth_at(0, 0), None, "9999 declared invalid");
}
