//! ScanNet (Dai et al. 2017) as its `SensReader` exports a scan:
//! `SCENE/color/N.jpg`, `SCENE/depth/N.png` (16-bit millimetres), `SCENE/pose/N.txt` (4x4
//! camera-to-world of the colour camera, OpenCV axes) and `SCENE/intrinsic/`:
//! `intrinsic_color.txt`, `intrinsic_depth.txt` (4x4 matrices whose upper-left 3x3 is K) and,
//! when present, `extrinsic_color.txt` / `extrinsic_depth.txt` (each camera's pose on the
//! device; identity in the published scans).
//!
//! The colour images (1296x968) and the depth images (640x480) have cameras of their own: the
//! sizes are read from the first frame's files, the depth is placed with
//! `extrinsic_color^-1 * extrinsic_depth`. Frames that the tracker lost have `-inf` poses: they
//! are skipped, with one warning that counts them. ScanNet has no localization split: the
//! block split.

use std::path::Path;

use nalgebra::Matrix4;
use neuraloc_geometry::pose::pose_from_matrix;
use neuraloc_geometry::{Intrinsics, Pose};

use super::{sorted_files, Cameras, Candidate, CandidatePose, Listing};
use crate::dataset::Format;
use crate::error::{DataError, Result};
use crate::frame::DepthEncoding;
use crate::io::{parse_matrix4, read_text};

/// Raw depth units per metre (millimetres).
const DEPTH_UNITS_PER_METRE: f64 = 1000.0;

/// The four folders of an export.
const FOLDERS: [&str; 4] = ["color", "depth", "pose", "intrinsic"];

pub(crate) fn is_scannet(dir: &Path) -> bool {
    FOLDERS.iter().all(|f| dir.join(f).is_dir())
}

fn matrix(path: &Path) -> Result<Matrix4<f64>> {
    let m = parse_matrix4(&read_text(path)?, path)?;
    if m.iter().any(|v| !v.is_finite()) {
        return Err(DataError::config(path, "the matrix has a non-finite entry"));
    }
    Ok(m)
}

/// K from `intrinsic_*.txt` with the image size of `image`.
pub(super) fn intrinsics(path: &Path, image: &Path) -> Result<Intrinsics> {
    let m = matrix(path)?;
    let (width, height) = image::image_dimensions(image).map_err(|source| DataError::Image {
        path: image.to_path_buf(),
        source,
    })?;
    Intrinsics::new(m[(0, 0)], m[(1, 1)], m[(0, 2)], m[(1, 2)], width, height).map_err(|source| {
        DataError::Intrinsics {
            path: path.to_path_buf(),
            source,
        }
    })
}

/// The depth camera's pose in the colour camera's frame.
fn colour_from_depth(dir: &Path) -> Result<Pose> {
    // A camera's pose on the device; identity when the export has no file for it.
    let on_device = |name: &str| -> Result<Pose> {
        let path = dir.join("intrinsic").join(name);
        if !path.is_file() {
            return Ok(Pose::identity());
        }
        pose_from_matrix(&matrix(&path)?).map_err(|source| DataError::Pose { path, source })
    };
    Ok(on_device("extrinsic_color.txt")?.inverse() * on_device("extrinsic_depth.txt")?)
}

/// The frame numbers of the colour folder: `N.jpg` (or `.png`), sorted by number.
fn frame_numbers(dir: &Path) -> Result<Vec<(usize, String)>> {
    let mut frames: Vec<(usize, String)> = sorted_files(&dir.join("color"))?
        .into_iter()
        .filter_map(|name| {
            let stem = name
                .strip_suffix(".jpg")
                .or_else(|| name.strip_suffix(".png"))?;
            stem.parse::<usize>().ok().map(|n| (n, name))
        })
        .collect();
    frames.sort();
    Ok(frames)
}

pub(crate) fn list(dir: &Path) -> Result<Listing> {
    let frames = frame_numbers(dir)?;
    let Some((first, first_file)) = frames.first() else {
        return Err(DataError::Empty {
            path: dir.join("color"),
            detail: "no N.jpg colour images".into(),
        });
    };
    let intrinsic = dir.join("intrinsic");
    let k_colour = intrinsics(
        &intrinsic.join("intrinsic_color.txt"),
        &dir.join("color").join(first_file),
    )?;
    let k_depth = intrinsics(
        &intrinsic.join("intrinsic_depth.txt"),
        &dir.join("depth").join(format!("{first}.png")),
    )?;
    let sequence = dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("")
        .to_string();
    let candidates = frames
        .iter()
        .map(|(n, file)| Candidate {
            name: n.to_string(),
            sequence: sequence.clone(),
            index: *n,
            colour: dir.join("color").join(file),
            depth: dir.join("depth").join(format!("{n}.png")),
            pose: CandidatePose::File(dir.join("pose").join(format!("{n}.txt"))),
            official: None,
            cameras: None,
        })
        .collect();
    Ok(Listing {
        format: Format::ScanNet,
        root: dir.to_path_buf(),
        cameras: Cameras {
            k_colour,
            k_depth,
            t_colour_depth: colour_from_depth(dir)?,
            depth_encoding: DepthEncoding::new(DEPTH_UNITS_PER_METRE, vec![]),
        },
        candidates,
        has_official_split: false,
        skip_nonfinite_poses: true,
        warnings: Vec::new(),
    })
}
