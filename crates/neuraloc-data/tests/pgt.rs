//! The pseudo ground truth of `shared/data/pgt` on the redkitchen frames of `shared/`: the
//! Kinect's depth-to-colour calibration derived again from the files and reproducing them, the
//! SfM and D-SLAM pose sources (sequence, extrinsic, focal, the SfM scale), and the
//! errors of a list that lacks a frame or belongs to another scene.

use std::path::{Path, PathBuf};

use neuraloc_data::formats::kinect_t_depth_colour;
use neuraloc_data::io::read_pose_file;
use neuraloc_data::pose_source::mean_transform;
use neuraloc_data::shared::require_shared;
use neuraloc_data::{
    apply_pose_source, open, Dataset, DiskDataset, PoseList, PoseOptions, PoseSource,
};
use neuraloc_geometry::metrics::median;

fn redkitchen() -> Option<(PathBuf, PathBuf)> {
    let data = require_shared("data/7scenes-redkitchen")?;
    let pgt = require_shared("data/pgt")?;
    Some((data, pgt))
}

fn with_source(
    data: &Path,
    pgt: &Path,
    source: PoseSource,
    scale: Option<f64>,
) -> Result<DiskDataset, neuraloc_data::DataError> {
    let ds = open(data, None, Some("redkitchen-dev-quick")).unwrap();
    apply_pose_source(
        ds,
        &PoseOptions {
            source,
            pgt_dir: Some(pgt.to_path_buf()),
            scale,
            t_colour_depth: None,
        },
    )
}

#[test]
fn the_kinect_calibration_reproduces_the_dslam_list_from_the_pose_files() {
    let Some((data, pgt)) = redkitchen() else {
        return;
    };
    let list = PoseList::read(&pgt.join("dslam/7scenes/redkitchen_train.txt")).unwrap();
    let mut per_frame = Vec::new();
    let mut pairs = Vec::new();
    for i in 0..1000 {
        let t_world_depth = read_pose_file(&data.join(format!("frame-{i:06}.pose.txt"))).unwrap();
        let t_world_colour = list.get(&format!("seq-01/frame-{i:06}")).unwrap().pose;
        per_frame.push(t_world_depth.inverse() * t_world_colour);
        pairs.push((t_world_depth, t_world_colour));
    }
    // Derived again, it is the committed constant.
    let (mean, spread_m, spread_rad) = mean_transform(&per_frame).unwrap();
    let committed = kinect_t_depth_colour();
    assert!((mean.translation.vector - committed.translation.vector).norm() < 1e-6);
    assert!(mean.rotation.angle_to(&committed.rotation).to_degrees() < 1e-4);
    assert!(
        spread_m < 3e-4 && spread_rad.to_degrees() < 0.01,
        "{spread_m} m, {spread_rad} rad"
    );
    // The translation and rotation the pGT README states.
    let t = committed.translation.vector * 100.0;
    assert!(
        (t.x - 2.551).abs() < 0.001 && t.y.abs() < 0.01 && (t.z + 0.214).abs() < 0.001,
        "{t}"
    );
    assert!((committed.rotation.angle().to_degrees() - 0.67).abs() < 0.005);
    // Composed with the pose files, it gives the D-SLAM list's camera centres to 0.1 mm (the
    // list's own rounding scatters them by 0.08 mm).
    let errors: Vec<f64> = pairs
        .iter()
        .map(|(depth, colour)| {
            ((depth * committed).translation.vector - colour.translation.vector).norm()
        })
        .collect();
    let max = errors.iter().copied().fold(0.0, f64::max);
    assert!(median(errors) < 1e-4 && max < 2.5e-4, "max {max} m");
}

