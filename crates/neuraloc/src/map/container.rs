//! The binary container every map kind shares: magic, format version, a JSON header
//! (map header, keyframe metadata, table of sections), the typed sections back to back, and a
//! SHA-256 of everything before it. Loading checks magic, version, length and checksum before
//! it trusts anything.

use std::fs;
use std::path::Path;

use half::f16;
use neuraloc_features::global::Vlad;
use neuraloc_geometry::pose::{pose_from_quaternion, pose_to_wxyz_t};
use neuraloc_geometry::Intrinsics;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::error::{corrupt, invalid, MapFileError};
use super::header::{Keyframe, MapHeader, MapKind};

/// The first bytes of every map file. The `\0\x1a\n` tail catches text-mode transfers and
/// tells a map from a text file at a glance.
pub const MAGIC: [u8; 8] = *b"NLMAP\0\x1a\n";
/// The version of the layout and of the meaning of its contents. Bump it whenever either changes:
/// a map of another version is refused rather than misread.
pub const FORMAT_VERSION: u32 = 3;
/// The section holding the VLAD codebook of the keyframe descriptors.
pub const VLAD_SECTION: &str = "retrieval.vlad_centres";

const PREAMBLE: usize = 8 + 4 + 8;
const CHECKSUM_LEN: usize = 32;
/// A header larger than this is not something we wrote (keyframe metadata is ~300 bytes each).
const MAX_HEADER_BYTES: u64 = 256 << 20;

/// Reads only the header of a map file (any kind), after the full verification.
pub fn read_header(path: &Path) -> Result<MapHeader, MapFileError> {
    Ok(Container::read(path)?.header)
}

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
        neuraloc_util::fs::write_atomically(path, &bytes).map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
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
