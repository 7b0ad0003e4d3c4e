//! Pose metrics as the localization literature reports them: rotation error (angle of
//! R_est R_gt^T, degrees), translation error (distance between camera centres, centimetres),
//! per-scene medians with failed queries counted as infinite error, recall at thresholds, and
//! averages over scenes, as JSON-ready structs and a markdown table.

use crate::Pose;
use serde::{Deserialize, Serialize};

/// The (cm, deg) thresholds at which recall is reported.
pub const RECALL_THRESHOLDS: [(f64, f64); 4] = [(1.0, 1.0), (2.0, 2.0), (5.0, 5.0), (10.0, 5.0)];

/// Error of one estimated camera pose against its ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseErrorMetric {
    pub rot_deg: f64,
    pub trans_cm: f64,
}

/// Rotation and translation error between two camera-to-world poses. The translation error is
/// the distance between the camera centres (which for camera-to-world poses are the
/// translations).
pub fn pose_error(estimate: &Pose, truth: &Pose) -> PoseErrorMetric {
    let r_delta = estimate.rotation * truth.rotation.inverse();
    // `angle()` is computed from the quaternion and is accurate near zero, unlike acos of the
    // trace.
    let rot_deg = r_delta.angle().to_degrees();
    let trans_cm = (estimate.translation.vector - truth.translation.vector).norm() * 100.0;
    PoseErrorMetric { rot_deg, trans_cm }
}

/// Summary of one scene's queries. Failures (no pose) count as infinite error in the medians
/// and as misses in the recalls.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSummary {
    pub queries: usize,
    pub failures: usize,
    /// Median translation error in cm; `None` (JSON null) when the median is a failure.
    pub median_t_cm: Option<f64>,
    pub median_r_deg: Option<f64>,
    pub recall_1cm_1deg: f64,
    pub recall_2cm_2deg: f64,
    pub recall_5cm_5deg: f64,
    pub recall_10cm_5deg: f64,
}

