//! 7-Scenes (Shotton et al. 2013): `seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}` with
//! `TrainSplit.txt` / `TestSplit.txt` listing `sequenceN`, and the flat variant (one folder of
//! `frame-XXXXXX.*`, colour PNG or JPEG) such as `shared/data/7scenes-redkitchen`.
//!
//! Cameras: depth fx = fy = 585, colour fx = fy = 525 (the value used by DSAC*, ACE and
//! others), both centred at (320, 240), 640x480; the colour camera is taken to share the depth
//! camera's pose (identity extrinsic). Depth in millimetres, 0 and 65535 = no measurement.
//! The colour camera's lens distortion is not published: the images are read as they are, and
//! mapping estimates it (`mapping.colour_distortion`).

use std::path::Path;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use neuraloc_geometry::{Intrinsics, Pose};

use super::{index_after, sorted_files, Cameras, Candidate, CandidatePose, Listing};
use crate::dataset::Format;
use crate::error::{DataError, Result};
use crate::frame::{DepthEncoding, Role};
use crate::io::read_text;

/// `T_depth_colour` of the Kinect that recorded 7-Scenes: the colour camera's pose in the depth
/// camera's frame, 2.551 cm along x and turned by 0.67 deg. Derived from the shared files: the
/// D-SLAM pseudo ground truth (colour-camera poses) of `seq-01` against the dataset's own
/// (depth-camera) pose files, the mean of `T_world_depth^-1 * T_world_colour` over its 1000
/// frames (spread 0.08 mm, 0.002 deg; the data crate's `pgt` test derives it again). The
/// dataset's own poses keep their convention (colour shares the depth's pose); this extrinsic
/// places the depth whenever the poses given are the colour camera's.
pub fn kinect_t_depth_colour() -> Pose {
    Pose::from_parts(
        Translation3::new(
            0.025503051128395196,
            -7.67560244426274e-5,
            -0.002137085899715247,
        ),
        UnitQuaternion::from_quaternion(Quaternion::new(
            0.9999829722319578,
            -0.0040806081382619075,
            0.003945822931757389,
            0.001354387224023384,
        )),
    )
}

pub(crate) fn cameras() -> Cameras {
    Cameras {
        k_colour: Intrinsics {
            fx: 525.0,
            fy: 525.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
        },
        k_depth: Intrinsics {
            fx: 585.0,
            fy: 585.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
        },
        t_colour_depth: Isometry3::identity(),
        depth_encoding: DepthEncoding::new(1000.0, vec![0, 65535]),
    }
}

fn sequence_dirs(dir: &Path) -> Vec<String> {
    let mut seqs: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| index_after(n, "seq-").is_some())
        .collect();
    seqs.sort();
    seqs
}

pub(crate) fn has_sequences(dir: &Path) -> bool {
    !sequence_dirs(dir).is_empty()
}

pub(crate) fn has_flat_frames(dir: &Path) -> bool {
    sorted_files(dir)
        .map(|f| f.iter().any(|n| is_colour_file(n)))
        .unwrap_or(false)
}

fn is_colour_file(name: &str) -> bool {
    name.starts_with("frame-") && (name.ends_with(".color.png") || name.ends_with(".color.jpg"))
}

/// The `frame-XXXXXX` frames of one folder: (stem, index, colour file name).
pub(crate) fn frames_in(dir: &Path) -> Result<Vec<(String, usize, String)>> {
    let mut frames = Vec::new();
    for name in sorted_files(dir)? {
        if !is_colour_file(&name) {
            continue;
        }
        let stem = name[..name.find(".color.").unwrap_or(name.len())].to_string();
        if let Some(index) = index_after(&stem, "frame-") {
            frames.push((stem, index, name));
        }
    }
    Ok(frames)
}

fn candidates_in(dir: &Path, sequence: &str, official: Option<Role>) -> Result<Vec<Candidate>> {
    Ok(frames_in(dir)?
        .into_iter()
        .map(|(stem, index, colour)| Candidate {
            name: if sequence.is_empty() {
                stem.clone()
            } else {
                format!("{sequence}/{stem}")
            },
            sequence: sequence.to_string(),
            index,
            colour: dir.join(colour),
            depth: dir.join(format!("{stem}.depth.png")),
            pose: CandidatePose::File(dir.join(format!("{stem}.pose.txt"))),
            official,
            cameras: None,
        })
        .collect())
}

pub(crate) fn list_flat(dir: &Path) -> Result<Listing> {
    Ok(Listing {
        format: Format::SevenScenesFlat,
        root: dir.to_path_buf(),
        cameras: cameras(),
        candidates: candidates_in(dir, "", None)?,
        has_official_split: false,
        skip_nonfinite_poses: false,
        warnings: Vec::new(),
    })
}

/// Sequence numbers listed in a split file (`sequence1` lines, as in the 7-Scenes release).
fn read_sequence_split(path: &Path) -> Result<Vec<usize>> {
    let text = read_text(path)?;
    let mut seqs = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let n = index_after(&line.to_ascii_lowercase(), "sequence").ok_or_else(|| {
            DataError::parse(path, i + 1, format!("expected `sequenceN`, found {line:?}"))
        })?;
        seqs.push(n);
    }
    Ok(seqs)
}

pub(crate) fn list_sequences(dir: &Path) -> Result<Listing> {
    let train = read_sequence_split(&dir.join("TrainSplit.txt"))?;
    let test = read_sequence_split(&dir.join("TestSplit.txt"))?;
    let mut candidates = Vec::new();
    for seq in sequence_dirs(dir) {
        let n = index_after(&seq, "seq-").unwrap_or(0);
        let official = if train.contains(&n) {
            Some(Role::Mapping)
        } else if test.contains(&n) {
            Some(Role::Query)
        } else {
            None
        };
        candidates.extend(candidates_in(&dir.join(&seq), &seq, official)?);
    }
    Ok(Listing {
        format: Format::SevenScenes,
        root: dir.to_path_buf(),
        cameras: cameras(),
        candidates,
        has_official_split: true,
        skip_nonfinite_poses: false,
        warnings: Vec::new(),
    })
}
