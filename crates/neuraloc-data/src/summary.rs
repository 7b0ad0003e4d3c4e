//! A one-object description of a dataset (what `neuraloc dataset info` prints): frame counts
//! per role, both cameras, depth encoding and range, trajectory length and scene bounds.

use serde::{Deserialize, Serialize};

use crate::dataset::Dataset;
use crate::error::{DataError, Result};
use crate::stats::{dataset_stats, StatsOptions};

/// The summary; field names are the JSON keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetSummary {
    pub format: String,
    pub root: Option<String>,
    pub mapping_frames: usize,
    pub query_frames: usize,
    /// Colour image size.
    pub width: u32,
    pub height: u32,
    pub colour_fx: f64,
    pub colour_fy: f64,
    pub colour_cx: f64,
    pub colour_cy: f64,
    pub depth_width: u32,
    pub depth_height: u32,
    pub depth_fx: f64,
    pub depth_fy: f64,
    pub depth_cx: f64,
    pub depth_cy: f64,
    /// Whether the depth-to-colour extrinsic is the identity.
    pub registered: bool,
    /// Raw depth units per metre.
    pub depth_scale: f64,
    pub invalid_depth: Vec<u16>,
    /// Depth range of the mapping frames (robust percentiles), metres.
    pub depth_min: f64,
    pub depth_median: f64,
    pub depth_max: f64,
    pub valid_depth_fraction: f64,
    /// Camera path length over mapping and query frames, metres.
    pub trajectory_length: f64,
    pub bounds_min: [f64; 3],
    pub bounds_max: [f64; 3],
    pub warnings: Vec<String>,
}

/// Summarises a dataset; reads a subsample of the mapping frames' depth (see [`StatsOptions`]).
pub fn summarize(dataset: &dyn Dataset, options: StatsOptions) -> Result<DatasetSummary> {
    let first = dataset
        .mapping()
        .first()
        .or(dataset.query().first())
        .ok_or_else(|| DataError::Setting("the dataset has no frame".into()))?;
    let stats = dataset_stats(dataset, options)?;
    let (kc, kd) = (first.k_colour, first.k_depth);
    Ok(DatasetSummary {
        format: dataset.format().name().to_string(),
        root: dataset.root().map(|p| p.display().to_string()),
        mapping_frames: dataset.mapping().len(),
        query_frames: dataset.query().len(),
        width: kc.width,
        height: kc.height,
        colour_fx: kc.fx,
        colour_fy: kc.fy,
        colour_cx: kc.cx,
        colour_cy: kc.cy,
        depth_width: kd.width,
        depth_height: kd.height,
        depth_fx: kd.fx,
        depth_fy: kd.fy,
        depth_cx: kd.cx,
        depth_cy: kd.cy,
        registered: first.t_colour_depth == neuraloc_geometry::Pose::identity(),
        depth_scale: first.depth_encoding.scale,
        invalid_depth: first.depth_encoding.invalid.clone(),
        depth_min: stats.depth.min,
        depth_median: stats.depth.median,
        depth_max: stats.depth.max,
        valid_depth_fraction: stats.depth.valid_fraction,
        trajectory_length: stats.trajectory_length,
        bounds_min: stats.bounds.min,
        bounds_max: stats.bounds.max,
        warnings: dataset.warnings().to_vec(),
    })
}

impl DatasetSummary {
    /// Human-readable lines.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let v3 = |v: &[f64; 3]| format!("({:.2}, {:.2}, {:.2})", v[0], v[1], v[2]);
        s += &format!("format:          {}\n", self.format);
        if let Some(root) = &self.root {
            s += &format!("folder:          {root}\n");
        }
        s += &format!(
            "frames:          {} mapping, {} query\n",
            self.mapping_frames, self.query_frames
        );
        s += &format!(
            "colour camera:   {}x{}  fx {:.2} fy {:.2} cx {:.2} cy {:.2}\n",
            self.width, self.height, self.colour_fx, self.colour_fy, self.colour_cx, self.colour_cy
        );
        s += &format!(
            "depth camera:    {}x{}  fx {:.2} fy {:.2} cx {:.2} cy {:.2}{}\n",
            self.depth_width,
            self.depth_height,
            self.depth_fx,
            self.depth_fy,
            self.depth_cx,
            self.depth_cy,
            if self.registered {
                ""
            } else {
                "  (with a depth-to-colour extrinsic)"
            }
        );
        s += &format!(
            "depth:           {} per metre, invalid {:?}; range {:.2} - {:.2} m (median {:.2}), {:.0}% valid\n",
            self.depth_scale,
            self.invalid_depth,
            self.depth_min,
            self.depth_max,
            self.depth_median,
            100.0 * self.valid_depth_fraction
        );
        s += &format!("trajectory:      {:.2} m\n", self.trajectory_length);
        s += &format!(
            "scene bounds:    {} - {} m\n",
            v3(&self.bounds_min),
            v3(&self.bounds_max)
        );
        // Warnings are not repeated here: the reader already printed each one to stderr.
        s
    }
}
