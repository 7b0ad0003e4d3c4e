//! End to end on a synthetic scene with the real networks: map the mapping frames (the explicit
//! map: same features and keypoint lifting as the neural map, no training, so it fits the test
//! budget), localize every query frame through features, retrieval, candidates, graph,
//! assignment and PnP, and check the median error; plus the bad-input cases of the issue: a map
//! of another version, an empty split, an image with no texture.
//!
//! Needs the model weights in shared/models (skipped locally without them, fails under CI).

use neuraloc::data::shared::require_shared;
use neuraloc::data::{SynthConfig, SyntheticScene};
use neuraloc::evaluate::retrieval::retrieval_quality;
use neuraloc::evaluate::{run_queries, EvalError, Results, RunEvent};
use neuraloc::localize::candidates::CandidateSettings;
use neuraloc::localize::{localize_image, open_map, LocalizeConfig, ModelFeaturizer, Variant};
use neuraloc::mapping::{build_map, MappingJob};
use std::path::Path;

fn explicit_map(scene: &SyntheticScene, models: &Path, dir: &Path) -> std::path::PathBuf {
    let mut opts = MappingJob::new(models.to_path_buf(), dir.join("cache"));
    opts.explicit = true;
    let out = dir.join("synth_explicit.nlmap");
    build_map(scene, "synthetic", "official", &opts, &out, &mut |_| {}).expect("mapping");
    out
}

/// Whether an estimate is within 5 cm of the truth (then its inliers are true matches).
fn close_to_truth(truth: &neuraloc::geometry::Pose, est: &neuraloc::geometry::Pose) -> bool {
    (truth.translation.vector - est.translation.vector).norm() < 0.05
}

#[test]
fn synthetic_scene_end_to_end_and_bad_input() {
    let Some(models) = require_shared("models") else {
        return;
    };
    let scene = SyntheticScene::new(SynthConfig::new(3, 320, 240).with_frames(24, 8)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let map_path = explicit_map(&scene, &models, dir.path());
    let opened = open_map(&map_path, CandidateSettings::default()).unwrap();
    let cfg = LocalizeConfig::default();
    let featurizer = ModelFeaturizer::for_map(
        &opened.header.features,
        &models,
        cfg.max_keypoints,
        cfg.context_scale,
    )
    .unwrap();

    // Every query frame, through every stage; the matches are kept as `--dump-matches` does.
    let mut matches = Vec::new();
    let records = run_queries(
        opened.map.as_ref(),
        &featurizer,
        &scene,
        &cfg,
        &[Variant::Full],
        None,
        &mut |event| {
            if let RunEvent::Localized {
                query,
                localization,
                ..
            } = event
            {
                matches.push((query.clone(), localization.clone()));
            }
        },
    )
    .unwrap()
    .remove(0);
    // The scene's poses are exact: the inliers of a localized query reproject at its true pose
    // near their keypoints, and they are the matches the estimate agrees with.
    assert_eq!(matches.len(), 8);
    for (info, l) in &matches {
        let Some(est) = l.pose else { continue };
        // The correspondences are those of the returned pose: the guided re-matching's when
        // its pose was kept.
        let used = if l.guided_matches > 0 {
            l.guided_matches
        } else {
            l.matches
        };
        assert_eq!(l.correspondences.len(), used);
        assert_eq!(
            l.correspondences.iter().filter(|c| c.inlier).count(),
            l.inliers
        );
        let reproj = |pose: &neuraloc::geometry::Pose, c: &neuraloc::localize::Correspondence| {
            let p = pose.inverse() * nalgebra::Point3::from(c.point.map(|v| v));
            info.k_colour.project(&p).map_or(f64::INFINITY, |px| {
                (px.x - c.pixel[0] as f64).hypot(px.y - c.pixel[1] as f64)
            })
        };
        let inliers: Vec<_> = l.correspondences.iter().filter(|c| c.inlier).collect();
        let at_estimate = inliers.iter().filter(|c| reproj(&est, c) < 8.0).count();
        assert_eq!(at_estimate, inliers.len(), "{}", info.name);
        let mut at_truth: Vec<f64> = inliers.iter().map(|c| reproj(&info.pose, c)).collect();
        at_truth.sort_by(f64::total_cmp);
        if close_to_truth(&info.pose, &est) {
            assert!(
                at_truth[at_truth.len() / 2] < 3.0,
                "{}: {at_truth:?}",
                info.name
            );
        }
    }
    let r = Results::from_records(
        "explicit",
        "synthetic",
        "official",
        opened.bytes,
        None,
        records,
    )
    .unwrap();
    eprintln!(
        "synthetic end to end: {} queries, {} failures, median {:?} cm / {:?} deg",
        r.summary.queries, r.summary.failures, r.summary.median_t_cm, r.summary.median_r_deg
    );
    assert_eq!(r.summary.queries, 8);
    let t = r
        .summary
        .median_t_cm
        .expect("more than half of the queries localized");
    let rot = r.summary.median_r_deg.unwrap();
    assert!(t < 5.0 && rot < 2.0, "median {t} cm / {rot} deg");

    // Retrieval is by VLAD with the map's codebook, and finds keyframes that see the query's
    // surface (judged by the scene's depth).
    assert!(opened.map.vlad().is_some());
    let q = retrieval_quality(&scene, opened.map.as_ref(), &r.records).unwrap();
    eprintln!("synthetic retrieval: {q:?}");
    assert_eq!(q.queries, 8);
    assert!(q.top1_shares_surface >= 0.75, "{q:?}");

    // A query image without texture: a counted failure, not a panic or an error.
    let k = neuraloc::data::Dataset::query(&scene)[0].k_colour;
    let flat = image::RgbImage::from_pixel(k.width, k.height, image::Rgb([128, 128, 128]));
    let l = localize_image(opened.map.as_ref(), &featurizer, &flat, &k, &cfg).unwrap();
    assert!(l.pose.is_none() && l.failure.is_some(), "{l:?}");

    // An empty split: a clear error.
    let empty = SyntheticScene::new(SynthConfig::small(3).with_frames(4, 0)).unwrap();
    let e = run_queries(
        opened.map.as_ref(),
        &featurizer,
        &empty,
        &cfg,
        &[Variant::Full],
        None,
        &mut |_| {},
    )
    .unwrap_err();
    assert!(matches!(e, EvalError::NoQueries), "{e}");

    // A map of another format version: refused, naming the file and the version.
    let mut bytes = std::fs::read(&map_path).unwrap();
    bytes[8..12].copy_from_slice(&99u32.to_le_bytes());
    let other = dir.path().join("other_version.nlmap");
    std::fs::write(&other, &bytes).unwrap();
    let e = open_map(&other, CandidateSettings::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("other_version.nlmap") && e.contains("99"), "{e}");
}
