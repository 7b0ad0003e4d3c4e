//! The dataset interface: two frame lists (mapping, query) of light [`FrameInfo`]s and lazy
//! loading, so that a thousand-frame sequence is never held in memory. Implemented by
//! [`DiskDataset`] (every on-disk reader produces one) and by the in-memory synthetic scene.

use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::frame::{Frame, FrameInfo, FrameSource};
use crate::io;
use crate::pose_provenance::PoseProvenance;
use neuraloc_geometry::Pose;

/// The dataset layouts neuraloc reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Format {
    /// 7-Scenes: `seq-XX/frame-XXXXXX.*` with `TrainSplit.txt` / `TestSplit.txt`.
    SevenScenes,
    /// A flat folder of 7-Scenes style `frame-XXXXXX.*` files (one sequence).
    SevenScenesFlat,
    /// 12-Scenes: `data/frame-XXXXXX.*`, `info.txt`, `split.txt`.
    TwelveScenes,
    /// Replica as rendered by Semantic-NeRF: `Sequence_N/{rgb,depth}/`, `traj_w_c.txt`.
    ReplicaSemanticNerf,
    /// Replica as rendered by NICE-SLAM: `results/frameNNNNNN.jpg`, `traj.txt`.
    ReplicaNiceSlam,
    /// TUM RGB-D: `rgb.txt`, `depth.txt`, `groundtruth.txt`.
    Tum,
    /// ScanNet as exported by its SensReader: `color/`, `depth/`, `pose/`, `intrinsic/`.
    ScanNet,
    /// nerfstudio: `transforms.json` with `depth_file_path` per frame.
    Nerfstudio,
    /// The user's own data: `camera.toml`, `NAME.{color,depth,pose}.*`, `mapping.txt`, `query.txt`.
    Own,
    /// An in-memory synthetic scene.
    Synthetic,
}

impl Format {
    pub const ALL: [Format; 10] = [
        Format::SevenScenes,
        Format::SevenScenesFlat,
        Format::TwelveScenes,
        Format::ReplicaSemanticNerf,
        Format::ReplicaNiceSlam,
        Format::Tum,
        Format::ScanNet,
        Format::Nerfstudio,
        Format::Own,
        Format::Synthetic,
    ];

    /// The name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Format::SevenScenes => "7scenes",
            Format::SevenScenesFlat => "7scenes-flat",
            Format::TwelveScenes => "12scenes",
            Format::ReplicaSemanticNerf => "replica-semnerf",
            Format::ReplicaNiceSlam => "replica-niceslam",
            Format::Tum => "tum",
            Format::ScanNet => "scannet",
            Format::Nerfstudio => "nerfstudio",
            Format::Own => "own",
            Format::Synthetic => "synthetic",
        }
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Format {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self> {
        Format::ALL
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                let names: Vec<&str> = Format::ALL.iter().map(|f| f.name()).collect();
                DataError::Setting(format!(
                    "unknown format {s:?} (known: {})",
                    names.join(", ")
                ))
            })
    }
}

/// A set of posed RGB-D frames split into mapping and query frames, loaded on demand.
pub trait Dataset: Send + Sync {
    fn format(&self) -> Format;
    /// The folder it was read from (`None` for in-memory scenes).
    fn root(&self) -> Option<&Path>;
    /// The frames that build the map, in capture order.
    fn mapping(&self) -> &[FrameInfo];
    /// The frames to localize, in capture order.
    fn query(&self) -> &[FrameInfo];
    /// Loads the pixels of one of this dataset's frames.
    fn load(&self, info: &FrameInfo) -> Result<Frame>;
    /// Loads only the depth (metres, 0.0 = invalid): cheaper when colour is not needed.
    fn load_depth(&self, info: &FrameInfo) -> Result<Vec<f32>> {
        Ok(self.load(info)?.depth)
    }
    /// Loads only the colour image.
    fn load_colour(&self, info: &FrameInfo) -> Result<RgbImage> {
        Ok(self.load(info)?.colour)
    }
    /// Non-fatal problems met while reading the listing (e.g. skipped frames), one line each.
    fn warnings(&self) -> &[String] {
        &[]
    }
    /// Mapping and query frames together, sorted by (sequence, capture index).
    fn all_frames(&self) -> Vec<&FrameInfo> {
        let mut all: Vec<&FrameInfo> = self.mapping().iter().chain(self.query()).collect();
        all.sort_by(|a, b| (&a.sequence, a.index).cmp(&(&b.sequence, b.index)));
        all
    }
    /// Where the frames' poses come from (the dataset's own unless a pose source replaced them).
    fn pose_provenance(&self) -> PoseProvenance {
        let first = self.mapping().iter().chain(self.query()).next();
        PoseProvenance::dataset(&first.map_or_else(Pose::identity, |f| f.t_colour_depth))
    }
    /// Finds a frame by name among mapping and query frames.
    fn frame(&self, name: &str) -> Option<&FrameInfo> {
        self.mapping()
            .iter()
            .chain(self.query())
            .find(|f| f.name == name)
    }
}

/// A dataset whose frames are image files on disk (what every reader returns).
#[derive(Debug, Clone)]
pub struct DiskDataset {
    pub format: Format,
    pub root: PathBuf,
    pub mapping: Vec<FrameInfo>,
    pub query: Vec<FrameInfo>,
    pub warnings: Vec<String>,
    /// Where the poses come from ([`crate::pose_source::apply_pose_source`] sets it).
    pub poses: PoseProvenance,
}

impl DiskDataset {
    fn files<'a>(&self, info: &'a FrameInfo) -> Result<(&'a Path, &'a Path)> {
        match &info.source {
            FrameSource::Files { colour, depth, .. } => Ok((colour, depth)),
            FrameSource::Synthetic { .. } => Err(DataError::ForeignFrame {
                name: info.name.clone(),
                detail: format!("a synthetic frame given to a {} dataset", self.format),
            }),
        }
    }
}

impl Dataset for DiskDataset {
    fn format(&self) -> Format {
        self.format
    }
    fn root(&self) -> Option<&Path> {
        Some(&self.root)
    }
    fn mapping(&self) -> &[FrameInfo] {
        &self.mapping
    }
    fn query(&self) -> &[FrameInfo] {
        &self.query
    }
    fn load(&self, info: &FrameInfo) -> Result<Frame> {
        let colour = self.load_colour(info)?;
        let depth = self.load_depth(info)?;
        Ok(Frame {
            info: info.clone(),
            colour,
            depth,
        })
    }
    fn load_depth(&self, info: &FrameInfo) -> Result<Vec<f32>> {
        let (_, depth) = self.files(info)?;
        io::read_depth(depth, &info.k_depth, &info.depth_encoding)
    }
    fn load_colour(&self, info: &FrameInfo) -> Result<RgbImage> {
        let (colour, _) = self.files(info)?;
        io::read_colour(colour, &info.k_colour)
    }
    fn warnings(&self) -> &[String] {
        &self.warnings
    }
    fn pose_provenance(&self) -> PoseProvenance {
        self.poses.clone()
    }
}
