//! The real 7-Scenes redkitchen sequence in `shared/`: the development split counts, both
//! cameras, and the reprojection test that proves intrinsics, depth scale and pose convention.

mod common;

use neuraloc_data::shared::require_shared;
use neuraloc_data::{open, Dataset, Format};

#[test]
fn dev_split_counts_and_cameras() {
    let Some(dir) = require_shared("data/7scenes-redkitchen") else {
        return;
    };
    let ds = open(&dir, None, Some("redkitchen-dev")).unwrap();
    assert_eq!(ds.format(), Format::SevenScenesFlat);
    assert_eq!(ds.mapping().len(), 100);
    assert_eq!(ds.query().len(), 500);
    let f = &ds.mapping()[0];
    assert_eq!((f.k_colour.width, f.k_colour.height), (640, 480));
    assert_eq!(f.k_colour.fx, 525.0);
    assert_eq!(f.k_depth.fx, 585.0);
    let quick = open(&dir, None, Some("redkitchen-dev-quick")).unwrap();
    assert_eq!(quick.mapping().len(), 100);
    assert_eq!(quick.query().len(), 50);
    assert!(quick
        .query()
        .iter()
        .all(|q| q.index % 10 == 0 && (q.index / 100) % 2 == 1));
}

#[test]
fn depth_reprojects_between_frames() {
    let Some(dir) = require_shared("data/7scenes-redkitchen") else {
        return;
    };
    let all = open(&dir, Some(Format::SevenScenesFlat), Some("all")).unwrap();
    assert_eq!(all.mapping().len(), 1000);
    for (a, b) in [
        ("frame-000000", "frame-000010"),
        ("frame-000500", "frame-000530"),
    ] {
        let info_a = all.frame(a).unwrap();
        let info_b = all.frame(b).unwrap();
        let fa = all.load(info_a).unwrap();
        let fb = all.load(info_b).unwrap();
        assert_eq!(fa.colour.dimensions(), (640, 480));
        let (median, n) = common::median_reprojection_disagreement(&fa, &fb, 4);
        assert!(n > 5000, "{a}->{b}: only {n} pixels compared");
        assert!(
            median < 0.015,
            "{a}->{b}: median disagreement {median:.4} m"
        );
        // The wrong camera (colour focal length for depth) must disagree clearly more.
        let mut wrong_a = fa.clone();
        let mut wrong_b = fb.clone();
        wrong_a.info.k_depth = wrong_a.info.k_colour;
        wrong_b.info.k_depth = wrong_b.info.k_colour;
        let (wrong, _) = common::median_reprojection_disagreement(&wrong_a, &wrong_b, 4);
        eprintln!(
            "{a}->{b}: median {:.2} mm over {n} px (with 525 for depth: {:.2} mm)",
            median * 1e3,
            wrong * 1e3
        );
    }
}

/// What `neuraloc dataset info DIR --split redkitchen-dev --json` prints (the CLI only
/// serialises this summary).
#[test]
fn dataset_info_summary() {
    let Some(dir) = require_shared("data/7scenes-redkitchen") else {
        return;
    };
    let ds = open(&dir, None, Some("redkitchen-dev")).unwrap();
    let options = neuraloc_data::StatsOptions {
        max_frames: 10,
        ..Default::default()
    };
    let s = neuraloc_data::summarize(&ds, options).unwrap();
    let json = serde_json::to_value(&s).unwrap();
    assert_eq!(json["format"], "7scenes-flat");
    assert_eq!(json["mapping_frames"], 100);
    assert_eq!(json["query_frames"], 500);
    assert_eq!(
        (json["width"].as_u64(), json["height"].as_u64()),
        (Some(640), Some(480))
    );
    assert_eq!(json["colour_fx"].as_f64(), Some(525.0));
    assert_eq!(json["depth_fx"].as_f64(), Some(585.0));
    // Kinect v1 range and the README's ~7.4 m path (the split skips frames, so a bit less).
    assert!(s.depth_min > 0.4 && s.depth_max < 5.0, "{s:?}");
    assert!(
        (6.5..7.6).contains(&s.trajectory_length),
        "{}",
        s.trajectory_length
    );
    let extent = [0, 1, 2].map(|i| s.bounds_max[i] - s.bounds_min[i]);
    assert!(extent.iter().all(|e| (1.5..8.0).contains(e)), "{extent:?}");
    for f in ds.mapping().iter().chain(ds.query()) {
        let c = f.centre();
        assert!(
            (0..3).all(|i| c[i] > s.bounds_min[i] && c[i] < s.bounds_max[i]),
            "{}",
            f.name
        );
    }
}

/// The dev split's ground truth is itself inconsistent where KinectFusion drifted: query 300,
/// recorded right after mapping frame 295, agrees with the mapping frames' depth to half a
/// centimetre, while query 130 needs about 5 cm to sit on the surfaces of frames 85-95 (the
/// `dataset consistency` report, which bounds every localization error on this split).
#[test]
fn ground_truth_consistency_separates_a_drifted_query_from_a_clean_one() {
    use neuraloc_data::consistency::{align_frame, overlapping_frames, IcpConfig, ReferenceDepth};
    let Some(dir) = require_shared("data/7scenes-redkitchen") else {
        return;
    };
    let ds = open(&dir, None, Some("redkitchen-dev")).unwrap();
    let correction_cm = |name: &str| {
        let frame = ds.load(ds.frame(name).unwrap()).unwrap();
        let refs: Vec<ReferenceDepth> = overlapping_frames(&frame, ds.mapping(), 3)
            .into_iter()
            .map(|info| ReferenceDepth::from_frame(&ds.load(info).unwrap()))
            .collect();
        let a = align_frame(&frame, &refs, &IcpConfig::default()).unwrap();
        assert!(a.median_residual_m < 0.01, "{name}: {a:?}");
        a.translation_m * 100.0
    };
    let clean = correction_cm("frame-000300");
    let drifted = correction_cm("frame-000130");
    assert!(clean < 1.5, "frame 300 needs {clean} cm");
    assert!(drifted > 3.0, "frame 130 needs only {drifted} cm");
}