#[test]
fn dslam_poses_are_the_dataset_poses_for_the_colour_camera() {
    let Some((data, pgt)) = redkitchen() else {
        return;
    };
    let own = open(&data, None, Some("redkitchen-dev-quick")).unwrap();
    let ds = with_source(&data, &pgt, PoseSource::Dslam, None).unwrap();
    let p = ds.pose_provenance();
    assert_eq!(p.sequence.as_deref(), Some("seq-01"));
    assert!(p.colour_camera && p.scale == 1.0 && !p.scale_fitted);
    assert_eq!(p.focal, Some(525.0));
    assert_eq!(p.files.len(), 2, "train and test lists: {:?}", p.files);
    let a = p.agreement.unwrap();
    assert!(a.median_residual_m < 0.03, "{a:?}");
    for (f, o) in ds.mapping().iter().zip(own.mapping()) {
        // The depth camera stays where the dataset put it (0.25 mm: the list's rounding).
        let d = (f.pose_depth().translation.vector - o.pose_depth().translation.vector).norm();
        assert!(d < 2.5e-4, "{}: {d} m", f.name);
        assert_eq!(f.k_colour.fx, 525.0);
    }
}

#[test]
fn sfm_poses_are_scaled_to_the_depth() {
    let Some((data, pgt)) = redkitchen() else {
        return;
    };
    let ds = with_source(&data, &pgt, PoseSource::Sfm, None).unwrap();
    let p = ds.pose_provenance();
    eprintln!("{}", p.describe());
    assert_eq!(p.sequence.as_deref(), Some("seq-01"));
    assert_eq!(p.focal, Some(525.505));
    assert_eq!(ds.mapping()[0].k_colour.fx, 525.505);
    // The SfM centres map onto the dataset's by a similarity of scale about 0.99 (the pGT
    // README: 0.9914 over all 1000 frames, residual median 3.8 cm); the scale applied is the
    // fit over all the folder's frames, whatever the split.
    let a = p.agreement.unwrap();
    assert!((a.similarity.scale - 0.9914).abs() < 0.015, "{a:?}");
    assert!(a.median_residual_m < 0.06, "{a:?}");
    let fit = p.scale_fit.unwrap();
    assert!(p.scale_fitted && p.scale == fit.similarity.scale && fit.frames == 1000);
    assert!((p.scale - 0.9914).abs() < 0.003, "{}", p.scale);
    assert!((fit.median_residual_m - 0.038).abs() < 0.002, "{fit:?}");
    // A scale given is applied as it is.
    let fixed = with_source(&data, &pgt, PoseSource::Sfm, Some(1.0)).unwrap();
    assert!(!fixed.pose_provenance().scale_fitted);
    let ratio = ds.mapping()[3].pose.translation.vector.norm()
        / fixed.mapping()[3].pose.translation.vector.norm();
    assert!((ratio - p.scale).abs() < 1e-12);
}

#[test]
fn a_list_without_a_frame_or_of_another_scene_is_refused() {
    let Some((data, pgt)) = redkitchen() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(pgt.join("sfm/7scenes/redkitchen_train.txt")).unwrap();
    let without: String = text
        .lines()
        .filter(|l| !l.starts_with("seq-01/frame-000120."))
        .map(|l| format!("{l}\n"))
        .collect();
    let path = dir.path().join("missing.txt");
    std::fs::write(&path, without).unwrap();
    let err = with_source(&data, &pgt, PoseSource::File(path), Some(1.0))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("missing.txt") && err.contains("frame-000120"),
        "{err}"
    );

    // Chess has a seq-01 with the same frame names: its trajectory gives it away.
    let chess = pgt.join("sfm/7scenes/chess_train.txt");
    let err = with_source(&data, &pgt, PoseSource::File(chess), Some(1.0))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("chess_train.txt") && err.contains("another scene"),
        "{err}"
    );

    // A list whose names are all foreign.
    let path = dir.path().join("foreign.txt");
    std::fs::write(&path, "office/rgb_1.png 1 0 0 0 0 0 0\n").unwrap();
    let err = with_source(&data, &pgt, PoseSource::File(path), Some(1.0))
        .unwrap_err()
        .to_string();
    assert!(err.contains("names none of"), "{err}");
}
