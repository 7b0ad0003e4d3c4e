//! Settings derived from the data rather than tuned to one scene: the scene bounds (robust
//! percentiles of the mapping frames' back-projected depth, plus a margin), the depth range,
//! and the trajectory length.

use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::Dataset;
use crate::error::{DataError, Result};
use crate::frame::{back_project_world, FrameInfo};

/// An axis-aligned box in world coordinates (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneBounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl SceneBounds {
    pub fn extent(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.max[i] - self.min[i])
    }
    pub fn centre(&self) -> Point3<f64> {
        Point3::new(
            0.5 * (self.min[0] + self.max[0]),
            0.5 * (self.min[1] + self.max[1]),
            0.5 * (self.min[2] + self.max[2]),
        )
    }
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }
}

/// The range of measured depth (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthRange {
    /// Low percentile of the valid depth values.
    pub min: f64,
    pub median: f64,
    /// High percentile of the valid depth values.
    pub max: f64,
    /// Fraction of depth pixels with a measurement.
    pub valid_fraction: f64,
}

/// What [`dataset_stats`] samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StatsOptions {
    /// At most this many mapping frames are read, evenly spaced.
    pub max_frames: usize,
    /// About this many depth pixels are sampled per frame (a regular grid).
    pub points_per_frame: usize,
    /// Percentile (0-100) kept at each end: points beyond are treated as outliers.
    pub outlier_percentile: f64,
    /// Margin added on each side, as a fraction of the robust extent.
    pub margin_fraction: f64,
}

impl Default for StatsOptions {
    fn default() -> Self {
        Self {
            max_frames: 60,
            points_per_frame: 5000,
            outlier_percentile: 0.5,
            margin_fraction: 0.05,
        }
    }
}

/// Scene bounds, depth range and trajectory length of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DatasetStats {
    pub bounds: SceneBounds,
    pub depth: DepthRange,
    /// Sum of the camera-centre steps between consecutive frames of each sequence (metres).
    pub trajectory_length: f64,
}

/// Sum of camera-centre distances between consecutive frames of the same sequence.
pub fn trajectory_length(frames: &[&FrameInfo]) -> f64 {
    frames
        .windows(2)
        .filter(|w| w[0].sequence == w[1].sequence)
        .map(|w| (w[1].centre() - w[0].centre()).norm())
        .sum()
}

/// The value at percentile `p` (0-100) of `values` (reorders them).
fn percentile(values: &mut [f32], p: f64) -> f64 {
    let n = values.len();
    let rank = ((p / 100.0) * (n - 1) as f64).round() as usize;
    let (_, v, _) = values.select_nth_unstable_by(rank.min(n - 1), |a, b| a.total_cmp(b));
    *v as f64
}

/// Reads (a subsample of) the mapping frames' depth and derives bounds and depth range.
pub fn dataset_stats(dataset: &dyn Dataset, options: StatsOptions) -> Result<DatasetStats> {
    let mapping = dataset.mapping();
    if mapping.is_empty() {
        return Err(DataError::Setting(
            "the dataset has no mapping frames to derive scene bounds from".into(),
        ));
    }
    let count = options.max_frames.clamp(1, mapping.len());
    let chosen: Vec<&FrameInfo> = (0..count)
        .map(|i| &mapping[i * mapping.len() / count])
        .collect();
    let per_frame: Vec<(Vec<[f32; 3]>, Vec<f32>, usize)> = chosen
        .par_iter()
        .map(|info| {
            let depth = dataset.load_depth(info)?;
            let pixels = (info.k_depth.width as usize) * (info.k_depth.height as usize);
            let stride = ((pixels as f64 / options.points_per_frame.max(1) as f64).sqrt())
                .floor()
                .max(1.0) as u32;
            let points = back_project_world(info, &depth, stride);
            let valid: Vec<f32> = depth
                .iter()
                .step_by(stride as usize)
                .copied()
                .filter(|&z| z > 0.0)
                .collect();
            let valid_total = depth.iter().filter(|&&z| z > 0.0).count();
            Ok((points, valid, valid_total))
        })
        .collect::<Result<_>>()?;

    let total_pixels: usize = chosen
        .iter()
        .map(|i| (i.k_depth.width as usize) * (i.k_depth.height as usize))
        .sum();
    let valid_total: usize = per_frame.iter().map(|f| f.2).sum();
    let mut depths: Vec<f32> = per_frame.iter().flat_map(|f| f.1.iter().copied()).collect();
    if depths.is_empty() {
        return Err(DataError::Setting(
            "the mapping frames have no valid depth measurement".into(),
        ));
    }
    let lo = options.outlier_percentile;
    let hi = 100.0 - options.outlier_percentile;
    let depth = DepthRange {
        min: percentile(&mut depths, lo),
        median: percentile(&mut depths, 50.0),
        max: percentile(&mut depths, hi),
        valid_fraction: valid_total as f64 / total_pixels as f64,
    };
    let mut min = [0.0; 3];
    let mut max = [0.0; 3];
    let mut axis: Vec<f32> = Vec::with_capacity(per_frame.iter().map(|f| f.0.len()).sum());
    for a in 0..3 {
        axis.clear();
        axis.extend(per_frame.iter().flat_map(|f| f.0.iter().map(|p| p[a])));
        let (l, h) = (percentile(&mut axis, lo), percentile(&mut axis, hi));
        // Cameras must be inside the bounds as well as the surfaces they see.
        let (cl, ch) = mapping
            .iter()
            .map(|f| f.centre()[a])
            .fold((l, h), |(l, h), c| (l.min(c), h.max(c)));
        let margin = options.margin_fraction * (ch - cl);
        min[a] = cl - margin;
        max[a] = ch + margin;
    }
    let all = dataset.all_frames();
    Ok(DatasetStats {
        bounds: SceneBounds { min, max },
        depth,
        trajectory_length: trajectory_length(&all),
    })
}
