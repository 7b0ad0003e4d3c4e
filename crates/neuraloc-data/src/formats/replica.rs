//! Replica, in the two renderings that papers use.
//!
//! Semantic-NeRF (Zhi et al. 2021): `SCENE/Sequence_N/rgb/rgb_K.png`,
//! `SCENE/Sequence_N/depth/depth_K.png` (16-bit millimetres), `SCENE/Sequence_N/traj_w_c.txt`
//! (one row-major 4x4 camera-to-world per line, line K for frame K); 640x480, fx = fy = 320,
//! cx = 319.5, cy = 239.5. `Sequence_1` maps, `Sequence_2` queries; a single `Sequence_N`
//! folder given alone uses the block split.
//!
//! NICE-SLAM (Zhu et al. 2022): `SCENE/results/frameNNNNNN.jpg`, `SCENE/results/depthNNNNNN.png`
//! (scale 6553.5 per metre), `SCENE/traj.txt`; 1200x680, fx = fy = 600, cx = 599.5, cy = 339.5.
//! One sequence: the block split.
//!
//! Both are rendered, so colour and depth share one camera; poses are OpenCV camera-to-world.

use std::path::Path;

use neuraloc_geometry::Intrinsics;

use super::{
    index_after, read_trajectory_lines, sorted_files, Cameras, Candidate, CandidatePose, Listing,
};
use crate::dataset::Format;
use crate::error::{DataError, Result};
use crate::frame::Role;

fn is_sequence_dir(dir: &Path) -> bool {
    dir.join("traj_w_c.txt").is_file() && dir.join("rgb").is_dir()
}

pub(crate) fn is_semantic_nerf(dir: &Path) -> bool {
    is_sequence_dir(dir) || is_sequence_dir(&dir.join("Sequence_1"))
}

fn semantic_nerf_cameras() -> Cameras {
    let k = Intrinsics {
        fx: 320.0,
        fy: 320.0,
        cx: 319.5,
        cy: 239.5,
        width: 640,
        height: 480,
    };
    Cameras::registered(k, 1000.0, vec![0])
}

/// The pose of frame `index` (colour file `file`): pose `index` (from 0) of `poses`, read from
/// the trajectory file `traj`.
fn pose_of_frame(
    poses: &[CandidatePose],
    traj: &Path,
    index: usize,
    file: &str,
) -> Result<CandidatePose> {
    poses.get(index).cloned().ok_or_else(|| {
        DataError::config(
            traj,
            format!(
                "has {} poses, but frame {file} needs line {}",
                poses.len(),
                index + 1
            ),
        )
    })
}

fn sequence_candidates(
    dir: &Path,
    sequence: &str,
    official: Option<Role>,
) -> Result<Vec<Candidate>> {
    let traj = dir.join("traj_w_c.txt");
    let poses = read_trajectory_lines(&traj)?;
    let mut frames: Vec<(usize, String)> = sorted_files(&dir.join("rgb"))?
        .into_iter()
        .filter(|n| n.ends_with(".png"))
        .filter_map(|n| index_after(&n, "rgb_").map(|i| (i, n)))
        .collect();
    frames.sort();
    frames
        .into_iter()
        .map(|(index, file)| {
            let pose = pose_of_frame(&poses, &traj, index, &file)?;
            Ok(Candidate {
                name: if sequence.is_empty() {
                    format!("rgb_{index}")
                } else {
                    format!("{sequence}/rgb_{index}")
                },
                sequence: sequence.to_string(),
                index,
                colour: dir.join("rgb").join(&file),
                depth: dir.join("depth").join(format!("depth_{index}.png")),
                pose,
                official,
                cameras: None,
            })
        })
        .collect()
}

pub(crate) fn list_semantic_nerf(dir: &Path) -> Result<Listing> {
    let (candidates, has_official_split) = if is_sequence_dir(dir) {
        (sequence_candidates(dir, "", None)?, false)
    } else {
        let mut c =
            sequence_candidates(&dir.join("Sequence_1"), "Sequence_1", Some(Role::Mapping))?;
        let query_dir = dir.join("Sequence_2");
        if query_dir.is_dir() {
            c.extend(sequence_candidates(
                &query_dir,
                "Sequence_2",
                Some(Role::Query),
            )?);
        }
        (c, true)
    };
    Ok(Listing {
        format: Format::ReplicaSemanticNerf,
        root: dir.to_path_buf(),
        cameras: semantic_nerf_cameras(),
        candidates,
        has_official_split,
        skip_nonfinite_poses: false,
        warnings: Vec::new(),
    })
}

pub(crate) fn list_nice_slam(dir: &Path) -> Result<Listing> {
    let traj = dir.join("traj.txt");
    let poses = read_trajectory_lines(&traj)?;
    let results = dir.join("results");
    let mut candidates = Vec::new();
    for file in sorted_files(&results)? {
        if !(file.ends_with(".jpg") || file.ends_with(".png")) {
            continue;
        }
        let Some(index) = index_after(&file, "frame") else {
            continue;
        };
        let pose = pose_of_frame(&poses, &traj, index, &file)?;
        let digits = &file["frame".len()..file.rfind('.').unwrap_or(file.len())];
        candidates.push(Candidate {
            name: format!("frame{digits}"),
            sequence: String::new(),
            index,
            colour: results.join(&file),
            depth: results.join(format!("depth{digits}.png")),
            pose,
            official: None,
            cameras: None,
        });
    }
    let k = Intrinsics {
        fx: 600.0,
        fy: 600.0,
        cx: 599.5,
        cy: 339.5,
        width: 1200,
        height: 680,
    };
    Ok(Listing {
        format: Format::ReplicaNiceSlam,
        root: dir.to_path_buf(),
        cameras: Cameras::registered(k, 6553.5, vec![0]),
        candidates,
        has_official_split: false,
        skip_nonfinite_poses: false,
        warnings: Vec::new(),
    })
}