/// Nearest-rank quantile (`q` in 0..=1) of values already sorted ascending; NaN when empty.
pub fn nearest_rank(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

/// Median of `values`; NaN when there are none. For an even count the mean of the two middle
/// values is used.
pub fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// [`median`] with `None` standing for +infinity; `None` when the median itself is infinite or
/// there are no values.
pub fn median_with_failures(values: &[Option<f64>]) -> Option<f64> {
    let m = median(values.iter().map(|v| v.unwrap_or(f64::INFINITY)).collect());
    m.is_finite().then_some(m)
}

/// Summarises one scene: one entry per query, `None` for a failed query.
pub fn summarize(errors: &[Option<PoseErrorMetric>]) -> SceneSummary {
    let queries = errors.len();
    let failures = errors.iter().filter(|e| e.is_none()).count();
    let t: Vec<Option<f64>> = errors.iter().map(|e| e.map(|e| e.trans_cm)).collect();
    let r: Vec<Option<f64>> = errors.iter().map(|e| e.map(|e| e.rot_deg)).collect();
    let recall = |(cm, deg): (f64, f64)| {
        if queries == 0 {
            return 0.0;
        }
        let hits = errors
            .iter()
            .flatten()
            .filter(|e| e.trans_cm <= cm && e.rot_deg <= deg)
            .count();
        hits as f64 / queries as f64
    };
    SceneSummary {
        queries,
        failures,
        median_t_cm: median_with_failures(&t),
        median_r_deg: median_with_failures(&r),
        recall_1cm_1deg: recall(RECALL_THRESHOLDS[0]),
        recall_2cm_2deg: recall(RECALL_THRESHOLDS[1]),
        recall_5cm_5deg: recall(RECALL_THRESHOLDS[2]),
        recall_10cm_5deg: recall(RECALL_THRESHOLDS[3]),
    }
}

/// Average of scene summaries: medians and recalls averaged over scenes (the way the tables of
/// the literature average), counts summed. A scene whose median is infinite makes the average
/// median infinite (`None`).
pub fn average_over_scenes(scenes: &[SceneSummary]) -> SceneSummary {
    let n = scenes.len().max(1) as f64;
    let mean_opt = |f: &dyn Fn(&SceneSummary) -> Option<f64>| {
        let vals: Option<Vec<f64>> = scenes.iter().map(f).collect();
        vals.filter(|v| !v.is_empty())
            .map(|v| v.iter().sum::<f64>() / v.len() as f64)
    };
    let mean = |f: &dyn Fn(&SceneSummary) -> f64| scenes.iter().map(f).sum::<f64>() / n;
    SceneSummary {
        queries: scenes.iter().map(|s| s.queries).sum(),
        failures: scenes.iter().map(|s| s.failures).sum(),
        median_t_cm: mean_opt(&|s| s.median_t_cm),
        median_r_deg: mean_opt(&|s| s.median_r_deg),
        recall_1cm_1deg: mean(&|s| s.recall_1cm_1deg),
        recall_2cm_2deg: mean(&|s| s.recall_2cm_2deg),
        recall_5cm_5deg: mean(&|s| s.recall_5cm_5deg),
        recall_10cm_5deg: mean(&|s| s.recall_10cm_5deg),
    }
}

/// A markdown table with one row per (name, summary).
pub fn markdown_table(rows: &[(String, SceneSummary)]) -> String {
    let fmt = |v: Option<f64>, digits: usize| match v {
        Some(v) => format!("{v:.digits$}"),
        None => "inf".to_string(),
    };
    let pct = |v: f64| format!("{:.1}", 100.0 * v);
    let mut out = String::from(
        "| scene | queries | failures | median t (cm) | median R (deg) | 1cm/1deg % | 2cm/2deg % | 5cm/5deg % | 10cm/5deg % |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (name, s) in rows {
        out.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            s.queries,
            s.failures,
            fmt(s.median_t_cm, 2),
            fmt(s.median_r_deg, 3),
            pct(s.recall_1cm_1deg),
            pct(s.recall_2cm_2deg),
            pct(s.recall_5cm_5deg),
            pct(s.recall_10cm_5deg),
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Vector3};

    #[test]
    fn errors_of_known_perturbation() {
        let truth = Isometry3::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.1, 0.2, 0.3));
        let delta = Isometry3::new(Vector3::zeros(), Vector3::new(0.0, 0.0, 2f64.to_radians()));
        // Rotate about the camera centre, then move the centre by 5 cm.
        let mut est = truth;
        est.rotation = delta.rotation * truth.rotation;
        est.translation.vector += Vector3::new(0.03, 0.0, 0.04);
        let e = pose_error(&est, &truth);
        assert!((e.rot_deg - 2.0).abs() < 1e-9, "{e:?}");
        assert!((e.trans_cm - 5.0).abs() < 1e-9, "{e:?}");
        let zero = pose_error(&truth, &truth);
        assert!(zero.rot_deg.abs() < 1e-6 && zero.trans_cm.abs() < 1e-12);
    }

    #[test]
    fn failures_count_as_infinite() {
        let e = |t, r| {
            Some(PoseErrorMetric {
                trans_cm: t,
                rot_deg: r,
            })
        };
        let s = summarize(&[e(0.5, 0.5), e(1.5, 1.5), None]);
        assert_eq!(s.failures, 1);
        assert_eq!(s.median_t_cm, Some(1.5));
        assert!((s.recall_1cm_1deg - 1.0 / 3.0).abs() < 1e-12);
        assert!((s.recall_2cm_2deg - 2.0 / 3.0).abs() < 1e-12);
        let s = summarize(&[e(0.5, 0.5), None, None]);
        assert_eq!(s.median_t_cm, None);
        let avg = average_over_scenes(&[summarize(&[e(1.0, 1.0)]), summarize(&[e(3.0, 2.0)])]);
        assert_eq!(avg.median_t_cm, Some(2.0));
        assert_eq!(avg.queries, 2);
        assert!(markdown_table(&[("a".into(), avg)]).contains("| a | 2 | 0 | 2.00 |"));
    }

    #[test]
    fn even_median_and_empty() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(Vec::new()).is_nan());
        assert_eq!(median_with_failures(&[Some(1.0), Some(3.0)]), Some(2.0));
        assert_eq!(median_with_failures(&[]), None);
        assert_eq!(summarize(&[]).recall_5cm_5deg, 0.0);
    }
}
