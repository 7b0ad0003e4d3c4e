//! The textual forms of localization's inputs and outputs that the command-line tool and the
//! HTTP service share: camera intrinsics written `fx,fy,cx,cy` ([`parse_intrinsics`]) and one
//! localization as JSON ([`localization_json`]).

use serde_json::{json, Value};

use super::pipeline::{Localization, LocalizationMap};
use crate::geometry::pose::pose_to_wxyz_t;

/// `fx,fy,cx,cy` as four finite numbers; the error says which part is wrong.
pub fn parse_intrinsics(s: &str) -> Result<[f64; 4], String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 4 {
        return Err(format!(
            "expected four numbers fx,fy,cx,cy, got {}",
            parts.len()
        ));
    }
    let mut out = [0.0; 4];
    for ((slot, part), name) in out.iter_mut().zip(&parts).zip(["fx", "fy", "cx", "cy"]) {
        *slot = parse_number(name, part)?;
    }
    Ok(out)
}

/// One intrinsic parameter: a finite number.
pub fn parse_number(name: &str, v: &str) -> Result<f64, String> {
    let x: f64 = v
        .trim()
        .parse()
        .map_err(|_| format!("{name}={v:?} is not a number"))?;
    if !x.is_finite() {
        return Err(format!("{name}={v:?} is not finite"));
    }
    Ok(x)
}

/// The JSON of one localization, as `neuraloc localize --json` prints it and the service
/// answers: `success`, `failure`, `t_world_cam` (4x4, camera-to-world), `qw_qx_qy_qz_tx_ty_tz`,
/// `inliers`, `matches`, `guided_matches`, `keypoints`, `candidates`, `retrieved` (index, name, score),
/// `submap` (the submap the answer is from) and `submap_attempts` (each submap tried, with its
/// `inliers`, its first PnP's `matched_inliers` and, when poses from several submaps were
/// verified, its `agreement`), `prior` (with a prior pose: `kept` or `fell_back`, else null),
/// `stage_ms` and `total_ms`.
pub fn localization_json(map: &dyn LocalizationMap, l: &Localization) -> Value {
    let matrix = l.pose.map(|p| {
        let m = p.to_homogeneous();
        (0..4)
            .map(|r| (0..4).map(|c| m[(r, c)]).collect::<Vec<f64>>())
            .collect::<Vec<_>>()
    });
    let retrieved: Vec<Value> = l
        .retrieved
        .iter()
        .map(|&(i, score)| json!({"index": i, "name": map.keyframe(i).name, "score": score}))
        .collect();
    json!({
        "success": l.pose.is_some(),
        "failure": l.failure,
        "t_world_cam": matrix,
        "qw_qx_qy_qz_tx_ty_tz": l.pose.map(|p| pose_to_wxyz_t(&p)),
        "inliers": l.inliers,
        "matches": l.matches,
        "guided_matches": l.guided_matches,
        "keypoints": l.keypoints,
        "candidates": l.candidates,
        "retrieved": retrieved,
        "submap": l.submap,
        "submap_attempts": l.submap_attempts,
        "prior": l.prior,
        "keyframe_correction_wxyz_t": l.correction.map(|c| pose_to_wxyz_t(&c)),
        "stage_ms": l.stage_ms,
        "total_ms": l.total_ms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_lists_name_the_bad_part() {
        assert_eq!(
            parse_intrinsics("525, 525,319.5,239.5").unwrap(),
            [525.0, 525.0, 319.5, 239.5]
        );
        assert!(parse_intrinsics("1,2,3").unwrap_err().contains("four"));
        assert!(parse_intrinsics("1,x,3,4").unwrap_err().contains("fy"));
        assert!(parse_intrinsics("1,2,inf,4")
            .unwrap_err()
            .contains("not finite"));
    }
}
