//! Scoring any pose estimates against any ground truth, both in the field's exchange format
//! (`NAME qw qx qy qz tx ty tz`, world to camera: [`neuraloc_data::pose_list`]), the way the
//! literature scores 7-Scenes: every frame of the truth is a query, a frame without an
//! estimate is a failure (infinite error), the translation error is the distance between the
//! camera centres and the rotation error the angle of `R_est R_gt^T`. `neuraloc evaluate`
//! writes its estimates in that format, so that ours and the published estimates of other
//! methods are scored by one piece of code.

use std::path::{Path, PathBuf};

use neuraloc_data::{frame_key, PoseEntry, PoseList, PoseProvenance};
use serde::Serialize;

use crate::evaluate::plot;
use crate::evaluate::record::QueryRecord;
use crate::geometry::metrics::{median_with_failures, pose_error, RECALL_THRESHOLDS};
use crate::geometry::pose::pose_from_quaternion;

/// One frame's errors (`None`: no estimate).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ScoredFrame {
    pub name: String,
    pub t_cm: Option<f64>,
    pub r_deg: Option<f64>,
}

/// The share of frames within a (cm, deg) threshold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Recall {
    pub cm: f64,
    pub deg: f64,
    pub recall: f64,
}

/// The score of one estimate file against one truth file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ScoreReport {
    pub estimates: PathBuf,
    pub truth: PathBuf,
    /// Frames of the truth (the queries).
    pub frames: usize,
    /// Frames of the truth without an estimate (failures).
    pub missing: usize,
    /// Estimates of frames the truth does not have (ignored).
    pub extra: usize,
    /// Medians over all frames, failures infinite; `None` when the median is a failure.
    pub median_t_cm: Option<f64>,
    pub median_r_deg: Option<f64>,
    pub recalls: Vec<Recall>,
    pub per_frame: Vec<ScoredFrame>,
}

/// Camera-to-world poses (`[qw, qx, qy, qz, tx, ty, tz]`) of named frames as a pose list, in
/// the pose source's own units and names: translations divided by the scale that brought them
/// to metres, and a flat folder's frame names under the sequence its poses were matched to
/// (`seq-01/frame-000000`), so that the list scores against the source's own file.
pub fn exchange_entries<'a>(
    poses: impl IntoIterator<Item = (&'a str, [f64; 7])>,
    provenance: &PoseProvenance,
) -> Vec<PoseEntry> {
    let s = provenance.scale;
    poses
        .into_iter()
        .filter_map(|(name, [qw, qx, qy, qz, tx, ty, tz])| {
            let pose = pose_from_quaternion([tx / s, ty / s, tz / s], [qw, qx, qy, qz]).ok()?;
            let name = match &provenance.sequence {
                Some(seq) if !name.contains('/') => format!("{seq}/{name}"),
                _ => name.to_string(),
            };
            Some(PoseEntry {
                name,
                pose,
                focal: None,
            })
        })
        .collect()
}

/// An evaluation's estimates as a pose list ([`exchange_entries`]); failed queries have no line.
pub fn estimates_of(records: &[QueryRecord], provenance: &PoseProvenance) -> Vec<PoseEntry> {
    exchange_entries(
        records
            .iter()
            .filter_map(|r| Some((r.name.as_str(), r.estimate?))),
        provenance,
    )
}

/// Writes `out/estimates.txt` (the estimates of `results`) and `out/truth.txt` (its queries'
/// ground truth) in the exchange format, each atomically; gives each path with its entries.
pub fn write_exchange_files(
    results: &super::Results,
    provenance: &PoseProvenance,
    out: &Path,
) -> Result<[(std::path::PathBuf, Vec<PoseEntry>); 2], neuraloc_data::DataError> {
    let files = [
        (
            out.join("estimates.txt"),
            estimates_of(&results.records, provenance),
        ),
        (
            out.join("truth.txt"),
            truths_of(&results.records, provenance),
        ),
    ];
    for (path, entries) in &files {
        neuraloc_data::pose_list::write_pose_list(path, entries)?;
    }
    Ok(files)
}

/// An evaluation's ground truth as a pose list ([`exchange_entries`]).
pub fn truths_of(records: &[QueryRecord], provenance: &PoseProvenance) -> Vec<PoseEntry> {
    exchange_entries(
        records.iter().map(|r| (r.name.as_str(), r.truth)),
        provenance,
    )
}

