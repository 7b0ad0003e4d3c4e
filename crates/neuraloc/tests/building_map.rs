//! A small synthetic building end to end: mapping splits it into submaps (each trained on its
//! own, written as a part, merged into one map), the map file holds one field per submap, and
//! a localizer that may hold only one submap at a time localizes every query in the submap of
//! its room, reading the others back from the file as queries move between rooms.

use neuraloc::data::synth::{BuildingConfig, SyntheticBuilding};
use neuraloc::data::Dataset;
use neuraloc::localize::pipeline::VERIFIED_INLIER_SHARE;
use neuraloc::localize::LocalizeConfig;
use neuraloc::map::{NeuralMap, NeuralMapFile};
use neuraloc::mapping::report::MappingReport;
use neuraloc::mapping::submapped::parts_dir;
use neuraloc::mapping::{build_map, sidecar_path, MappingJob};
use neuraloc::Localizer;

#[test]
fn a_building_maps_as_submaps_and_localizes_across_them() {
    let Some(models) = neuraloc::data::shared::require_shared("models") else {
        return;
    };
    let building =
        SyntheticBuilding::new(BuildingConfig::new(5, 3, 320, 240).with_frames_per_room(12, 2))
            .unwrap();
    let plan = neuraloc::mapping::partition::plan(&building).unwrap();
    assert!(plan.submaps.len() >= 2, "{} submaps", plan.submaps.len());

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("building.nlmap");
    let mut job = MappingJob::new(models.clone(), dir.path().join("cache"));
    // Enough training for centimetre poses in every submap: with neighbours training only on
    // their views of a submap's own surfaces, 300 iterations left this small building's
    // median at 13 cm (4 cm before); 600 give 4 cm (1 cm before), while the 12-room
    // benchmark buildings gained from the change (README, Buildings).
    job.mapping.iterations = neuraloc::config::Auto::Value(600);
    job.features.mapping_keypoints = 512;
    build_map(&building, "synthetic", "official", &job, &out, &mut |_| {}).unwrap();
    assert!(
        !parts_dir(&out).exists(),
        "the parts are removed once merged"
    );

    // One field per submap, each owning its frames as keyframes, in the partition's order.
    let map = NeuralMap::load(&out).unwrap();
    assert_eq!(map.submaps.len(), plan.submaps.len());
    let mapping = building.mapping();
    let mut k = 0;
    for (s, p) in plan.submaps.iter().enumerate() {
        for &f in &p.frames {
            assert_eq!(map.keyframes[k].name, mapping[f].name);
            assert_eq!(map.submap_of(k), Some(s));
            k += 1;
        }
        assert!(!map.submaps[s].surface_points.is_empty());
    }
    assert_eq!(k, map.keyframes.len());
    let side = MappingReport::read(&sidecar_path(&out)).unwrap();
    assert_eq!(side.submaps.len(), plan.submaps.len());
    assert_eq!(side.keyframes, map.keyframes.len());
    assert_eq!(side.map_bytes, std::fs::metadata(&out).unwrap().len());
    let file = NeuralMapFile::open(&out).unwrap();
    assert_eq!(file.submaps().len(), plan.submaps.len());
    // The index keeps the partition's seams.
    let seams: Vec<Vec<usize>> = file.submaps().iter().map(|s| s.seams.clone()).collect();
    assert_eq!(seams, plan.seams);
    // Mapping looked for look-alike submaps: every keyframe was tried in the other submaps
    // its view retrieves, and none of these three rooms passes for another (neighbours that
    // see the same place across a seam give poses near the keyframe's own).
    let look = side.look_alikes.as_ref().expect("the look-alike pass ran");
    assert!(look.tested > 0, "{look:?}");
    assert!(look.pairs.is_empty(), "{look:?}");
    assert!(file.submaps().iter().all(|s| s.look_alikes.is_empty()));

    // A budget below one submap: the localizer holds only the submap in use.
    let cfg = LocalizeConfig {
        submap_cache_mib: 0.0,
        ..LocalizeConfig::default()
    };
    let loc = Localizer::open(&out, &cfg, &models).unwrap();
    let home_rooms = |s: usize| -> Vec<Option<usize>> {
        plan.submaps[s]
            .frames
            .iter()
            .map(|&f| building.room_of(&mapping[f]))
            .collect()
    };
    let (mut right, mut errors) = (0, Vec::new());
    for q in building.query() {
        let frame = building.load(q).unwrap();
        let l = loc.localize(&frame.colour, &q.k_colour).unwrap();
        let Some(pose) = l.pose else {
            eprintln!("{}: {:?}", q.name, l.failure);
            continue;
        };
        let s = l.submap.expect("the answer names its submap");
        if home_rooms(s).contains(&building.room_of(q)) {
            right += 1;
        }
        let e = (pose.translation.vector - q.pose.translation.vector).norm();
        eprintln!(
            "{}: room {:?}, submap {s} (rooms {:?}), attempts {:?}, error {e:.3} m",
            q.name,
            building.room_of(q),
            home_rooms(s),
            l.submap_attempts
        );
        errors.push(e);
        // A pose's support is its first PnP's inliers: never more than its final inliers, and
        // the answer is from a pose with at least the verified share of the best support.
        let answered = l.submap_attempts.iter().find(|a| a.submap == s).unwrap();
        let best = l.submap_attempts.iter().map(|a| a.matched_inliers).max();
        assert!(
            answered.matched_inliers >= cfg.min_inliers,
            "{:?}",
            l.submap_attempts
        );
        assert!(
            answered.matched_inliers as f64 >= VERIFIED_INLIER_SHARE * best.unwrap() as f64,
            "{:?}",
            l.submap_attempts
        );
        for a in &l.submap_attempts {
            assert!(a.matched_inliers <= a.inliers, "{a:?}");
        }
        let r = loc.map().residency().unwrap();
        assert!(r.resident.len() <= 1, "{r:?}");
    }
    errors.sort_by(f64::total_cmp);
    let n = building.query().len();
    eprintln!("{right} of {n} in their room's submap; errors {errors:?}");
    assert!(errors.len() + 1 >= n, "at most one failure");
    assert!(right + 1 >= n, "{right} of {n} in their room's submap");
    assert!(
        errors[errors.len() / 2] < 0.05,
        "median {:.3} m",
        errors[errors.len() / 2]
    );
}
