//! How well retrieval did on a split, judged by geometry rather than by the final pose: for
//! each query, the share of its measured surface that the retrieved keyframe sees (query depth
//! back-projected and reprojected into the keyframe's depth, kept where that depth agrees;
//! `neuraloc_features::retrieval`), against the best keyframe of the map. It tells a retrieval
//! failure from a matching or PnP failure, and compares global descriptors (VLAD, GeM) on the
//! same map.
//!
//! It needs the mapping frames of the map in the dataset (matched by keyframe name) and depth
//! for the queries; without them there is no score (`None`), not an error.

use super::record::QueryRecord;
use crate::data::{Dataset, FrameInfo};
use crate::localize::LocalizationMap;
use neuraloc_features::retrieval::{score_retrieval, OverlapOptions, QuerySurface};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// A retrieved frame "shares surface" when it sees at least this share of the query's.
pub const MIN_SHARED: f64 = 0.1;

/// Retrieval against the surface-overlap ground truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetrievalQuality {
    /// Queries scored (those that reached retrieval and have depth).
    pub queries: usize,
    /// Share of queries whose top-1 keyframe sees >= 10 % of their surface.
    pub top1_shares_surface: f64,
    /// Share of queries whose top-1 keyframe is the one that sees most of their surface.
    pub top1_is_best: f64,
    /// Mean of overlap(top-1) / overlap(best keyframe).
    pub top1_relative_overlap: f64,
    /// Share of queries for which one of the retrieved keyframes sees >= 10 %.
    pub any_retrieved_shares_surface: f64,
    /// Maps of several submaps: the share of the localized queries whose answer's submap has
    /// no keyframe that sees >= 10 % of their surface (among queries that some keyframe of the
    /// map sees): the pose was sought in the wrong place. `None` for a map of one submap.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wrong_submap: Option<f64>,
}

/// Scores the retrievals recorded in `records` (one query each) against the geometry of
/// `dataset`; `None` when the map's keyframes are not the dataset's mapping frames or no query
/// has depth.
pub fn retrieval_quality(
    dataset: &dyn Dataset,
    map: &dyn LocalizationMap,
    records: &[QueryRecord],
) -> Option<RetrievalQuality> {
    let by_name: HashMap<&str, &FrameInfo> = dataset
        .mapping()
        .iter()
        .chain(dataset.query())
        .map(|f| (f.name.as_str(), f))
        .collect();
    let keyframes: Vec<&FrameInfo> = (0..map.num_keyframes())
        .map(|i| by_name.get(map.keyframe(i).name).copied())
        .collect::<Option<_>>()?;
    let opts = OverlapOptions::default();
    let ref_depth: Vec<Vec<f32>> = keyframes
        .par_iter()
        .map(|f| dataset.load_depth(f).ok())
        .collect::<Option<_>>()?;
    let rows: Vec<(Vec<usize>, Vec<f64>, Option<usize>)> = records
        .par_iter()
        .filter(|r| !r.retrieved.is_empty())
        .filter_map(|r| {
            let info = by_name.get(r.name.as_str())?;
            let depth = dataset.load_depth(info).ok()?;
            let s = QuerySurface::new(info, &depth, opts);
            if s.is_empty() {
                return None;
            }
            let row = keyframes
                .iter()
                .zip(&ref_depth)
                .map(|(k, d)| s.seen_by(k, d, opts))
                .collect();
            Some((r.retrieved.clone(), row, r.submap.filter(|_| r.success)))
        })
        .collect();
    if rows.is_empty() {
        return None;
    }
    let top1: Vec<usize> = rows.iter().map(|r| r.0[0]).collect();
    let overlap: Vec<Vec<f64>> = rows.iter().map(|r| r.1.clone()).collect();
    let s = score_retrieval(&top1, &overlap, MIN_SHARED);
    let any = rows
        .iter()
        .filter(|(ret, row, _)| {
            ret.iter()
                .any(|&k| row.get(k).is_some_and(|&v| v > MIN_SHARED))
        })
        .count();
    // A submap is right when one of its keyframes sees the query.
    let judged: Vec<bool> = rows
        .iter()
        .filter(|(_, row, _)| row.iter().any(|&v| v > MIN_SHARED))
        .filter_map(|(_, row, submap)| {
            let s = (*submap)?;
            Some(
                row.iter()
                    .enumerate()
                    .any(|(k, &v)| v > MIN_SHARED && map.submap_of(k) == s),
            )
        })
        .collect();
    let wrong_submap = (map.num_submaps() > 1 && !judged.is_empty())
        .then(|| judged.iter().filter(|&&right| !right).count() as f64 / judged.len() as f64);
    Some(RetrievalQuality {
        wrong_submap,
        queries: rows.len(),
        top1_shares_surface: s.shares_surface,
        top1_is_best: s.best_found,
        top1_relative_overlap: s.mean_relative_overlap,
        any_retrieved_shares_surface: any as f64 / rows.len() as f64,
    })
}
