//! The explicit baseline map from the feature pass: every lifted keypoint kept with its own
//! descriptor, no training.

use std::path::Path;
use std::time::Instant;

use super::frames::FeaturePass;
use super::report::{MappingReport, PhaseTimes};
use super::{MappingError, MappingJob, Scene};
use crate::map::{ExplicitMap, MapHeader, MapHyper, MapKind};

/// Writes the explicit map of `pass` to `out` and fills in the report.
pub(super) fn build(
    pass: FeaturePass,
    scene: &Scene,
    job: &MappingJob,
    out: &Path,
    report: &mut MappingReport,
    times: &mut PhaseTimes,
) -> Result<(), MappingError> {
    let t = Instant::now();
    let hyper = MapHyper {
        mapping: serde_json::to_value(job).unwrap_or_default(),
        ..Default::default()
    };
    let header = MapHeader::new(MapKind::Explicit, pass.features, scene.bounds, hyper)
        .with_vlad(pass.vlad)
        .with_colour_distortion(scene.distortion);
    let map = ExplicitMap {
        header,
        keyframes: pass.keyframes,
        points: pass.explicit_points,
        descriptors: pass.explicit_desc,
        point_keyframe: pass.explicit_kf,
    };
    report.keyframes = map.keyframes.len();
    report.surface_points = map.points.len();
    report.map_bytes = map.save(out)?;
    times.write_s = t.elapsed().as_secs_f64();
    Ok(())
}
