//! A view of a dataset with some of its mapping frames: what one submap of a building is
//! trained on. Frames load through the dataset they come from; the view owns only the list.

use std::path::Path;

use image::RgbImage;

use crate::dataset::{Dataset, Format};
use crate::error::Result;
use crate::frame::{Frame, FrameInfo};
use crate::pose_provenance::PoseProvenance;

/// The frames `indices` of `inner`'s mapping frames (in that order) as the mapping frames of a
/// dataset, and no query frames.
pub struct MappingSubset<'a> {
    inner: &'a dyn Dataset,
    mapping: Vec<FrameInfo>,
}

impl<'a> MappingSubset<'a> {
    /// Indices out of range are left out.
    pub fn new(inner: &'a dyn Dataset, indices: &[usize]) -> Self {
        let all = inner.mapping();
        Self {
            inner,
            mapping: indices
                .iter()
                .filter_map(|&i| all.get(i).cloned())
                .collect(),
        }
    }
}

impl Dataset for MappingSubset<'_> {
    fn format(&self) -> Format {
        self.inner.format()
    }
    fn root(&self) -> Option<&Path> {
        self.inner.root()
    }
    fn mapping(&self) -> &[FrameInfo] {
        &self.mapping
    }
    fn query(&self) -> &[FrameInfo] {
        &[]
    }
    fn load(&self, info: &FrameInfo) -> Result<Frame> {
        self.inner.load(info)
    }
    fn load_depth(&self, info: &FrameInfo) -> Result<Vec<f32>> {
        self.inner.load_depth(info)
    }
    fn load_colour(&self, info: &FrameInfo) -> Result<RgbImage> {
        self.inner.load_colour(info)
    }
    fn pose_provenance(&self) -> PoseProvenance {
        self.inner.pose_provenance()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{SynthConfig, SyntheticScene};

    #[test]
    fn a_subset_lists_and_loads_the_chosen_mapping_frames() {
        let scene = SyntheticScene::new(SynthConfig::small(3).with_frames(6, 2)).unwrap();
        let sub = MappingSubset::new(&scene, &[4, 1, 99]);
        let names: Vec<_> = sub.mapping().iter().map(|f| f.name.clone()).collect();
        assert_eq!(
            names,
            [
                scene.mapping()[4].name.clone(),
                scene.mapping()[1].name.clone()
            ]
        );
        assert!(sub.query().is_empty());
        let a = sub.load(&sub.mapping()[0]).unwrap();
        let b = scene.load(&scene.mapping()[4]).unwrap();
        assert_eq!(a.depth, b.depth);
    }
}
