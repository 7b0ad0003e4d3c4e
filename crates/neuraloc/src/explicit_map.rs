//! The baseline we measure the neural map against: an explicit point map that keeps an f32
//! local descriptor for every mapping keypoint with valid depth (what PNeRFLoc- and hloc-style
//! maps store), built with the same extractor and keyframes as the neural map.
//!
//! It is stored in the `.nlmap` container (`MapKind::Explicit`): same magic, version, header,
//! keyframes and checksum, with three f32/u32 sections instead of the field: `points.xyz`
//! \[N, 3\] (world, metres), `points.desc` \[N, D\] and `points.keyframe` \[N\] (the keyframe that
//! observed each point, for frustum selection at query time). Points are not deduplicated:
//! each observation keeps its own descriptor, which is the point of the baseline.

use std::path::Path;

use nalgebra::Point3;

use crate::map_file::{corrupt, invalid, Container, Keyframe, MapFileError, MapHeader, MapKind};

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
        let mut c = Container::new(path, &self.header, &self.keyframes)?;
        let xyz = self.points.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
        c.push_f32(path, "points.xyz", &[n, 3], xyz)?;
        c.push_f32(path, "points.desc", &[n, d], self.descriptors.clone())?;
        c.push(
            "points.keyframe",
            vec![n],
            crate::map_file::SectionData::U32(self.point_keyframe.clone()),
        );
        c.write(path)
    }

    /// Reads and verifies an explicit map.
    pub fn load(path: &Path) -> Result<Self, MapFileError> {
        let mut c = Container::read(path)?;
        c.expect_kind(path, MapKind::Explicit)?;
        let keyframes = c.take_keyframes(path)?;
        let d = c.header.features.local.dim;
        let xyz = c.take_f32(path, "points.xyz", Some(3))?;
        let descriptors = c.take_f32(path, "points.desc", Some(d))?;
        let point_keyframe = c.take_u32(path, "points.keyframe", None)?;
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
        if let Some(s) = c.sections.first() {
            return Err(corrupt(
                path,
                format!("unexpected section {:?}", s.info.name),
            ));
        }
        Ok(Self {
            header: c.header,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map_file::tests::{features, keyframes};
    use crate::map_file::{NeuralMap, SceneBounds};

    fn sample() -> ExplicitMap {
        let n = 20;
        let header = MapHeader::new(
            MapKind::Explicit,
            features(),
            SceneBounds::new([-1.0; 3], [1.0; 3]).unwrap(),
            serde_json::json!({"min_depth": 0.1}),
        );
        ExplicitMap {
            header,
            keyframes: keyframes(),
            points: (0..n)
                .map(|i| Point3::new(i as f32 * 0.01, -0.5, 0.25))
                .collect(),
            descriptors: (0..n * 64)
                .map(|i| (i as f32 * 0.37).cos() * 0.125)
                .collect(),
            point_keyframe: (0..n as u32).map(|i| i % 3).collect(),
        }
    }

    #[test]
    fn round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("explicit.nlmap");
        let map = sample();
        let bytes = map.save(&path).unwrap();
        // f32 descriptors dominate: 20 x 64 x 4 bytes.
        assert!(bytes > 20 * 64 * 4);
        let back = ExplicitMap::load(&path).unwrap();
        assert_eq!(back.header, map.header);
        assert_eq!(back.points, map.points);
        assert_eq!(back.descriptors, map.descriptors);
        assert_eq!(back.point_keyframe, map.point_keyframe);
        assert_eq!(back.descriptor(3), map.descriptor(3));
        assert_eq!(back.keyframes.len(), 3);
        // The neural loader refuses it by kind, with the file name.
        let err = NeuralMap::load(&path).unwrap_err();
        assert!(matches!(err, MapFileError::WrongKind { .. }), "{err}");
        assert!(err.to_string().contains("explicit.nlmap"));
    }

    #[test]
    fn refuses_inconsistent_maps() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.nlmap");
        let mut map = sample();
        map.point_keyframe[0] = 7;
        assert!(map.save(&path).is_err());
        let mut map = sample();
        map.descriptors.pop();
        assert!(map.save(&path).is_err());
        let mut map = sample();
        map.descriptors[5] = f32::INFINITY;
        assert!(map.save(&path).is_err());
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    }
}
