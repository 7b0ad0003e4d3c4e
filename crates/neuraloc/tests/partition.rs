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
