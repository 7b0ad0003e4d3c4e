//! Dataset readers and format auto-detection. Each reader lists candidate frames (names, files,
//! where the pose comes from, the official role); `finish` then applies the split, reads the
//! poses of the frames kept (in parallel), checks that the files exist, and builds the
//! [`DiskDataset`].

mod nerfstudio;
mod own;
mod replica;
mod scannet;
mod seven_scenes;
mod tum;
mod twelve_scenes;

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use neuraloc_geometry::{Intrinsics, Pose, PoseError};
use rayon::prelude::*;

use crate::dataset::{DiskDataset, Format};
use crate::error::{DataError, Result};
use crate::frame::{DepthEncoding, FrameInfo, FrameSource, Role};
use crate::io::read_pose_file;
use crate::pose_provenance::PoseProvenance;
use crate::split::{block_role, read_split_file, Split};

pub use own::{write_camera_toml, CameraConfig, CAMERA_TOML};
pub use seven_scenes::kinect_t_depth_colour;

/// The cameras shared by the frames of a dataset.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Cameras {
    pub k_colour: Intrinsics,
    pub k_depth: Intrinsics,
    pub t_colour_depth: Pose,
    pub depth_encoding: DepthEncoding,
}

impl Cameras {
    /// One camera for colour and depth (registered depth).
    pub fn registered(k: Intrinsics, scale: f64, invalid: Vec<u16>) -> Self {
        Self {
            k_colour: k,
            k_depth: k,
            t_colour_depth: Isometry3::identity(),
            depth_encoding: DepthEncoding::new(scale, invalid),
        }
    }
}

/// Where a candidate's pose comes from.
#[derive(Debug, Clone)]
pub(crate) enum CandidatePose {
    File(PathBuf),
    /// From a trajectory file: the pose, or why it was refused, and where it was read.
    Given(std::result::Result<Pose, PoseError>, PathBuf, usize),
}

#[derive(Debug, Clone)]
pub(crate) struct Candidate {
    pub name: String,
    pub sequence: String,
    pub index: usize,
    pub colour: PathBuf,
    pub depth: PathBuf,
    pub pose: CandidatePose,
    /// The role in the dataset's own split; `None`: not part of it.
    pub official: Option<Role>,
    /// The frame's own cameras, when they differ from the dataset's.
    pub cameras: Option<Cameras>,
}

/// What a reader found.
pub(crate) struct Listing {
    pub format: Format,
    pub root: PathBuf,
    pub cameras: Cameras,
    pub candidates: Vec<Candidate>,
    /// Whether the official roles come from the dataset (else: the block split is used).
    pub has_official_split: bool,
    /// 12-Scenes marks untracked frames with INF poses: skip them, with one counted warning.
    pub skip_nonfinite_poses: bool,
    pub warnings: Vec<String>,
}

