//! The `.nlmap` file: what mapping writes and localization reads.
//!
//! Layout (all integers little-endian):
//! ```text
//! magic "NLMAP\0\x1a\n" (8 bytes)   format version u32   header length u64
//! header: UTF-8 JSON {header, keyframes, sections}
//! payload: the sections, back to back (f16 / f32 / u16 / u32 arrays)
//! SHA-256 of every byte before it (32 bytes)
//! ```
//! The JSON header is self-describing (map kind, feature extractors and dimensions, scene bounds,
//! hyper-parameters, keyframe names, poses and intrinsics, and a table of the binary sections
//! with dtype, shape and byte range), so a map can be inspected with `head -c`. The field's
//! tensors are stored as f16 (their values are small and the renders change by far less than the
//! localization error), keyframe global descriptors as f16, and the sparse surface points as u16
//! per axis quantized in the scene bounds (a step of extent / 65535: 0.1 mm in a 6 m room).
//!
//! Retrieval: `header.features.global` names what the keyframe descriptors are. For VLAD
//! (the default, see `mapping::features::RetrievalKind`) the codebook learnt on the mapping
//! frames travels with the map in the f32 section `retrieval.vlad_centres` [k, local dim]
//! (in memory: [`MapHeader::vlad`]), so that localization encodes a query exactly as mapping
//! encoded the keyframes. Version 2 added that section. Version 3 groups the surface points by
//! the keyframe that observed them (section `points.keyframe_start`, see [`NeuralMap`]) instead
//! of merging them across keyframes; older maps are refused.
//!
//! The same container carries the explicit baseline map (`MapKind::Explicit`, see
//! `explicit_map.rs`), with f32 sections. Files are written to a temporary file beside the target
//! and renamed, so an interrupted write never leaves a partial map. Loading checks magic, version,
//! length and checksum before it trusts anything, and names the file in every error.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use half::f16;
use nalgebra::Point3;
use neuraloc_features::global::Vlad;
use neuraloc_geometry::pose::{pose_from_quaternion, pose_to_wxyz_t};
use neuraloc_geometry::RadialDistortion;
use neuraloc_geometry::{Intrinsics, Pose};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The first bytes of every map file. The `\0\x1a\n` tail catches text-mode transfers and
/// tells a map from a text file at a glance.
pub const MAGIC: [u8; 8] = *b"NLMAP\0\x1a\n";
/// The version of the layout and of the meaning of its contents. Bump it whenever either changes:
/// a map of another version is refused rather than misread.
pub const FORMAT_VERSION: u32 = 3;
/// The section holding the VLAD codebook of the keyframe descriptors.
pub const VLAD_SECTION: &str = "retrieval.vlad_centres";
/// The section of keyframe `i`'s first surface point (u32, one per keyframe plus the end).
pub const KEYFRAME_START_SECTION: &str = "points.keyframe_start";

const PREAMBLE: usize = 8 + 4 + 8;
const CHECKSUM_LEN: usize = 32;
/// A header larger than this is not something we wrote (keyframe metadata is ~300 bytes each).
const MAX_HEADER_BYTES: u64 = 256 << 20;
/// Bounds wider than this (metres) are not a room or a building: a sign of a unit mistake.
pub const MAX_SCENE_EXTENT_M: f64 = 1000.0;

/// Why a map could not be written or read. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a neuraloc map file (it does not start with the .nlmap magic bytes)")]
    NotAMap { path: PathBuf },
    #[error(
        "{path}: map file format version {found}, but this build of neuraloc reads version \
         {expected}; rebuild the map with `neuraloc map`"
    )]
    Version {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("{path}: truncated map file ({detail})")]
    Truncated { path: PathBuf, detail: String },
    #[error("{path}: checksum mismatch: the map file is corrupted")]
    Checksum { path: PathBuf },
    #[error("{path}: corrupt map file: {detail}")]
    Corrupt { path: PathBuf, detail: String },
    #[error("{path}: this is {found:?} map, expected {expected:?} map")]
    WrongKind {
        path: PathBuf,
        found: MapKind,
        expected: MapKind,
    },
    #[error("cannot write map {path}: {detail}")]
    Invalid { path: PathBuf, detail: String },
}

/// Which map the container holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MapKind {
    /// The neural implicit map: field tensors, keyframes, sparse surface points.
    Neural,
    /// The baseline: an f32 descriptor stored for every mapped keypoint.
    Explicit,
}

/// One feature extractor: its name (with variant, e.g. "xfeat") and output dimension.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExtractorInfo {
    pub name: String,
    pub dim: usize,
}

/// The extractors a map was built with. Localization must use the same ones: their names and
/// dimensions are checked against the query features.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FeatureInfo {
    /// Keypoints and local descriptors (XFeat: 64-d, ALIKE-N: 128-d).
    pub local: ExtractorInfo,
    /// Dense semantic context (DeepLabV3-MobileNetV2: 256-d).
    pub context: ExtractorInfo,
    /// Global descriptor for retrieval.
    pub global: ExtractorInfo,
}