/// The default thresholds: those of the evaluation report.
pub fn default_thresholds() -> Vec<(f64, f64)> {
    RECALL_THRESHOLDS.to_vec()
}

/// Scores `estimates` against `truth` at the (cm, deg) `thresholds`. Translations are taken in
/// the files' own units (centimetres are hundredths of them).
pub fn score(estimates: &PoseList, truth: &PoseList, thresholds: &[(f64, f64)]) -> ScoreReport {
    let per_frame: Vec<ScoredFrame> = truth
        .entries
        .iter()
        .map(|t| {
            let e = estimates.get(frame_key(&t.name));
            let err = e.map(|e| pose_error(&e.pose, &t.pose));
            ScoredFrame {
                name: t.name.clone(),
                t_cm: err.map(|e| e.trans_cm),
                r_deg: err.map(|e| e.rot_deg),
            }
        })
        .collect();
    let extra = estimates.keys().filter(|k| truth.get(k).is_none()).count();
    let n = per_frame.len().max(1) as f64;
    let recalls = thresholds
        .iter()
        .map(|&(cm, deg)| Recall {
            cm,
            deg,
            recall: per_frame
                .iter()
                .filter(|f| f.t_cm.is_some_and(|t| t <= cm) && f.r_deg.is_some_and(|r| r <= deg))
                .count() as f64
                / n,
        })
        .collect();
    let t: Vec<Option<f64>> = per_frame.iter().map(|f| f.t_cm).collect();
    let r: Vec<Option<f64>> = per_frame.iter().map(|f| f.r_deg).collect();
    ScoreReport {
        estimates: estimates.path.clone(),
        truth: truth.path.clone(),
        frames: per_frame.len(),
        missing: per_frame.iter().filter(|f| f.t_cm.is_none()).count(),
        extra,
        median_t_cm: median_with_failures(&t),
        median_r_deg: median_with_failures(&r),
        recalls,
        per_frame,
    }
}

impl ScoreReport {
    /// A markdown table row set: one line per figure.
    pub fn markdown(&self) -> String {
        let fmt = |v: Option<f64>, d: usize| v.map_or("inf".to_string(), |v| format!("{v:.d$}"));
        let mut s = format!(
            "Estimates `{}` against `{}`: {} frames, {} without an estimate (failures), {} estimates of other frames ignored.\n\n",
            self.estimates.display(),
            self.truth.display(),
            self.frames,
            self.missing,
            self.extra
        );
        s += "| median t (cm) | median R (deg) |";
        for r in &self.recalls {
            s += &format!(" {}cm/{}deg % |", r.cm, r.deg);
        }
        s += "\n|---:|---:|";
        for _ in &self.recalls {
            s += "---:|";
        }
        s += &format!(
            "\n| {} | {} |",
            fmt(self.median_t_cm, 2),
            fmt(self.median_r_deg, 3)
        );
        for r in &self.recalls {
            s += &format!(" {:.1} |", 100.0 * r.recall);
        }
        s.push('\n');
        s
    }

    /// The cumulative distribution of the translation (0-10 cm) and rotation (0-5 deg) errors,
    /// as SVG.
    pub fn cdf_svg(&self, label: &str) -> Result<String, String> {
        plot::error_cdf_svg(
            "Cumulative localization error",
            &[plot::CdfSeries {
                label,
                colour: plot::PALETTE[0],
                t_cm: self.per_frame.iter().filter_map(|f| f.t_cm).collect(),
                r_deg: self.per_frame.iter().filter_map(|f| f.r_deg).collect(),
                frames: self.per_frame.len(),
            }],
        )
    }

    /// Writes `score.json`, `score.md` and `error_cdf.svg` (its curve labelled `label`) into
    /// `out` (created).
    pub fn write(&self, out: &Path, label: &str) -> std::io::Result<()> {
        std::fs::create_dir_all(out)?;
        let json = serde_json::to_vec_pretty(self).expect("the score serialises");
        neuraloc_util::fs::write_atomically(&out.join("score.json"), &json)?;
        neuraloc_util::fs::write_atomically(&out.join("score.md"), self.markdown().as_bytes())?;
        let svg = self.cdf_svg(label).map_err(std::io::Error::other)?;
        neuraloc_util::fs::write_atomically(&out.join("error_cdf.svg"), svg.as_bytes())
    }
}
