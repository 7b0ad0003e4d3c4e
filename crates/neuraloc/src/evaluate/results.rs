//! `results.json`: one record per query (estimate, ground truth, errors, matches, timings) and
//! the summary the literature reports (medians with failures counted as infinite, recalls at the
//! standard thresholds), plus map size, mapping time and localization time.
//!
//! JSON has no infinity, so a median that is infinite (more than half the queries failed) is
//! written as `null`, and a failed query's errors are `null` too.

use crate::evaluate::truth::OtherTruth;
use crate::geometry::metrics::{summarize, PoseErrorMetric, SceneSummary};
use serde::{Deserialize, Serialize};

pub use super::record::QueryRecord;
use super::retrieval::{retrieval_quality, RetrievalQuality};
use crate::data::Dataset;
use crate::localize::LocalizationMap;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Why results could not be built, written or read.
#[derive(Debug, thiserror::Error)]
pub enum ResultsError {
    #[error("the split has no queries: nothing to evaluate")]
    Empty,
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a neuraloc results file: {source}")]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
}

/// The contents of `results.json` for one variant (the main method or one ablation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Results {
    /// Which method or ablation produced these results.
    pub variant: String,
    /// The map file evaluated.
    pub map: String,
    /// The split evaluated.
    pub split: String,
    /// Query count, failures, median errors and recalls (flattened: the same JSON keys as
    /// the metrics module's summary, `null` medians when infinite).
    #[serde(flatten)]
    pub summary: SceneSummary,
    /// Size of the map file in bytes.
    pub map_bytes: u64,
    /// Mapping time from the map's sidecar (`null` when the sidecar does not say).
    pub mapping_seconds: Option<f64>,
    /// Median and 95th percentile of the per-query localization time, all stages, failures
    /// included.
    pub localize_ms_median: f64,
    pub localize_ms_p95: f64,
    /// Median milliseconds per stage over the queries.
    pub stage_ms_median: BTreeMap<String, f64>,
    /// The ground truth the errors are measured against (the pose source, its files and
    /// scale), when it is not the dataset's own poses.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_truth: Option<String>,
    /// The same estimates scored under other ground truths (`evaluate --truth`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub other_truths: Vec<OtherTruth>,
    /// Retrieval judged by surface overlap (when the dataset has the map's frames and depth).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retrieval: Option<RetrievalQuality>,
    pub records: Vec<QueryRecord>,
    /// Further variants evaluated in the same run (ablations, the baseline map), each with its
    /// own records; empty inside those variants.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub variants: Vec<Results>,
}

impl Results {
    /// Summarises the records of one variant. An empty list is an error: a table row over no
    /// queries would report a recall of 0 that means nothing.
    pub fn from_records(
        variant: impl Into<String>,
        map: impl Into<String>,
        split: impl Into<String>,
        map_bytes: u64,
        mapping_seconds: Option<f64>,
        records: Vec<QueryRecord>,
    ) -> Result<Self, ResultsError> {
        if records.is_empty() {
            return Err(ResultsError::Empty);
        }
        let errors: Vec<Option<PoseErrorMetric>> = records.iter().map(|r| r.error()).collect();
        let times: Vec<f64> = records.iter().map(|r| r.total_ms).collect();
        let mut stage_names: Vec<&String> =
            records.iter().flat_map(|r| r.stage_ms.keys()).collect();
        stage_names.sort();
        stage_names.dedup();
        let stage_ms_median = stage_names
            .into_iter()
            .map(|name| {
                let v: Vec<f64> = records
                    .iter()
                    .map(|r| r.stage_ms.get(name).copied().unwrap_or(0.0))
                    .collect();
                (name.clone(), percentile(&v, 0.5))
            })
            .collect();
        Ok(Self {
            variant: variant.into(),
            map: map.into(),
            split: split.into(),
            summary: summarize(&errors),
            map_bytes,
            mapping_seconds,
            localize_ms_median: percentile(&times, 0.5),
            localize_ms_p95: percentile(&times, 0.95),
            stage_ms_median,
            ground_truth: None,
            other_truths: Vec::new(),
            retrieval: None,
            records,
            variants: Vec::new(),
        })
    }

    /// This variant followed by the nested ones: the rows of the report's table.
    pub fn all_variants(&self) -> Vec<&Results> {
        std::iter::once(self).chain(self.variants.iter()).collect()
    }