/// Axis-aligned scene bounds in world coordinates (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneBounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl SceneBounds {
    /// Checked constructor: finite, non-empty on every axis, and no wider than
    /// [`MAX_SCENE_EXTENT_M`].
    pub fn new(min: [f64; 3], max: [f64; 3]) -> Result<Self, String> {
        let b = Self { min, max };
        b.validate()?;
        Ok(b)
    }

    pub fn validate(&self) -> Result<(), String> {
        for axis in 0..3 {
            let (lo, hi) = (self.min[axis], self.max[axis]);
            if !(lo.is_finite() && hi.is_finite()) {
                return Err(format!("scene bounds are not finite ({lo}, {hi})"));
            }
            if hi <= lo {
                return Err(format!(
                    "scene bounds are empty on axis {axis} (min {lo} >= max {hi})"
                ));
            }
            if hi - lo > MAX_SCENE_EXTENT_M {
                return Err(format!(
                    "scene bounds are absurd on axis {axis}: {:.1} m wide (max {MAX_SCENE_EXTENT_M} m)",
                    hi - lo
                ));
            }
        }
        Ok(())
    }

    pub fn extent(&self) -> [f64; 3] {
        [
            self.max[0] - self.min[0],
            self.max[1] - self.min[1],
            self.max[2] - self.min[2],
        ]
    }

    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }

    /// A point as u16 per axis, clamped into the bounds.
    pub fn quantize(&self, p: &Point3<f64>) -> [u16; 3] {
        let mut q = [0u16; 3];
        for a in 0..3 {
            let t = ((p[a] - self.min[a]) / (self.max[a] - self.min[a])).clamp(0.0, 1.0);
            q[a] = (t * 65535.0).round() as u16;
        }
        q
    }

    pub fn dequantize(&self, q: [u16; 3]) -> Point3<f64> {
        Point3::from(std::array::from_fn(|a| {
            self.min[a] + (q[a] as f64 / 65535.0) * (self.max[a] - self.min[a])
        }))
    }

    /// The largest distance between a point inside the bounds and its quantized position.
    pub fn quantization_error(&self) -> f64 {
        let e = self.extent();
        0.5 * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() / 65535.0
    }
}

/// A mapping frame kept for retrieval: where it was, what camera saw it, its global descriptor.
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframe {
    /// The frame's name in its dataset (e.g. "frame-000005").
    pub name: String,
    /// `T_world_cam` of the colour camera.
    pub pose: Pose,
    /// The colour camera (where 2D features live).
    pub intrinsics: Intrinsics,
    pub global: Vec<f32>,
    /// The keyframe's localization correction: the rigid motion, in world coordinates and
    /// applied on the left, from the pose this map gives the keyframe's own image to its
    /// recorded pose (`mapping::calibration`). `None`: not measured (explicit maps, keyframes
    /// that did not localize, maps built before it).
    pub correction: Option<Pose>,
}

/// The self-describing part of a map: everything but the bulk arrays.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapHeader {
    pub kind: MapKind,
    /// "neuraloc `<version>`".
    pub created_by: String,
    pub features: FeatureInfo,
    pub bounds: SceneBounds,
    /// Field configuration, trainer settings, mapping settings: whatever is needed to rebuild
    /// the model from the tensors and to reproduce the map.
    pub hyper: serde_json::Value,
    /// The VLAD codebook when the keyframe descriptors are VLAD vectors (stored as the binary
    /// section [`VLAD_SECTION`], not in the JSON).
    #[serde(skip)]
    pub vlad: Option<Vlad>,
    /// Radial distortion of the mapping frames' colour camera (estimated at mapping or
    /// given); queries taken with that camera are undistorted with it. Absent: a pinhole
    /// camera, as in maps written before it existed.
    #[serde(default, skip_serializing_if = "RadialDistortion::is_none")]
    pub colour_distortion: RadialDistortion,
}

impl MapHeader {
    pub fn new(
        kind: MapKind,
        features: FeatureInfo,
        bounds: SceneBounds,
        hyper: serde_json::Value,
    ) -> Self {
        Self {
            kind,
            created_by: format!("neuraloc {}", env!("CARGO_PKG_VERSION")),
            features,
            bounds,
            hyper,
            vlad: None,
            colour_distortion: RadialDistortion::NONE,
        }
    }

    /// The same header with the colour camera's distortion.
    pub fn with_colour_distortion(mut self, d: RadialDistortion) -> Self {
        self.colour_distortion = d;
        self
    }

    /// The same header with a VLAD codebook.
    pub fn with_vlad(mut self, vlad: Option<Vlad>) -> Self {
        self.vlad = vlad;
        self
    }
}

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
    /// The field's parameters, by name; `header.hyper["field"]` says how to assemble them.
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

/// Reads only the header of a map file (any kind), after the full verification.
pub fn read_header(path: &Path) -> Result<MapHeader, MapFileError> {
    Ok(Container::read(path)?.header)
}

