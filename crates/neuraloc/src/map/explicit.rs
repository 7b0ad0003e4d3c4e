//! The baseline we measure the neural map against: an explicit point map that keeps an f32
//! local descriptor for every mapping keypoint with valid depth (what PNeRFLoc- and hloc-style
//! maps store), built with the same extractor and keyframes as the neural map.
//!
//! It is stored in the `.nlmap` container (`MapKind::Explicit`): same magic, version, index,
//! keyframes and checksums, with three f32/u32 sections instead of the field: `points.xyz`
//! \[N, 3\] (world, metres), `points.desc` \[N, D\] and `points.keyframe` \[N\] (the keyframe that
//! observed each point, for frustum selection at query time). Points are not deduplicated:
//! each observation keeps its own descriptor, which is the point of the baseline.

use std::path::Path;

use nalgebra::Point3;

use super::container::{Container, ContainerWriter};
use super::error::{corrupt, invalid, MapFileError};
use super::header::{Keyframe, MapHeader, MapKind};

/// An explicit 3D point map with one descriptor per point.
#[derive(Debug, Clone)]
pub struct ExplicitMap {
    pub header: MapHeader,
    pub keyframes: Vec<Keyframe>,
    /// World positions (metres).
    pub points: Vec<Point3<f32>>,
    /// Row-major [points.len(), header.features.local.dim], L2-normalised as extracted.
    pub descriptors: Vec<f32>,
    /// For each point, the index of the keyframe it was observed in.
    pub point_keyframe: Vec<u32>,
}

impl ExplicitMap {
    pub fn descriptor_dim(&self) -> usize {
        self.header.features.local.dim
    }

    /// The descriptor of point `i`.
    pub fn descriptor(&self, i: usize) -> &[f32] {
        let d = self.descriptor_dim();
        &self.descriptors[i * d..(i + 1) * d]
    }

    /// Writes the map atomically; returns the file size in bytes.
    pub fn save(&self, path: &Path) -> Result<u64, MapFileError> {
        if self.header.kind != MapKind::Explicit {
            return Err(invalid(path, "an ExplicitMap must have kind `explicit`"));
        }
        let n = self.points.len();
        let d = self.descriptor_dim();
        if self.point_keyframe.len() != n {
            return Err(invalid(path, "one keyframe index per point is required"));
        }
        if let Some(&k) = self
            .point_keyframe
            .iter()
            .find(|&&k| k as usize >= self.keyframes.len())
        {
            return Err(invalid(path, format!("point refers to keyframe {k}")));
        }
        let mut c = ContainerWriter::create(path)?;
        let xyz: Vec<f32> = self.points.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
        c.push_f32("points.xyz", &[n, 3], &xyz)?;
        c.push_f32("points.desc", &[n, d], &self.descriptors)?;
        c.push_u32("points.keyframe", &[n], &self.point_keyframe)?;
        c.finish(&self.header, &self.keyframes, &[])
    }

    /// Reads and verifies an explicit map.
    pub fn load(path: &Path) -> Result<Self, MapFileError> {
        let c = Container::open(path)?;
        c.expect_kind(MapKind::Explicit)?;
        let keyframes = c.keyframes()?;
        let d = c.header.features.local.dim;
        let xyz = c.f32("points.xyz", Some(3))?;
        let descriptors = c.f32("points.desc", Some(d))?;
        let point_keyframe = c.u32("points.keyframe", None)?;
        let n = xyz.len() / 3;
        if descriptors.len() != n * d || point_keyframe.len() != n {
            return Err(corrupt(
                path,
                "point, descriptor and keyframe counts differ",
            ));
        }
        if point_keyframe
            .iter()
            .any(|&k| k as usize >= keyframes.len())
        {
            return Err(corrupt(path, "a point refers to a missing keyframe"));
        }
        const KNOWN: [&str; 5] = [
            "points.xyz",
            "points.desc",
            "points.keyframe",
            "keyframes.global",
            super::container::VLAD_SECTION,
        ];
        if let Some(s) = c.section_names().find(|s| !KNOWN.contains(s)) {
            return Err(corrupt(path, format!("unexpected section {s:?}")));
        }
        Ok(Self {
            header: c.header.clone(),
            keyframes,
            points: xyz
                .chunks_exact(3)
                .map(|p| Point3::new(p[0], p[1], p[2]))
                .collect(),
            descriptors,
            point_keyframe,
        })
    }
}
