//! The own-data format: the way to bring any RGB-D sensor's data. A folder holding
//!
//! - `camera.toml`: colour and depth intrinsics, depth scale, invalid depth values and an
//!   optional depth-to-colour extrinsic (see [`CameraConfig`] and `FORMATS.md`);
//! - per frame `NAME.color.png` (or `.jpg`), `NAME.depth.png` (16-bit) and `NAME.pose.txt`
//!   (4x4 camera-to-world of the colour camera, OpenCV axes, metres); NAME may contain `/`;
//! - `mapping.txt` and (optionally) `query.txt`, one frame name per line.
//!
//! Capture order is the sorted order of the names; the folder part of a name is its sequence.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::Matrix4;
use neuraloc_geometry::pose::pose_from_matrix;
use neuraloc_geometry::{Intrinsics, Pose};
use serde::{Deserialize, Serialize};

use super::{sorted_files, Cameras, Candidate, CandidatePose, Listing};
use crate::dataset::Format;
use crate::error::{DataError, Result};
use crate::frame::{DepthEncoding, Role};
use crate::io::{read_text, write_atomic};
use crate::split::read_name_list;

pub const CAMERA_TOML: &str = "camera.toml";

fn default_invalid() -> Vec<u16> {
    vec![0]
}

/// The contents of `camera.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Raw depth units per metre (1000 for millimetres).
    pub depth_scale: f64,
    /// Raw depth values meaning "no measurement"; 0 always is.
    #[serde(default = "default_invalid")]
    pub invalid_depth: Vec<u16>,
    /// Depth-camera to colour-camera transform, row-major 4x4; identity when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_colour_depth: Option<[[f64; 4]; 4]>,
    pub colour: Intrinsics,
    pub depth: Intrinsics,
}

impl CameraConfig {
    pub fn from_cameras(
        k_colour: Intrinsics,
        k_depth: Intrinsics,
        t_colour_depth: &Pose,
        encoding: &DepthEncoding,
    ) -> Self {
        let m = t_colour_depth.to_homogeneous();
        let identity = (m - Matrix4::identity()).abs().max() == 0.0;
        Self {
            depth_scale: encoding.scale,
            invalid_depth: encoding.invalid.clone(),
            t_colour_depth: (!identity).then(|| {
                let mut rows = [[0.0; 4]; 4];
                for (r, row) in rows.iter_mut().enumerate() {
                    for (c, v) in row.iter_mut().enumerate() {
                        *v = m[(r, c)];
                    }
                }
                rows
            }),
            colour: k_colour,
            depth: k_depth,
        }
    }

    /// Parses and validates a `camera.toml` file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = read_text(path)?;
        let config: CameraConfig = toml::from_str(&text)
            .map_err(|e| DataError::config(path, e.to_string().trim().to_string()))?;
        for k in [&config.colour, &config.depth] {
            k.validate().map_err(|source| DataError::Intrinsics {
                path: path.to_path_buf(),
                source,
            })?;
        }
        if !(config.depth_scale.is_finite() && config.depth_scale > 0.0) {
            return Err(DataError::config(
                path,
                format!("depth_scale must be positive, found {}", config.depth_scale),
            ));
        }
        config.extrinsic(path)?;
        Ok(config)
    }

    fn extrinsic(&self, path: &Path) -> Result<Pose> {
        match &self.t_colour_depth {
            None => Ok(Pose::identity()),
            Some(rows) => {
                let m = Matrix4::from_fn(|r, c| rows[r][c]);
                pose_from_matrix(&m).map_err(|source| DataError::Pose {
                    path: path.to_path_buf(),
                    source,
                })
            }
        }
    }

    pub fn to_toml(&self) -> String {
        let body = toml::to_string(self).expect("a camera config always serialises");
        format!(
            "# neuraloc own-data camera description (see crates/neuraloc-data/FORMATS.md)\n{body}"
        )
    }
}

/// Writes `camera.toml` into `dir` (atomically).
pub fn write_camera_toml(dir: &Path, config: &CameraConfig) -> Result<()> {
    write_atomic(&dir.join(CAMERA_TOML), config.to_toml().as_bytes())
}

fn colour_file(dir: &Path, name: &str) -> std::path::PathBuf {
    let png = dir.join(format!("{name}.color.png"));
    if png.is_file() {
        return png;
    }
    let jpg = dir.join(format!("{name}.color.jpg"));
    if jpg.is_file() {
        jpg
    } else {
        png
    }
}

pub(crate) fn list(dir: &Path) -> Result<Listing> {
    let config_path = dir.join(CAMERA_TOML);
    let config = CameraConfig::read(&config_path)?;
    let t_colour_depth = config.extrinsic(&config_path)?;
    let mut roles: BTreeMap<String, Option<Role>> = BTreeMap::new();
    for file in sorted_files(dir)? {
        for ext in [".color.png", ".color.jpg"] {
            if let Some(stem) = file.strip_suffix(ext) {
                roles.insert(stem.to_string(), None);
            }
        }
    }
    let mapping_list = dir.join("mapping.txt");
    if !mapping_list.is_file() {
        return Err(DataError::Missing {
            path: mapping_list,
            what: "list of mapping frames".into(),
        });
    }
    let query_list = dir.join("query.txt");
    let mut lists = vec![(mapping_list, Role::Mapping)];
    if query_list.is_file() {
        lists.push((query_list, Role::Query));
    }
    for (list, role) in lists {
        for name in read_name_list(&list)? {
            if name.contains("..") || Path::new(&name).is_absolute() {
                return Err(DataError::config(
                    &list,
                    format!("frame name {name:?} leaves the folder"),
                ));
            }
            if let Some(Some(previous)) = roles.insert(name.clone(), Some(role)) {
                return Err(DataError::config(
                    &list,
                    format!(
                        "frame {name:?} is listed as both {} and {}",
                        previous.as_str(),
                        role.as_str()
                    ),
                ));
            }
        }
    }
    let candidates = roles
        .into_iter()
        .enumerate()
        .map(|(index, (name, official))| Candidate {
            sequence: Path::new(&name)
                .parent()
                .map(|p| p.to_string_lossy().into_owned())
                .unwrap_or_default(),
            index,
            colour: colour_file(dir, &name),
            depth: dir.join(format!("{name}.depth.png")),
            pose: CandidatePose::File(dir.join(format!("{name}.pose.txt"))),
            official,
            name,
            cameras: None,
        })
        .collect();
    Ok(Listing {
        format: Format::Own,
        root: dir.to_path_buf(),
        cameras: Cameras {
            k_colour: config.colour,
            k_depth: config.depth,
            t_colour_depth,
            depth_encoding: DepthEncoding::new(config.depth_scale, config.invalid_depth),
        },
        candidates,
        has_official_split: true,
        skip_nonfinite_poses: false,
        warnings: Vec::new(),
    })
}