/// Applies the split, reads the kept frames' poses, and builds the dataset.
pub(crate) fn finish(mut listing: Listing, split: &Split) -> Result<DiskDataset> {
    if listing.candidates.is_empty() {
        return Err(DataError::Empty {
            path: listing.root.clone(),
            detail: format!("no {} frame files", listing.format),
        });
    }
    let file_roles = match split {
        Split::File(path) => {
            let roles = read_split_file(path)?;
            for name in roles.keys() {
                if !listing.candidates.iter().any(|c| &c.name == name) {
                    return Err(DataError::config(
                        path,
                        format!("the split names frame {name:?}, which the dataset does not have"),
                    ));
                }
            }
            Some(roles)
        }
        _ => None,
    };
    let has_official = listing.has_official_split;
    let kept: Vec<(Candidate, Role)> = listing
        .candidates
        .drain(..)
        .filter_map(|c| {
            let role = match (split, &file_roles) {
                (_, Some(roles)) => roles.get(&c.name).copied(),
                (Split::All, _) => Some(Role::Mapping),
                (Split::Blocks { quick }, _) => block_role(c.index, *quick),
                (Split::Official, _) if has_official => c.official,
                _ => block_role(c.index, false),
            };
            role.map(|r| (c, r))
        })
        .collect();

    let shared_cameras = &listing.cameras;
    let skip_inf = listing.skip_nonfinite_poses;
    let read: Vec<Option<FrameInfo>> = kept
        .par_iter()
        .map(|(c, role)| {
            let cameras = c.cameras.as_ref().unwrap_or(shared_cameras);
            for (path, what) in [(&c.colour, "colour image"), (&c.depth, "depth image")] {
                if !path.is_file() {
                    return Err(DataError::Missing {
                        path: path.clone(),
                        what: format!("{what} of frame {:?}", c.name),
                    });
                }
            }
            let (pose, pose_path) = match &c.pose {
                CandidatePose::File(path) => (read_pose_file(path), Some(path.clone())),
                CandidatePose::Given(pose, path, line) => (
                    pose.clone().map_err(|source| DataError::Pose {
                        path: PathBuf::from(format!("{}:{line}", path.display())),
                        source,
                    }),
                    None,
                ),
            };
            let pose = match pose {
                Ok(p) => p,
                Err(DataError::Pose {
                    source: PoseError::NonFinite,
                    ..
                }) if skip_inf => return Ok(None),
                Err(e) => return Err(e),
            };
            Ok(Some(FrameInfo {
                name: c.name.clone(),
                role: *role,
                sequence: c.sequence.clone(),
                index: c.index,
                source: FrameSource::Files {
                    colour: c.colour.clone(),
                    depth: c.depth.clone(),
                    pose: pose_path,
                },
                pose,
                k_colour: cameras.k_colour,
                k_depth: cameras.k_depth,
                t_colour_depth: cameras.t_colour_depth,
                depth_encoding: cameras.depth_encoding.clone(),
            }))
        })
        .collect::<Result<_>>()?;
    let skipped = read.iter().filter(|f| f.is_none()).count();
    if skipped > 0 {
        listing.warnings.push(format!(
            "skipped {skipped} frame(s) whose pose is not finite (INF marks untracked frames)"
        ));
    }
    let mut mapping = Vec::new();
    let mut query = Vec::new();
    for info in read.into_iter().flatten() {
        match info.role {
            Role::Mapping => mapping.push(info),
            Role::Query => query.push(info),
        }
    }
    if mapping.is_empty() && query.is_empty() {
        return Err(DataError::Empty {
            path: listing.root,
            detail: "the split keeps no frame".into(),
        });
    }
    for w in &listing.warnings {
        eprintln!("warning: {}: {w}", listing.root.display());
    }
    Ok(DiskDataset {
        format: listing.format,
        root: listing.root,
        mapping,
        query,
        warnings: listing.warnings,
        poses: PoseProvenance::dataset(&shared_cameras.t_colour_depth),
    })
}

/// Guesses the format of a dataset folder from the files it holds.
pub fn detect(dir: &Path) -> Result<Format> {
    if !dir.is_dir() {
        return Err(DataError::Missing {
            path: dir.to_path_buf(),
            what: "dataset folder".into(),
        });
    }
    if dir.join(own::CAMERA_TOML).is_file() {
        return Ok(Format::Own);
    }
    if ["rgb.txt", "depth.txt", "groundtruth.txt"]
        .iter()
        .all(|f| dir.join(f).is_file())
    {
        return Ok(Format::Tum);
    }
    if dir.join("traj.txt").is_file() && dir.join("results").is_dir() {
        return Ok(Format::ReplicaNiceSlam);
    }
    if replica::is_semantic_nerf(dir) {
        return Ok(Format::ReplicaSemanticNerf);
    }
    if nerfstudio::is_nerfstudio(dir) {
        return Ok(Format::Nerfstudio);
    }
    if scannet::is_scannet(dir) {
        return Ok(Format::ScanNet);
    }
    if twelve_scenes::is_twelve_scenes(dir) {
        return Ok(Format::TwelveScenes);
    }
    if seven_scenes::has_sequences(dir) {
        return Ok(Format::SevenScenes);
    }
    if seven_scenes::has_flat_frames(dir) {
        return Ok(Format::SevenScenesFlat);
    }
    let entries = std::fs::read_dir(dir)
        .map_err(|e| DataError::io(dir, e))?
        .count();
    Err(if entries == 0 {
        DataError::Empty {
            path: dir.to_path_buf(),
            detail: "the folder is empty".into(),
        }
    } else {
        DataError::UnknownFormat {
            path: dir.to_path_buf(),
            detail: "none of 7scenes, 12scenes, replica, tum, scannet, nerfstudio \
                     (transforms.json), own (camera.toml) matches; give --format"
                .into(),
        }
    })
}