    /// Writes pretty JSON atomically (temporary file in the same folder, then rename).
    pub fn write_json(&self, path: &Path) -> Result<(), ResultsError> {
        let text = serde_json::to_vec_pretty(self).expect("results serialise");
        write_atomic(path, &text).map_err(|source| ResultsError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    pub fn read_json(path: &Path) -> Result<Self, ResultsError> {
        let bytes = std::fs::read(path).map_err(|source| ResultsError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_slice(&bytes).map_err(|source| ResultsError::Parse {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Nearest-rank percentile (q in 0..=1) of finite values; 0 for an empty list.
pub fn percentile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    crate::geometry::metrics::nearest_rank(&v, q)
}

/// Writes `bytes` to `path` atomically (see [`neuraloc_util::fs`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    neuraloc_util::fs::write_atomically(path, bytes)
}

/// Scores the retrievals of `results[0]` (every variant of one run retrieves the same
/// keyframes: they share the query features) and attaches the score to each of them.
pub fn attach_retrieval_quality(
    results: &mut [Results],
    map: &dyn LocalizationMap,
    dataset: &dyn Dataset,
) {
    let Some(first) = results.first() else {
        return;
    };
    let q = retrieval_quality(dataset, map, &first.records);
    for r in results.iter_mut() {
        r.retrieval = q.clone();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use nalgebra::{Isometry3, Vector3};

    fn record(name: &str, truth: &Pose, offset_cm: Option<f64>, ms: f64) -> QueryRecord {
        let est = match offset_cm {
            Some(cm) => {
                let mut p = *truth;
                p.translation.vector.x += cm / 100.0;
                Ok(p)
            }
            None => Err("too few inliers".to_string()),
        };
        let mut stages = BTreeMap::new();
        stages.insert("pnp".to_string(), ms / 2.0);
        QueryRecord::new(name, est, truth, 50, 100, vec![3], ms, stages)
    }

    #[test]
    fn summary_counts_failures_as_infinite_and_times_include_them() {
        let truth = Isometry3::new(Vector3::new(1.0, 0.0, 2.0), Vector3::new(0.0, 0.3, 0.0));
        let records = vec![
            record("a", &truth, Some(0.5), 10.0),
            record("b", &truth, Some(3.0), 20.0),
            record("c", &truth, None, 30.0),
            record("d", &truth, None, 40.0),
        ];
        let r = Results::from_records("full", "m.nlmap", "dev", 1234, Some(5.0), records).unwrap();
        assert_eq!(r.summary.queries, 4);
        assert_eq!(r.summary.failures, 2);
        // Two of four are infinite: the even median averages 3.0 and inf.
        assert_eq!(r.summary.median_t_cm, None);
        assert!((r.summary.recall_1cm_1deg - 0.25).abs() < 1e-12);
        assert!((r.summary.recall_5cm_5deg - 0.5).abs() < 1e-12);
        assert_eq!(r.localize_ms_median, 20.0);
        assert_eq!(r.localize_ms_p95, 40.0);
        assert_eq!(r.stage_ms_median["pnp"], 10.0);
        let e = r.records[1].error().unwrap();
        assert!((e.trans_cm - 3.0).abs() < 1e-9 && e.rot_deg.abs() < 1e-6);
    }

    #[test]
    fn json_schema_has_the_required_keys_and_round_trips() {
        let truth = Pose::identity();
        let records = vec![
            record("a", &truth, Some(1.5), 5.0),
            record("b", &truth, None, 7.0),
        ];
        let mut r = Results::from_records("full", "m", "s", 10, None, records.clone()).unwrap();
        r.variants
            .push(Results::from_records("nn", "m", "s", 10, None, records).unwrap());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("results.json");
        r.write_json(&path).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        for key in [
            "queries",
            "failures",
            "median_t_cm",
            "median_r_deg",
            "recall_1cm_1deg",
            "recall_2cm_2deg",
            "recall_5cm_5deg",
            "recall_10cm_5deg",
            "map_bytes",
            "mapping_seconds",
            "localize_ms_median",
            "localize_ms_p95",
            "records",
        ] {
            assert!(v.get(key).is_some(), "missing key {key}");
        }
        assert_eq!(v["records"][1]["t_cm"], serde_json::Value::Null);
        assert_eq!(v["variants"][0]["variant"], "nn");
        assert_eq!(Results::read_json(&path).unwrap(), r);
        // No temporary file is left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn empty_split_and_foreign_file_are_clear_errors() {
        let e = Results::from_records("full", "m", "s", 0, None, vec![]).unwrap_err();
        assert!(e.to_string().contains("no queries"));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.json");
        std::fs::write(&path, b"{\"hello\": 1}").unwrap();
        let e = Results::read_json(&path).unwrap_err().to_string();
        assert!(
            e.contains("x.json") && e.contains("not a neuraloc results file"),
            "{e}"
        );
    }

    #[test]
    fn percentile_is_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.95), 95.0);
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&[], 0.5), 0.0);
    }
}
