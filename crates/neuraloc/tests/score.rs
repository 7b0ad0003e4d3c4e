//! `score` against figures computed independently (numpy / scipy over the same files): a
//! committed excerpt of hloc's published redkitchen estimates under the SfM truth (two
//! estimates left out: failures), and, where `shared/` is present, the whole published files
//! under both truths, which reproduce the figures the field reports (hloc under the SfM truth
//! about 1.1 cm / 0.14 deg, 98.6 % within (5 cm, 5 deg); under D-SLAM about 4 cm / 1.4 deg).

use std::path::Path;

use neuraloc::data::shared::require_shared;
use neuraloc::data::PoseList;
use neuraloc::evaluate::score::{default_thresholds, score};

fn fixture(name: &str) -> PoseList {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/score");
    PoseList::read(&dir.join(name)).unwrap()
}

#[test]
fn the_excerpt_scores_as_numpy_does() {
    let r = score(
        &fixture("redkitchen_hloc_sfm_excerpt.txt"),
        &fixture("redkitchen_sfm_test_excerpt.txt"),
        &default_thresholds(),
    );
    assert_eq!((r.frames, r.missing, r.extra), (100, 2, 0));
    assert!(
        (r.median_t_cm.unwrap() - 1.1387686800633725).abs() < 1e-4,
        "{r:?}"
    );
    assert!((r.median_r_deg.unwrap() - 0.13734065426641917).abs() < 1e-4);
    let recalls: Vec<f64> = r.recalls.iter().map(|x| x.recall).collect();
    assert_eq!(recalls, vec![0.32, 0.87, 0.97, 0.97]);
    assert!(r
        .markdown()
        .contains("| 1.14 | 0.137 | 32.0 | 87.0 | 97.0 | 97.0 |"));
}

#[test]
fn the_published_estimates_give_the_published_figures() {
    let Some(pgt) = require_shared("data/pgt") else {
        return;
    };
    // (truth, method, median cm, median deg, recall at 5 cm / 5 deg), from numpy.
    let expected = [
        ("sfm", "hloc", 1.0986, 0.1417, 0.9862),
        ("sfm", "as", 0.5527, 0.1604, 0.9980),
        ("sfm", "dsac_rgb", 0.7406, 0.2116, 0.9696),
        ("dslam", "hloc", 4.0292, 1.3817, 0.6188),
        ("dslam", "dsac_rgbd", 1.8816, 0.7968, 0.9242),
    ];
    for (truth, method, cm, deg, r5) in expected {
        let t = PoseList::read(&pgt.join(format!("{truth}/7scenes/redkitchen_test.txt"))).unwrap();
        let e = PoseList::read(&pgt.join(format!(
            "published-estimates/{truth}/7scenes/redkitchen_{method}.txt"
        )))
        .unwrap();
        let r = score(&e, &t, &default_thresholds());
        assert_eq!((r.frames, r.missing), (5000, 0));
        assert!(
            (r.median_t_cm.unwrap() - cm).abs() < 1e-4,
            "{truth} {method}: {r:?}"
        );
        assert!(
            (r.median_r_deg.unwrap() - deg).abs() < 1e-4,
            "{truth} {method}"
        );
        assert!((r.recalls[2].recall - r5).abs() < 1e-9, "{truth} {method}");
    }
}

#[test]
fn exchange_lists_are_in_the_sources_units_and_names() {
    use nalgebra::{UnitQuaternion, Vector3};
    use neuraloc::evaluate::score::{estimates_of, truths_of};
    use neuraloc::evaluate::QueryRecord;
    use neuraloc::geometry::Pose;
    let mut provenance = neuraloc::data::PoseProvenance::dataset(&Pose::identity());
    provenance.scale = 0.5;
    provenance.sequence = Some("seq-01".into());
    let truth = Pose::from_parts(
        Vector3::new(1.0, 2.0, 3.0).into(),
        UnitQuaternion::identity(),
    );
    let record = |name: &str, estimate| {
        QueryRecord::new(
            name,
            estimate,
            &truth,
            0,
            0,
            vec![],
            1.0,
            Default::default(),
        )
    };
    let records = vec![
        record("frame-000001", Ok(truth)),
        record("frame-000002", Err("no pose".into())),
    ];
    let estimates = estimates_of(&records, &provenance);
    assert_eq!(estimates.len(), 1, "a failed query has no line");
    assert_eq!(estimates[0].name, "seq-01/frame-000001");
    assert!((estimates[0].pose.translation.vector - Vector3::new(2.0, 4.0, 6.0)).norm() < 1e-12);
    let truths = truths_of(&records, &provenance);
    assert_eq!(truths.len(), 2);
    assert_eq!(truths[1].name, "seq-01/frame-000002");
}