/// How a dataset folder is read, beyond its format and split.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReadOptions {
    /// Metres per raw depth unit, for formats that do not say (nerfstudio: its file's
    /// `depth_unit_scale_factor` wins); `None`: the format's convention.
    pub depth_unit_m: Option<f64>,
}

/// Opens a dataset folder: `format` auto-detected when `None`, `split` the official one when
/// `None` (see [`crate::split`] for names and split files).
pub fn open(dir: &Path, format: Option<Format>, split: Option<&str>) -> Result<DiskDataset> {
    open_with(dir, format, split, &ReadOptions::default())
}

/// [`open`] with reading options.
pub fn open_with(
    dir: &Path,
    format: Option<Format>,
    split: Option<&str>,
    options: &ReadOptions,
) -> Result<DiskDataset> {
    let format = match format {
        Some(f) => f,
        None => detect(dir)?,
    };
    let split = match split {
        Some(s) => Split::parse(s)?,
        None => Split::Official,
    };
    let listing = match format {
        Format::SevenScenes => seven_scenes::list_sequences(dir)?,
        Format::SevenScenesFlat => seven_scenes::list_flat(dir)?,
        Format::TwelveScenes => twelve_scenes::list(dir)?,
        Format::ReplicaSemanticNerf => replica::list_semantic_nerf(dir)?,
        Format::ReplicaNiceSlam => replica::list_nice_slam(dir)?,
        Format::Tum => tum::list(dir)?,
        Format::ScanNet => scannet::list(dir)?,
        Format::Nerfstudio => nerfstudio::list(dir, options.depth_unit_m)?,
        Format::Own => own::list(dir)?,
        Format::Synthetic => {
            return Err(DataError::Setting(
                "synthetic scenes live in memory (neuraloc_data::synth); \
                 a written one is read as format `own`"
                    .into(),
            ))
        }
    };
    finish(listing, &split)
}

/// The capture index in a file name such as `frame-000123.color.png` or `rgb_17.png`: the
/// first run of digits after `prefix`.
pub(crate) fn index_after(file_name: &str, prefix: &str) -> Option<usize> {
    let rest = file_name.strip_prefix(prefix)?;
    let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
    if digits.is_empty() {
        return None;
    }
    digits.parse().ok()
}

/// The files of a folder, sorted by name.
pub(crate) fn sorted_files(dir: &Path) -> Result<Vec<String>> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| DataError::io(dir, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().map(|t| t.is_file()).unwrap_or(false))
        .filter_map(|e| e.file_name().into_string().ok())
        .collect();
    names.sort();
    Ok(names)
}

/// Poses of a trajectory file with one row-major 4x4 camera-to-world matrix per line.
pub(crate) fn read_trajectory_lines(path: &Path) -> Result<Vec<CandidatePose>> {
    let text = crate::io::read_text(path)?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() || line.trim_start().starts_with('#') {
            continue;
        }
        let m = crate::io::parse_matrix4(line, path).map_err(|e| match e {
            DataError::Parse { message, .. } => DataError::parse(path, i + 1, message),
            other => other,
        })?;
        poses.push(CandidatePose::Given(
            neuraloc_geometry::pose::pose_from_matrix(&m),
            path.to_path_buf(),
            i + 1,
        ));
    }
    Ok(poses)
}
