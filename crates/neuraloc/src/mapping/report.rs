//! The sidecar `<map>.json` that mapping writes beside the map: what was mapped, how long each
//! phase took, the iterations and final losses, and the map's size. `neuraloc evaluate` reads
//! `timings_s.total_s` as the mapping time.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::MappingJob;
use crate::map::{MapFileError, SceneBounds};

/// Seconds per phase.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PhaseTimes {
    /// Scene bounds from the depth images.
    pub bounds_s: f64,
    /// The colour camera's distortion estimated (frame pairs loaded and matched).
    #[serde(default)]
    pub lens_s: f64,
    /// The partition into submaps.
    #[serde(default)]
    pub partition_s: f64,
    /// Frames loaded, 2D features (cached or computed), rays and surface points gathered.
    pub features_s: f64,
    /// Training data indexed and the field initialised (or resumed).
    pub training_data_s: f64,
    pub training_s: f64,
    /// Keyframes localized with their own images for their corrections.
    #[serde(default)]
    pub corrections_s: f64,
    pub write_s: f64,
    pub total_s: f64,
}

/// The sidecar's content.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MappingReport {
    pub map: String,
    pub kind: String,
    pub dataset: String,
    pub split: String,
    pub mapping_frames: usize,
    pub keyframes: usize,
    pub keypoints: usize,
    pub keypoints_with_depth: usize,
    /// Neural map: surface points of all keyframes; explicit map: stored points.
    pub surface_points: usize,
    /// Neural map: the cap on surface points per keyframe (from the budget unless set).
    pub points_per_keyframe: usize,
    pub training_rays: usize,
    pub iterations: u64,
    pub resumed_from: Option<u64>,
    pub final_losses: serde_json::Value,
    pub map_bytes: u64,
    pub threads: usize,
    pub bounds: SceneBounds,
    pub timings_s: PhaseTimes,
    /// The colour camera's radial distortion: estimated, given or none.
    pub lens: super::lens::LensReport,
    /// Neural map: the keyframes' localization corrections (`None`: not measured).
    #[serde(default)]
    pub keyframe_corrections: Option<super::keyframe_corrections::CorrectionReport>,
    /// The multi-view depth refinement of the lifted keypoints (`mapping.triangulate_points`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub triangulation: Option<super::triangulate::TriangulationReport>,
    /// The look-alike submaps found (maps of several submaps; see `mapping::look_alikes`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub look_alikes: Option<super::look_alikes::LookAlikeReport>,
    /// The run's settings.
    pub options: MappingJob,
    /// The submaps, when the place was split into several (a building); empty for one.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub submaps: Vec<SubmapReport>,
}

/// What mapping one submap of a building measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubmapReport {
    /// Its home keyframes (its own frames).
    pub keyframes: usize,
    /// The frames its field was trained on.
    pub training_frames: usize,
    /// Its field's box (metres).
    pub bounds: SceneBounds,
    pub training_rays: usize,
    pub iterations: u64,
    pub surface_points: usize,
    pub points_per_keyframe: usize,
    /// Its part file's bytes.
    pub part_bytes: u64,
    /// Seconds from its feature pass to its part file.
    pub seconds: f64,
    /// Whether a finished part of an earlier run was kept instead (`--resume`).
    pub reused: bool,
    pub keyframe_corrections: Option<super::keyframe_corrections::CorrectionReport>,
}

impl MappingReport {
    pub fn new(dataset: &str, split: &str, map: &Path, job: &MappingJob) -> Self {
        Self {
            map: map.display().to_string(),
            kind: if job.explicit { "explicit" } else { "neural" }.into(),
            dataset: dataset.into(),
            split: split.into(),
            mapping_frames: 0,
            keyframes: 0,
            keypoints: 0,
            keypoints_with_depth: 0,
            surface_points: 0,
            points_per_keyframe: 0,
            training_rays: 0,
            iterations: 0,
            resumed_from: None,
            final_losses: serde_json::Value::Null,
            map_bytes: 0,
            threads: rayon::current_num_threads(),
            bounds: SceneBounds {
                min: [0.0; 3],
                max: [1.0; 3],
            },
            timings_s: PhaseTimes::default(),
            lens: Default::default(),
            keyframe_corrections: None,
            triangulation: None,
            look_alikes: None,
            options: job.clone(),
            submaps: Vec::new(),
        }
    }

    /// Writes the report atomically.
    pub fn write(&self, path: &Path) -> Result<(), MapFileError> {
        let mut text = serde_json::to_vec_pretty(self).map_err(|e| MapFileError::Invalid {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })?;
        text.push(b'\n');
        neuraloc_util::fs::write_atomically(path, &text).map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads a sidecar.
    pub fn read(path: &Path) -> Result<Self, MapFileError> {
        let bytes = std::fs::read(path).map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_slice(&bytes).map_err(|e| MapFileError::Corrupt {
            path: path.to_path_buf(),
            detail: format!("mapping report: {e}"),
        })
    }
}
