//! The neural implicit map as stored: its header, the field's tensors (f16 on disk), the
//! keyframes and, per keyframe, its sparse surface points (u16 per axis in the scene bounds).

use std::path::Path;

use nalgebra::Point3;
use neuraloc_field::field::NeuralField;

use super::container::{Container, SectionData};
use super::error::{corrupt, invalid, MapFileError};
use super::header::{Keyframe, MapHeader, MapKind};

/// The section of keyframe `i`'s first surface point (u32, one per keyframe plus the end).
pub const KEYFRAME_START_SECTION: &str = "points.keyframe_start";

/// A named f32 tensor (row-major), as the field exports its parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Tensor {
    pub fn new(name: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) -> Self {
        Self {
            name: name.into(),
            shape,
            data,
        }
    }
}

/// The neural implicit map as stored: header, field tensors (f32 here, f16 on disk), keyframes
/// and sparse surface points.
#[derive(Debug, Clone)]
pub struct NeuralMap {
    pub header: MapHeader,
    /// The field's parameters, by name; [`NeuralMap::field`] assembles them.
    pub field_tensors: Vec<Tensor>,
    pub keyframes: Vec<Keyframe>,
    /// Surface points in world coordinates (after quantization when loaded from a file),
    /// grouped by keyframe: see [`NeuralMap::keyframe_points`].
    pub surface_points: Vec<Point3<f64>>,
    /// Where each keyframe's points start in `surface_points`, plus the end: keyframe `i` owns
    /// `keyframe_start[i]..keyframe_start[i + 1]`. Points are kept per keyframe, each lifted
    /// with that keyframe's own depth and pose, because merging observations of several frames
    /// mixes their pose errors (on redkitchen merged points localized 0.5 cm worse).
    pub keyframe_start: Vec<u32>,
}

impl NeuralMap {
    pub fn field_tensor(&self, name: &str) -> Option<&Tensor> {
        self.field_tensors.iter().find(|t| t.name == name)
    }

    /// The surface points observed by keyframe `i` (empty for an index out of range).
    pub fn keyframe_points(&self, i: usize) -> &[Point3<f64>] {
        keyframe_slice(&self.surface_points, &self.keyframe_start, i)
    }

    /// The field, assembled from the tensors as the header's [`MapHyper`](super::MapHyper)
    /// describes it, ready to render; `path` names the map in errors.
    pub fn field(&self, path: &Path) -> Result<NeuralField, MapFileError> {
        let config = self
            .header
            .hyper
            .field
            .clone()
            .ok_or_else(|| corrupt(path, "field configuration: the header records no field"))?;
        let bounds = self
            .header
            .hyper
            .field_bounds
            .ok_or_else(|| corrupt(path, "field bounds: the header records none"))?;
        let tensors = self
            .field_tensors
            .iter()
            .map(|t| (t.name.clone(), t.data.clone()))
            .collect();
        NeuralField::from_tensors(config, bounds, tensors)
            .map_err(|e| corrupt(path, format!("field: {e}")))
    }

    /// The same map with its field tensors rounded to f16, as [`NeuralMap::save`] stores them
    /// and [`NeuralMap::load`] gives them back.
    pub fn as_stored(&self) -> Self {
        let mut map = self.clone();
        for t in &mut map.field_tensors {
            t.data
                .iter_mut()
                .for_each(|v| *v = half::f16::from_f32(*v).to_f32());
        }
        map
    }

    /// Checks that `keyframe_start` partitions the points among the keyframes.
    fn check_grouping(&self) -> Result<(), String> {
        check_keyframe_start(
            &self.keyframe_start,
            self.keyframes.len(),
            self.surface_points.len(),
        )
    }

    /// Writes the map atomically; returns the file's size in bytes.
    pub fn save(&self, path: &Path) -> Result<u64, MapFileError> {
        if self.header.kind != MapKind::Neural {
            return Err(invalid(path, "a NeuralMap must have kind `neural`"));
        }
        self.check_grouping().map_err(|e| invalid(path, e))?;
        let mut c = Container::new(path, &self.header, &self.keyframes)?;
        for t in &self.field_tensors {
            c.push_f16(path, &format!("field.{}", t.name), &t.shape, &t.data)?;
        }
        c.push(
            KEYFRAME_START_SECTION,
            vec![self.keyframe_start.len()],
            SectionData::U32(self.keyframe_start.clone()),
        );
        let mut q = Vec::with_capacity(self.surface_points.len() * 3);
        for p in &self.surface_points {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(invalid(path, "a surface point is not finite"));
            }
            q.extend_from_slice(&self.header.bounds.quantize(p));
        }
        c.push(
            "points.q16",
            vec![self.surface_points.len(), 3],
            SectionData::U16(q),
        );
        c.write(path)
    }

    /// Reads and verifies a neural map.
    pub fn load(path: &Path) -> Result<Self, MapFileError> {
        let mut c = Container::read(path)?;
        c.expect_kind(path, MapKind::Neural)?;
        let keyframes = c.take_keyframes(path)?;
        let q = c.take_u16(path, "points.q16", Some(3))?;
        let keyframe_start = c.take_u32(path, KEYFRAME_START_SECTION, None)?;
        let bounds = c.header.bounds;
        let surface_points: Vec<_> = q
            .chunks_exact(3)
            .map(|c| bounds.dequantize([c[0], c[1], c[2]]))
            .collect();
        check_keyframe_start(&keyframe_start, keyframes.len(), surface_points.len())
            .map_err(|e| corrupt(path, e))?;
        let mut field_tensors = Vec::new();
        for s in std::mem::take(&mut c.sections) {
            let Some(name) = s.info.name.strip_prefix("field.") else {
                return Err(corrupt(
                    path,
                    format!("unexpected section {:?}", s.info.name),
                ));
            };
            let data = match s.data {
                SectionData::F16(v) => v.iter().map(|h| h.to_f32()).collect(),
                _ => return Err(corrupt(path, format!("field tensor {name} is not f16"))),
            };
            field_tensors.push(Tensor::new(name, s.info.shape, data));
        }
        Ok(Self {
            header: c.header,
            field_tensors,
            keyframes,
            surface_points,
            keyframe_start,
        })
    }
}

/// `points[start[i]..start[i + 1]]`, empty when `i` is out of range.
pub fn keyframe_slice<'a, T>(points: &'a [T], start: &[u32], i: usize) -> &'a [T] {
    match (start.get(i), start.get(i + 1)) {
        (Some(&a), Some(&b)) if a <= b && b as usize <= points.len() => {
            &points[a as usize..b as usize]
        }
        _ => &[],
    }
}

/// Checks that `start` (one entry per keyframe plus the end) partitions `points` points.
pub fn check_keyframe_start(start: &[u32], keyframes: usize, points: usize) -> Result<(), String> {
    if start.len() != keyframes + 1 {
        return Err(format!(
            "{} keyframe point offsets for {keyframes} keyframes (expected {})",
            start.len(),
            keyframes + 1
        ));
    }
    if start[0] != 0 || start.windows(2).any(|w| w[0] > w[1]) || start[keyframes] as usize != points
    {
        return Err(format!(
            "the keyframe point offsets do not split the {points} surface points in order"
        ));
    }
    Ok(())
}
