//! The submap partition on real frames: the redkitchen development split, one room, is one
//! submap owning every mapping frame.

use neuraloc::data::shared::require_shared;

#[test]
fn redkitchen_is_one_submap() {
    let Some(dir) = require_shared("data/7scenes-redkitchen") else {
        return;
    };
    let dataset = neuraloc::data::open(&dir, None, Some("redkitchen-dev")).unwrap();
    let plan = neuraloc::mapping::partition::plan(&dataset).unwrap();
    eprintln!(
        "redkitchen: {} submap(s), extent cap {:.2} m, voxels {:.3} m, extents {:?}",
        plan.submaps.len(),
        plan.settings.max_extent_m,
        plan.settings.voxel_m,
        plan.submaps.iter().map(|s| s.extent()).collect::<Vec<_>>()
    );
    assert_eq!(plan.submaps.len(), 1);
    assert_eq!(
        plan.submaps[0].frames.len() + plan.unplaced.len(),
        neuraloc::data::Dataset::mapping(&dataset).len()
    );
}

#[test]
fn a_synthetic_building_splits_along_its_rooms() {
    use neuraloc::data::synth::{BuildingConfig, SyntheticBuilding};
    use neuraloc::data::Dataset;
    let building =
        SyntheticBuilding::new(BuildingConfig::new(11, 6, 80, 60).with_frames_per_room(16, 2))
            .unwrap();
    let plan = neuraloc::mapping::partition::plan(&building).unwrap();
    let mapping = building.mapping();
    let rooms = |frames: &[usize]| -> Vec<Option<usize>> {
        frames
            .iter()
            .map(|&i| building.room_of(&mapping[i]))
            .collect()
    };
    eprintln!("building: extent cap {:.2} m", plan.settings.max_extent_m);
    for (s, m) in plan.submaps.iter().enumerate() {
        eprintln!(
            "submap {s}: {} frames ({} training), extent {:.2} m, rooms {:?}",
            m.frames.len(),
            m.training_frames.len(),
            m.extent(),
            rooms(&m.frames)
        );
    }
    assert!(plan.unplaced.is_empty());
    // No submap outgrows the cap, and the frames of one room are not spread over submaps:
    // each room's frames are (nearly all) in one submap.
    for m in &plan.submaps {
        assert!(m.extent() <= plan.settings.max_extent_m + 1e-9);
    }
    for room in 0..6 {
        let mut per_submap: Vec<usize> = plan
            .submaps
            .iter()
            .map(|m| {
                rooms(&m.frames)
                    .iter()
                    .filter(|r| **r == Some(room))
                    .count()
            })
            .collect();
        per_submap.sort_unstable();
        let total: usize = per_submap.iter().sum();
        assert!(
            *per_submap.last().unwrap() as f64 >= 0.9 * total as f64,
            "room {room} split over submaps: {per_submap:?}"
        );
    }
    // And no submap holds two rooms: a frame looking out of a door does not tie its room to
    // the corridor or to the room across it.
    for (s, m) in plan.submaps.iter().enumerate() {
        let mut held: Vec<usize> = rooms(&m.frames).into_iter().flatten().collect();
        held.sort_unstable();
        held.dedup();
        assert!(held.len() <= 1, "submap {s} holds rooms {held:?}");
    }
    assert!(plan.submaps.len() >= 2, "a 6-room building is one submap");
}