pub(crate) fn invalid(path: &Path, detail: impl Into<String>) -> MapFileError {
    MapFileError::Invalid {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

pub(crate) fn corrupt(path: &Path, detail: impl Into<String>) -> MapFileError {
    MapFileError::Corrupt {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

// ---------------------------------------------------------------------------------------------
// The container: header JSON + typed sections + checksum. Shared with the explicit map.

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub(crate) enum Dtype {
    F16,
    F32,
    U16,
    U32,
}

impl Dtype {
    fn size(self) -> usize {
        match self {
            Dtype::F16 | Dtype::U16 => 2,
            Dtype::F32 | Dtype::U32 => 4,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct SectionInfo {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// Byte offset from the start of the payload.
    pub offset: u64,
}

impl SectionInfo {
    fn elements(&self) -> Option<usize> {
        self.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
    }
}

pub(crate) enum SectionData {
    F16(Vec<f16>),
    F32(Vec<f32>),
    U16(Vec<u16>),
    U32(Vec<u32>),
}

impl SectionData {
    fn dtype(&self) -> Dtype {
        match self {
            SectionData::F16(_) => Dtype::F16,
            SectionData::F32(_) => Dtype::F32,
            SectionData::U16(_) => Dtype::U16,
            SectionData::U32(_) => Dtype::U32,
        }
    }

    fn len(&self) -> usize {
        match self {
            SectionData::F16(v) => v.len(),
            SectionData::F32(v) => v.len(),
            SectionData::U16(v) => v.len(),
            SectionData::U32(v) => v.len(),
        }
    }

    fn write_le(&self, out: &mut Vec<u8>) {
        match self {
            SectionData::F16(v) => v.iter().for_each(|x| out.extend(x.to_le_bytes())),
            SectionData::F32(v) => v.iter().for_each(|x| out.extend(x.to_le_bytes())),
            SectionData::U16(v) => v.iter().for_each(|x| out.extend(x.to_le_bytes())),
            SectionData::U32(v) => v.iter().for_each(|x| out.extend(x.to_le_bytes())),
        }
    }

    fn read_le(dtype: Dtype, bytes: &[u8]) -> Self {
        match dtype {
            Dtype::F16 => SectionData::F16(
                bytes
                    .chunks_exact(2)
                    .map(|b| f16::from_le_bytes([b[0], b[1]]))
                    .collect(),
            ),
            Dtype::U16 => SectionData::U16(
                bytes
                    .chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect(),
            ),
            Dtype::F32 => SectionData::F32(
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
            Dtype::U32 => SectionData::U32(
                bytes
                    .chunks_exact(4)
                    .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
        }
    }
}

pub(crate) struct Section {
    pub info: SectionInfo,
    pub data: SectionData,
}

/// Keyframe metadata in the JSON header; the global descriptors go to an f16 section.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct KeyframeMeta {
    name: String,
    /// `T_world_cam` as [qw, qx, qy, qz, tx, ty, tz].
    pose_wxyz_t: [f64; 7],
    intrinsics: Intrinsics,
    /// [`Keyframe::correction`], same layout; absent when there is none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    correction_wxyz_t: Option<[f64; 7]>,
}

#[derive(Serialize, Deserialize)]
struct FileHeader {
    header: MapHeader,
    keyframes: Vec<KeyframeMeta>,
    sections: Vec<SectionInfo>,
}

pub(crate) struct Container {
    pub header: MapHeader,
    keyframes: Vec<KeyframeMeta>,
    pub sections: Vec<Section>,
}

impl Container {
    /// A container with the header and keyframes of a map (validated).
    pub fn new(
        path: &Path,
        header: &MapHeader,
        keyframes: &[Keyframe],
    ) -> Result<Self, MapFileError> {
        header.bounds.validate().map_err(|e| invalid(path, e))?;
        let gdim = header.features.global.dim;
        let mut globals = Vec::with_capacity(keyframes.len() * gdim);
        let mut metas = Vec::with_capacity(keyframes.len());
        for kf in keyframes {
            if kf.global.len() != gdim {
                return Err(invalid(
                    path,
                    format!(
                        "keyframe {} has a {}-d global descriptor, the header says {gdim}",
                        kf.name,
                        kf.global.len()
                    ),
                ));
            }
            kf.intrinsics
                .validate()
                .map_err(|e| invalid(path, format!("keyframe {}: {e}", kf.name)))?;
            let pose = pose_to_wxyz_t(&kf.pose);
            if !pose.iter().all(|v| v.is_finite()) {
                return Err(invalid(
                    path,
                    format!("keyframe {} pose is not finite", kf.name),
                ));
            }
            let correction = kf.correction.as_ref().map(pose_to_wxyz_t);
            if correction.is_some_and(|c| !c.iter().all(|v| v.is_finite())) {
                return Err(invalid(
                    path,
                    format!("keyframe {} correction is not finite", kf.name),
                ));
            }
            globals.extend_from_slice(&kf.global);
            metas.push(KeyframeMeta {
                name: kf.name.clone(),
                pose_wxyz_t: pose,
                intrinsics: kf.intrinsics,
                correction_wxyz_t: correction,
            });
        }
        let mut c = Self {
            header: header.clone(),
            keyframes: metas,
            sections: Vec::new(),
        };
        c.push_f16(path, "keyframes.global", &[keyframes.len(), gdim], &globals)?;
        if let Some(v) = &header.vlad {
            if v.dim() != header.features.local.dim || v.output_dim() != gdim {
                return Err(invalid(
                    path,
                    format!(
                        "VLAD codebook of {} x {} does not give the header's {gdim}-d global \
                         descriptors of {}-d local ones",
                        v.k(),
                        v.dim(),
                        header.features.local.dim
                    ),
                ));
            }
            c.push_f32(path, VLAD_SECTION, &[v.k(), v.dim()], v.centres().to_vec())?;
        }
        Ok(c)
    }

    pub fn push(&mut self, name: &str, shape: Vec<usize>, data: SectionData) {
        self.sections.push(Section {
            info: SectionInfo {
                name: name.to_string(),
                dtype: data.dtype(),
                shape,
                offset: 0,
            },
            data,
        });
    }

    /// Adds an f32 array stored as f16, refusing values that f16 cannot hold.
    pub fn push_f16(
        &mut self,
        path: &Path,
        name: &str,
        shape: &[usize],
        data: &[f32],
    ) -> Result<(), MapFileError> {
        check_shape(path, name, shape, data.len())?;
        let mut out = Vec::with_capacity(data.len());
        for &x in data {
            let h = f16::from_f32(x);
            if !h.is_finite() {
                return Err(invalid(
                    path,
                    format!("tensor {name} holds {x}, which f16 cannot store"),
                ));
            }
            out.push(h);
        }
        self.push(name, shape.to_vec(), SectionData::F16(out));
        Ok(())
    }

    /// Adds an f32 array stored as f32, refusing non-finite values.
    pub fn push_f32(
        &mut self,
        path: &Path,
        name: &str,
        shape: &[usize],
        data: Vec<f32>,
    ) -> Result<(), MapFileError> {
        check_shape(path, name, shape, data.len())?;
        if data.iter().any(|x| !x.is_finite()) {
            return Err(invalid(path, format!("tensor {name} is not finite")));
        }
        self.push(name, shape.to_vec(), SectionData::F32(data));
        Ok(())
    }

    /// Serializes, checksums and writes atomically; returns the file size.
    pub fn write(mut self, path: &Path) -> Result<u64, MapFileError> {
        let mut payload = Vec::new();
        for s in &mut self.sections {
            check_shape(path, &s.info.name, &s.info.shape, s.data.len())?;
            s.info.offset = payload.len() as u64;
            s.data.write_le(&mut payload);
        }
        let file_header = FileHeader {
            header: self.header,
            keyframes: self.keyframes,
            sections: self.sections.into_iter().map(|s| s.info).collect(),
        };
        let json = serde_json::to_vec(&file_header)
            .map_err(|e| invalid(path, format!("header does not serialize: {e}")))?;
        let mut bytes = Vec::with_capacity(PREAMBLE + json.len() + payload.len() + CHECKSUM_LEN);
        bytes.extend_from_slice(&MAGIC);
        bytes.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        bytes.extend_from_slice(&(json.len() as u64).to_le_bytes());
        bytes.extend_from_slice(&json);
        bytes.extend_from_slice(&payload);
        let digest = Sha256::digest(&bytes);
        bytes.extend_from_slice(&digest);
        write_atomically(path, &bytes)?;
        Ok(bytes.len() as u64)
    }

    /// Reads and verifies a container: magic, version, lengths, checksum, section table.
    pub fn read(path: &Path) -> Result<Self, MapFileError> {
        let bytes = fs::read(path).map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let p = || path.to_path_buf();
        let truncated = |detail: String| MapFileError::Truncated { path: p(), detail };
        if bytes.len() < MAGIC.len() || bytes[..MAGIC.len()] != MAGIC {
            // A file cut inside the magic is still recognisably ours.
            if !bytes.is_empty() && bytes.len() < MAGIC.len() && MAGIC.starts_with(&bytes) {
                return Err(truncated(format!("{} bytes", bytes.len())));
            }
            return Err(MapFileError::NotAMap { path: p() });
        }
        if bytes.len() < PREAMBLE + CHECKSUM_LEN {
            return Err(truncated(format!("{} bytes", bytes.len())));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
        if version != FORMAT_VERSION {
            return Err(MapFileError::Version {
                path: p(),
                found: version,
                expected: FORMAT_VERSION,
            });
        }
        let header_len = u64::from_le_bytes(bytes[12..20].try_into().unwrap());
        if header_len > MAX_HEADER_BYTES {
            return Err(corrupt(
                path,
                format!("header length {header_len} is absurd"),
            ));
        }
        let header_end = PREAMBLE + header_len as usize;
        if header_end + CHECKSUM_LEN > bytes.len() {
            return Err(truncated(format!(
                "the header alone needs {} bytes, the file has {}",
                header_end + CHECKSUM_LEN,
                bytes.len()
            )));
        }
        let body_end = bytes.len() - CHECKSUM_LEN;
        let file_header: Option<FileHeader> =
            serde_json::from_slice(&bytes[PREAMBLE..header_end]).ok();
        // The payload size the header promises: tells a cut file from a damaged one.
        let expected_payload = file_header.as_ref().and_then(|h| {
            h.sections
                .iter()
                .try_fold(0usize, |acc, s| Some(acc + s.elements()? * s.dtype.size()))
        });
        if Sha256::digest(&bytes[..body_end])[..] != bytes[body_end..] {
            if let Some(expected) = expected_payload {
                if header_end + expected + CHECKSUM_LEN > bytes.len() {
                    return Err(truncated(format!(
                        "{} bytes, the header promises {}",
                        bytes.len(),
                        header_end + expected + CHECKSUM_LEN
                    )));
                }
            }
            return Err(MapFileError::Checksum { path: p() });
        }
        let file_header = file_header.ok_or_else(|| {
            let err = serde_json::from_slice::<FileHeader>(&bytes[PREAMBLE..header_end])
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            corrupt(path, format!("header: {err}"))
        })?;
        file_header
            .header
            .bounds
            .validate()
            .map_err(|e| corrupt(path, e))?;
        let payload = &bytes[header_end..body_end];
        let mut sections = Vec::with_capacity(file_header.sections.len());
        let mut cursor = 0u64;
        for info in file_header.sections {
            let n = info
                .elements()
                .ok_or_else(|| corrupt(path, format!("section {} shape overflows", info.name)))?;
            let len = (n * info.dtype.size()) as u64;
            if info.offset != cursor || info.offset + len > payload.len() as u64 {
                return Err(corrupt(
                    path,
                    format!("section {} lies outside the payload", info.name),
                ));
            }
            let raw = &payload[info.offset as usize..(info.offset + len) as usize];
            cursor += len;
            let data = SectionData::read_le(info.dtype, raw);
            let finite = match &data {
                SectionData::F16(v) => v.iter().all(|x| x.is_finite()),
                SectionData::F32(v) => v.iter().all(|x| x.is_finite()),
                _ => true,
            };
            if !finite {
                return Err(corrupt(
                    path,
                    format!("section {} is not finite", info.name),
                ));
            }
            sections.push(Section { info, data });
        }
        if cursor != payload.len() as u64 {
            return Err(corrupt(path, "payload is longer than its sections"));
        }
        let mut c = Self {
            header: file_header.header,
            keyframes: file_header.keyframes,
            sections,
        };
        if c.sections.iter().any(|s| s.info.name == VLAD_SECTION) {
            let ldim = c.header.features.local.dim;
            let centres = c.take_f32(path, VLAD_SECTION, Some(ldim))?;
            let vlad = Vlad::from_centres(centres, ldim)
                .map_err(|e| corrupt(path, format!("VLAD codebook: {e}")))?;
            if vlad.output_dim() != c.header.features.global.dim {
                return Err(corrupt(
                    path,
                    format!(
                        "VLAD codebook gives {}-d descriptors, the keyframes have {}-d",
                        vlad.output_dim(),
                        c.header.features.global.dim
                    ),
                ));
            }
            c.header.vlad = Some(vlad);
        }
        Ok(c)
    }

    pub fn expect_kind(&self, path: &Path, expected: MapKind) -> Result<(), MapFileError> {
        if self.header.kind != expected {
            return Err(MapFileError::WrongKind {
                path: path.to_path_buf(),
                found: self.header.kind,
                expected,
            });
        }
        Ok(())
    }

    fn take(&mut self, path: &Path, name: &str) -> Result<Section, MapFileError> {
        let i = self
            .sections
            .iter()
            .position(|s| s.info.name == name)
            .ok_or_else(|| corrupt(path, format!("section {name} is missing")))?;
        Ok(self.sections.remove(i))
    }

    /// Removes a section and checks its dtype and (optionally) its last dimension.
    fn take_checked(
        &mut self,
        path: &Path,
        name: &str,
        dtype: Dtype,
        cols: Option<usize>,
    ) -> Result<Section, MapFileError> {
        let s = self.take(path, name)?;
        if s.info.dtype != dtype {
            return Err(corrupt(
                path,
                format!("section {name} is {:?}", s.info.dtype),
            ));
        }
        if let Some(cols) = cols {
            if s.info.shape.len() != 2 || s.info.shape[1] != cols {
                return Err(corrupt(
                    path,
                    format!(
                        "section {name} has shape {:?}, expected [N, {cols}]",
                        s.info.shape
                    ),
                ));
            }
        }
        Ok(s)
    }

    pub fn take_u16(
        &mut self,
        path: &Path,
        name: &str,
        cols: Option<usize>,
    ) -> Result<Vec<u16>, MapFileError> {
        match self.take_checked(path, name, Dtype::U16, cols)?.data {
            SectionData::U16(v) => Ok(v),
            _ => unreachable!("dtype checked"),
        }
    }

    pub fn take_u32(
        &mut self,
        path: &Path,
        name: &str,
        cols: Option<usize>,
    ) -> Result<Vec<u32>, MapFileError> {
        match self.take_checked(path, name, Dtype::U32, cols)?.data {
            SectionData::U32(v) => Ok(v),
            _ => unreachable!("dtype checked"),
        }
    }

    pub fn take_f32(
        &mut self,
        path: &Path,
        name: &str,
        cols: Option<usize>,
    ) -> Result<Vec<f32>, MapFileError> {
        match self.take_checked(path, name, Dtype::F32, cols)?.data {
            SectionData::F32(v) => Ok(v),
            _ => unreachable!("dtype checked"),
        }
    }

    /// The keyframes, with their global descriptors from the f16 section.
    pub fn take_keyframes(&mut self, path: &Path) -> Result<Vec<Keyframe>, MapFileError> {
        let gdim = self.header.features.global.dim;
        let s = self.take_checked(path, "keyframes.global", Dtype::F16, Some(gdim))?;
        let SectionData::F16(globals) = s.data else {
            unreachable!("dtype checked")
        };
        if s.info.shape[0] != self.keyframes.len() {
            return Err(corrupt(
                path,
                format!(
                    "{} keyframes but {} global descriptors",
                    self.keyframes.len(),
                    s.info.shape[0]
                ),
            ));
        }
        let mut out = Vec::with_capacity(self.keyframes.len());
        for (i, meta) in self.keyframes.iter().enumerate() {
            let q = meta.pose_wxyz_t;
            let pose = pose_from_quaternion([q[4], q[5], q[6]], [q[0], q[1], q[2], q[3]])
                .map_err(|e| corrupt(path, format!("keyframe {} pose: {e}", meta.name)))?;
            meta.intrinsics
                .validate()
                .map_err(|e| corrupt(path, format!("keyframe {} intrinsics: {e}", meta.name)))?;
            self.header
                .colour_distortion
                .validate(&meta.intrinsics)
                .map_err(|e| corrupt(path, format!("keyframe {}: {e}", meta.name)))?;
            let correction = meta
                .correction_wxyz_t
                .map(|c| pose_from_quaternion([c[4], c[5], c[6]], [c[0], c[1], c[2], c[3]]))
                .transpose()
                .map_err(|e| corrupt(path, format!("keyframe {} correction: {e}", meta.name)))?;
            let global = globals[i * gdim..(i + 1) * gdim]
                .iter()
                .map(|h| h.to_f32())
                .collect();
            out.push(Keyframe {
                name: meta.name.clone(),
                pose,
                intrinsics: meta.intrinsics,
                global,
                correction,
            });
        }
        Ok(out)
    }
}

fn check_shape(path: &Path, name: &str, shape: &[usize], len: usize) -> Result<(), MapFileError> {
    let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if n != Some(len) {
        return Err(invalid(
            path,
            format!("tensor {name} has {len} values but shape {shape:?}"),
        ));
    }
    Ok(())
}

/// Writes `bytes` to a temporary file beside `path`, syncs it, and renames it over `path`: a
/// reader sees the old file or the complete new one, never a partial one.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), MapFileError> {
    let io = |source| MapFileError::Io {
        path: path.to_path_buf(),
        source,
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let file_name = path
        .file_name()
        .ok_or_else(|| invalid(path, "the path has no file name"))?
        .to_string_lossy()
        .into_owned();
    let tmp = dir.join(format!(".{file_name}.{}.partial", std::process::id()));
    let result = (|| {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(io(e));
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    pub(crate) fn features() -> FeatureInfo {
        FeatureInfo {
            local: ExtractorInfo {
                name: "xfeat".into(),
                dim: 64,
            },
            context: ExtractorInfo {
                name: "deeplabv3_mnv2_pascal".into(),
                dim: 256,
            },
            global: ExtractorInfo {
                name: "gem".into(),
                dim: 8,
            },
        }
    }

    pub(crate) fn keyframes() -> Vec<Keyframe> {
        (0..3)
            .map(|i| Keyframe {
                name: format!("frame-{i:06}"),
                pose: Pose::from_parts(
                    Translation3::new(0.1 * i as f64, -0.2, 1.5),
                    UnitQuaternion::from_euler_angles(0.1, 0.2 * i as f64, -0.3),
                ),
                intrinsics: Intrinsics::new(525.0, 525.0, 320.0, 240.0, 640, 480).unwrap(),
                global: (0..8).map(|j| (i * 8 + j) as f32 / 24.0 - 0.5).collect(),
                // One keyframe with a correction, the others without (both must round trip).
                correction: (i == 1).then(|| {
                    Pose::from_parts(
                        Translation3::new(0.01, -0.02, 0.005),
                        UnitQuaternion::from_euler_angles(0.002, -0.001, 0.003),
                    )
                }),
            })
            .collect()
    }

    fn sample_map() -> NeuralMap {
        let bounds = SceneBounds::new([-1.0, -0.5, 0.0], [2.0, 1.5, 3.0]).unwrap();
        let header = MapHeader::new(
            MapKind::Neural,
            features(),
            bounds,
            serde_json::json!({"field": {"levels": 2, "log2_table": 4}}),
        );
        let grid: Vec<f32> = (0..2 * 16 * 2)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 1e-4)
            .collect();
        let w: Vec<f32> = (0..32 * 4).map(|i| (i as f32 * 0.731).sin()).collect();
        NeuralMap {
            header,
            field_tensors: vec![
                Tensor::new("geo.grid", vec![2, 16, 2], grid),
                Tensor::new("geo.mlp.w0", vec![32, 4], w),
            ],
            keyframes: keyframes(),
            surface_points: (0..50)
                .map(|i| {
                    let t = i as f64 / 49.0;
                    Point3::new(-1.0 + 3.0 * t, 1.5 - 2.0 * t * t, 3.0 * (1.0 - t))
                })
                .collect(),
            // The middle keyframe observed nothing.
            keyframe_start: vec![0, 20, 20, 50],
        }
    }

    #[test]
    fn keyframe_point_offsets_must_partition_the_points() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.nlmap");
        for bad in [
            vec![0, 20, 50],
            vec![1, 20, 20, 50],
            vec![0, 30, 20, 50],
            vec![0, 20, 20, 49],
        ] {
            let mut map = sample_map();
            map.keyframe_start = bad.clone();
            let err = map.save(&path).unwrap_err().to_string();
            assert!(
                err.contains("bad.nlmap") && err.contains("offsets"),
                "{bad:?}: {err}"
            );
            assert!(!path.exists(), "no file is written");
        }
    }

    #[test]
    fn round_trip_within_f16() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scene.nlmap");
        let map = sample_map();
        let bytes = map.save(&path).unwrap();
        assert_eq!(bytes, fs::metadata(&path).unwrap().len());
        let back = NeuralMap::load(&path).unwrap();
        assert_eq!(back.header, map.header);
        assert_eq!(back.field_tensors.len(), map.field_tensors.len());
        for (a, b) in map.field_tensors.iter().zip(&back.field_tensors) {
            assert_eq!(a.name, b.name);
            assert_eq!(a.shape, b.shape);
            for (x, y) in a.data.iter().zip(&b.data) {
                // f16 keeps 11 significant bits; tiny values are subnormal with a fixed step.
                assert!((x - y).abs() <= x.abs() * 1e-3 + 1e-7, "{x} vs {y}");
            }
        }
        assert_eq!(back.keyframes.len(), 3);
        for (a, b) in map.keyframes.iter().zip(&back.keyframes) {
            assert_eq!(a.name, b.name);
            assert_eq!(a.intrinsics, b.intrinsics);
            assert!(
                (a.pose.to_homogeneous() - b.pose.to_homogeneous())
                    .abs()
                    .max()
                    < 1e-12
            );
            for (x, y) in a.global.iter().zip(&b.global) {
                assert!((x - y).abs() < 1e-3);
            }
            assert_eq!(a.correction.is_some(), b.correction.is_some());
            if let (Some(ca), Some(cb)) = (a.correction, b.correction) {
                let d = (ca.to_homogeneous() - cb.to_homogeneous()).abs().max();
                assert!(d < 1e-12, "{ca} vs {cb}");
            }
        }
        let tol = map.header.bounds.quantization_error() + 1e-12;
        assert_eq!(back.surface_points.len(), 50);
        for (a, b) in map.surface_points.iter().zip(&back.surface_points) {
            assert!((a - b).norm() <= tol, "{a} vs {b}");
        }
        assert_eq!(back.keyframe_start, map.keyframe_start);
        assert_eq!(back.keyframe_points(0).len(), 20);
        assert!(back.keyframe_points(1).is_empty());
        assert_eq!(back.keyframe_points(2).len(), 30);
        assert!(back.keyframe_points(3).is_empty(), "out of range");
        // No temporary file is left beside the map.
        let names: Vec<_> = fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1);
        assert_eq!(read_header(&path).unwrap().kind, MapKind::Neural);
    }

    fn written() -> (tempfile::TempDir, PathBuf, Vec<u8>) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scene.nlmap");
        sample_map().save(&path).unwrap();
        let bytes = fs::read(&path).unwrap();
        (dir, path, bytes)
    }

    fn assert_names_file(err: &MapFileError, path: &Path) {
        let msg = err.to_string();
        assert!(msg.contains(&path.display().to_string()), "{msg}");
    }

    #[test]
    fn refuses_truncated_files() {
        let (_dir, path, bytes) = written();
        for cut in [3, 10, 40, bytes.len() / 2, bytes.len() - 1] {
            fs::write(&path, &bytes[..cut]).unwrap();
            let err = NeuralMap::load(&path).unwrap_err();
            assert!(
                matches!(err, MapFileError::Truncated { .. }),
                "cut {cut}: {err}"
            );
            assert_names_file(&err, &path);
        }
    }

    #[test]
    fn refuses_bit_flips_anywhere() {
        let (_dir, path, bytes) = written();
        // Flip one bit in the header, the payload and the checksum (not the magic/version:
        // those have their own errors, tested below).
        for pos in [25, bytes.len() / 2, bytes.len() - 40, bytes.len() - 1] {
            let mut b = bytes.clone();
            b[pos] ^= 0x10;
            fs::write(&path, &b).unwrap();
            let err = NeuralMap::load(&path).unwrap_err();
            assert!(
                matches!(err, MapFileError::Checksum { .. }),
                "pos {pos}: {err}"
            );
            assert_names_file(&err, &path);
        }
    }

    #[test]
    fn refuses_other_versions_foreign_files_and_wrong_kinds() {
        let (dir, path, bytes) = written();
        let mut b = bytes.clone();
        b[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
        fs::write(&path, &b).unwrap();
        let err = NeuralMap::load(&path).unwrap_err();
        assert!(
            matches!(err, MapFileError::Version { found, .. } if found == FORMAT_VERSION + 1),
            "{err}"
        );
        assert!(err.to_string().contains("version"));
        assert_names_file(&err, &path);

        let foreign = dir.path().join("image.png");
        fs::write(
            &foreign,
            b"\x89PNG\r\n\x1a\n0000000000000000000000000000000000000000",
        )
        .unwrap();
        let err = NeuralMap::load(&foreign).unwrap_err();
        assert!(matches!(err, MapFileError::NotAMap { .. }), "{err}");
        assert_names_file(&err, &foreign);
        fs::write(&foreign, b"").unwrap();
        assert!(matches!(
            NeuralMap::load(&foreign).unwrap_err(),
            MapFileError::NotAMap { .. }
        ));

        let missing = dir.path().join("missing.nlmap");
        let err = NeuralMap::load(&missing).unwrap_err();
        assert!(matches!(err, MapFileError::Io { .. }));
        assert_names_file(&err, &missing);

        // A well-formed container of the other kind.
        let header = MapHeader::new(
            MapKind::Explicit,
            features(),
            SceneBounds::new([0.0; 3], [1.0; 3]).unwrap(),
            serde_json::Value::Null,
        );
        let other = dir.path().join("explicit.nlmap");
        Container::new(&other, &header, &keyframes())
            .unwrap()
            .write(&other)
            .unwrap();
        let err = NeuralMap::load(&other).unwrap_err();
        assert!(matches!(err, MapFileError::WrongKind { .. }), "{err}");
    }

    #[test]
    fn refuses_unstorable_values_and_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.nlmap");
        let mut map = sample_map();
        map.field_tensors[0].data[3] = f32::NAN;
        assert!(matches!(
            map.save(&path).unwrap_err(),
            MapFileError::Invalid { .. }
        ));
        let mut map = sample_map();
        map.field_tensors[1].data[0] = 1e6; // beyond f16
        assert!(map.save(&path).is_err());
        let mut map = sample_map();
        map.field_tensors[1].shape = vec![3, 3];
        assert!(map.save(&path).is_err());
        let mut map = sample_map();
        map.keyframes[1].global.pop();
        assert!(map.save(&path).is_err());
        assert!(fs::read_dir(dir.path()).unwrap().next().is_none());
    }

    #[test]
    fn vlad_codebook_round_trips_and_must_fit_the_descriptors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("vlad.nlmap");
        let mut map = sample_map();
        // 2 centres of the 64-d local descriptors would give 128-d keyframe descriptors; the
        // sample keyframes have 8-d ones, so a map saying 4 x 2 fits only with 2-d locals.
        map.header.features.local.dim = 2;
        let centres: Vec<f32> = (0..8).map(|i| i as f32 * 0.25 - 1.0).collect();
        map.header.vlad = Some(Vlad::from_centres(centres.clone(), 2).unwrap());
        map.save(&path).unwrap();
        let back = NeuralMap::load(&path).unwrap();
        assert_eq!(back.header.vlad.as_ref().unwrap().centres(), &centres[..]);
        assert_eq!(read_header(&path).unwrap().vlad, map.header.vlad);
        assert_eq!(back.field_tensors.len(), map.field_tensors.len());

        // A codebook that does not produce the keyframes' dimension is refused on write.
        map.header.vlad = Some(Vlad::from_centres(centres[..6].to_vec(), 2).unwrap());
        let bad = dir.path().join("bad.nlmap");
        let e = map.save(&bad).unwrap_err();
        assert!(e.to_string().contains("VLAD"), "{e}");
        assert!(!bad.exists());
    }

    #[test]
    fn colour_distortion_round_trips_and_a_folding_one_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lens.nlmap");
        let mut map = sample_map();
        assert!(map.header.colour_distortion.is_none());
        map.header.colour_distortion = RadialDistortion::new(-0.065, 0.01);
        map.save(&path).unwrap();
        let back = NeuralMap::load(&path).unwrap();
        assert_eq!(back.header.colour_distortion, map.header.colour_distortion);
        // Without one, the header says nothing (maps from before it existed read as pinhole).
        let plain = dir.path().join("plain.nlmap");
        sample_map().save(&plain).unwrap();
        assert!(read_header(&plain).unwrap().colour_distortion.is_none());
        // A model with no inverse inside the keyframes' images cannot be used.
        map.header.colour_distortion = RadialDistortion::new(-3.0, 0.0);
        let bad = dir.path().join("folding.nlmap");
        let e = map
            .save(&bad)
            .and_then(|_| NeuralMap::load(&bad).map(|_| 0))
            .unwrap_err();
        assert!(e.to_string().contains("folds over"), "{e}");
    }

    #[test]
    fn bounds_are_validated_and_quantize_in_range() {
        assert!(SceneBounds::new([0.0; 3], [1.0, 0.0, 1.0]).is_err());
        assert!(SceneBounds::new([0.0; 3], [1.0, f64::NAN, 1.0]).is_err());
        assert!(SceneBounds::new([0.0; 3], [1.0, 5000.0, 1.0]).is_err());
        let b = SceneBounds::new([-1.0; 3], [1.0; 3]).unwrap();
        assert_eq!(b.quantize(&Point3::new(-5.0, 0.0, 5.0)), [0, 32768, 65535]);
        let p = Point3::new(0.123, -0.456, 0.789);
        assert!((b.dequantize(b.quantize(&p)) - p).norm() <= b.quantization_error());
    }
}
