//! The binary container every map kind shares, written by [`ContainerWriter`] and read by
//! [`Container`].
//!
//! Version 4, written (all integers little-endian):
//! ```text
//! magic "NLMAP\0\x1a\n" (8) | version u32 | file length u64
//! sections, back to back (f16 / f32 / u16 / u32 arrays)
//! index: UTF-8 JSON {header, keyframes, submaps, sections: [{name, dtype, shape, offset, sha256}]}
//! index length u64 | SHA-256 of the index (32)
//! ```
//! Each section carries its own SHA-256, checked whenever it is read, and the index carries
//! the checksum of none but itself: a reader maps the file and reads only what it needs (the
//! index to open a map; one submap's sections when a query reaches it), so that opening a
//! building's map costs what its index costs. The index comes last so that a writer streams
//! the sections as they are produced (one submap at a time) instead of holding the whole map;
//! the file length in the preamble, patched in when the file is complete, tells a cut file
//! from a damaged one.
//!
//! Version 3, still read: `magic | version | header length u64 | header JSON | sections |
//! SHA-256 of everything before it`, one checksum verified when the file is opened (the file is
//! read whole: version 3 maps are single rooms). Its neural sections have the names of a map
//! without submaps; `neural.rs` reads them as one submap.
//!
//! Why `memmap2` rather than reading: a localizer that drops a submap under its memory budget
//! and needs it again reads it back from the page cache without a copy of the file in memory.
//! Maps are only ever replaced by a rename (see `neuraloc_util::fs`), never rewritten in place,
//! so a mapped file does not change under its reader.

use std::fs;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use half::f16;
use neuraloc_features::global::Vlad;
use neuraloc_geometry::pose::{pose_from_quaternion, pose_to_wxyz_t};
use neuraloc_geometry::Intrinsics;
use neuraloc_util::fs::AtomicWriter;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::error::{corrupt, invalid, MapFileError};
use super::header::{Keyframe, MapHeader, MapKind};
use super::submap::SubmapInfo;

/// The first bytes of every map file. The `\0\x1a\n` tail catches text-mode transfers and
/// tells a map from a text file at a glance.
pub const MAGIC: [u8; 8] = *b"NLMAP\0\x1a\n";
/// The version of the layout and of the meaning of its contents. Bump it whenever either changes:
/// a map of an unknown version is refused rather than misread.
pub const FORMAT_VERSION: u32 = 4;
/// The older version this build still reads (single-room maps without submaps).
pub const OLDEST_READ_VERSION: u32 = 3;
/// The section holding the VLAD codebook of the keyframe descriptors.
pub const VLAD_SECTION: &str = "retrieval.vlad_centres";
/// The section of the keyframes' global descriptors.
const GLOBAL_SECTION: &str = "keyframes.global";

/// magic, version, file length (v4) or header length (v3).
const PREAMBLE: usize = 8 + 4 + 8;
const CHECKSUM_LEN: usize = 32;
/// index length + its checksum.
const TRAILER: usize = 8 + CHECKSUM_LEN;
/// An index larger than this is not something we wrote (keyframe metadata is ~300 bytes each).
const MAX_INDEX_BYTES: u64 = 256 << 20;

/// Reads only the header of a map file (any kind and version): the index alone is verified.
pub fn read_header(path: &Path) -> Result<MapHeader, MapFileError> {
    Ok(Container::open(path)?.header)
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
    /// Hex SHA-256 of the section's bytes (version 4; version 3 has one for the whole file).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub sha256: String,
}

impl SectionInfo {
    fn elements(&self) -> Option<usize> {
        self.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
    }

    fn byte_len(&self) -> Option<u64> {
        Some(self.elements()?.checked_mul(self.dtype.size())? as u64)
    }
}

/// A section's values, decoded.
pub(crate) enum SectionData {
    F16(Vec<f16>),
    F32(Vec<f32>),
    U16(Vec<u16>),
    U32(Vec<u32>),
}

impl SectionData {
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

/// Keyframe metadata in the index; the global descriptors go to an f16 section.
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
struct Index {
    header: MapHeader,
    keyframes: Vec<KeyframeMeta>,
    /// The neural map's submaps (absent in version 3 and in explicit maps).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    submaps: Vec<SubmapInfo>,
    sections: Vec<SectionInfo>,
    /// The whole file's length (version 4), which the preamble repeats.
    #[serde(default)]
    file_length: u64,
}

/// Writes a container section by section to a temporary file and publishes it whole
/// ([`ContainerWriter::finish`]); dropped unfinished, it leaves nothing behind.
pub(crate) struct ContainerWriter {
    path: PathBuf,
    out: AtomicWriter,
    sections: Vec<SectionInfo>,
    /// Payload bytes written so far.
    offset: u64,
}

impl ContainerWriter {
    pub fn create(path: &Path) -> Result<Self, MapFileError> {
        let io = |source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut out = AtomicWriter::create(path).map_err(io)?;
        out.write_all(&MAGIC).map_err(io)?;
        out.write_all(&FORMAT_VERSION.to_le_bytes()).map_err(io)?;
        // The file length, patched in by `finish`.
        out.write_all(&0u64.to_le_bytes()).map_err(io)?;
        Ok(Self {
            path: path.to_path_buf(),
            out,
            sections: Vec::new(),
            offset: 0,
        })
    }

    fn io(&self, source: std::io::Error) -> MapFileError {
        MapFileError::Io {
            path: self.path.clone(),
            source,
        }
    }

    /// Appends one section of `count` values encoded into `bytes`.
    fn push_bytes(
        &mut self,
        name: &str,
        dtype: Dtype,
        shape: &[usize],
        count: usize,
        bytes: &[u8],
    ) -> Result<(), MapFileError> {
        check_shape(&self.path, name, shape, count)?;
        if self.sections.iter().any(|s| s.name == name) {
            return Err(invalid(&self.path, format!("section {name} written twice")));
        }
        self.out.write_all(bytes).map_err(|e| self.io(e))?;
        self.sections.push(SectionInfo {
            name: name.to_string(),
            dtype,
            shape: shape.to_vec(),
            offset: self.offset,
            sha256: hex(&Sha256::digest(bytes)),
        });
        self.offset += bytes.len() as u64;
        Ok(())
    }

    /// Adds an f32 array stored as f16, refusing values that f16 cannot hold.
    pub fn push_f16(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[f32],
    ) -> Result<(), MapFileError> {
        let mut bytes = Vec::with_capacity(data.len() * 2);
        for &x in data {
            let h = f16::from_f32(x);
            if !h.is_finite() {
                return Err(invalid(
                    &self.path,
                    format!("tensor {name} holds {x}, which f16 cannot store"),
                ));
            }
            bytes.extend(h.to_le_bytes());
        }
        self.push_bytes(name, Dtype::F16, shape, data.len(), &bytes)
    }

    /// Adds an f32 array stored as f32, refusing non-finite values.
    pub fn push_f32(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[f32],
    ) -> Result<(), MapFileError> {
        if data.iter().any(|x| !x.is_finite()) {
            return Err(invalid(&self.path, format!("tensor {name} is not finite")));
        }
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.push_bytes(name, Dtype::F32, shape, data.len(), &bytes)
    }

    pub fn push_u16(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[u16],
    ) -> Result<(), MapFileError> {
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.push_bytes(name, Dtype::U16, shape, data.len(), &bytes)
    }

    pub fn push_u32(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[u32],
    ) -> Result<(), MapFileError> {
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.push_bytes(name, Dtype::U32, shape, data.len(), &bytes)
    }

    /// Copies a section of another container, verified on the way, under a new name.
    pub fn copy_section(
        &mut self,
        from: &Container,
        name: &str,
        as_name: &str,
    ) -> Result<(), MapFileError> {
        let (info, bytes) = from.verified_bytes(name)?;
        let count = info.elements().unwrap_or(0);
        let (dtype, shape) = (info.dtype, info.shape.clone());
        self.push_bytes(as_name, dtype, &shape, count, bytes)?;
        from.release_section(info);
        Ok(())
    }

    /// Validates the header and keyframes, adds the keyframes' descriptors and the VLAD
    /// codebook, writes the index and publishes the file; returns its size in bytes.
    pub fn finish(
        mut self,
        header: &MapHeader,
        keyframes: &[Keyframe],
        submaps: &[SubmapInfo],
    ) -> Result<u64, MapFileError> {
        let path = self.path.clone();
        header.bounds.validate().map_err(|e| invalid(&path, e))?;
        let gdim = header.features.global.dim;
        let mut globals = Vec::with_capacity(keyframes.len() * gdim);
        let mut metas = Vec::with_capacity(keyframes.len());
        for kf in keyframes {
            if kf.global.len() != gdim {
                return Err(invalid(
                    &path,
                    format!(
                        "keyframe {} has a {}-d global descriptor, the header says {gdim}",
                        kf.name,
                        kf.global.len()
                    ),
                ));
            }
            kf.intrinsics
                .validate()
                .map_err(|e| invalid(&path, format!("keyframe {}: {e}", kf.name)))?;
            let pose = pose_to_wxyz_t(&kf.pose);
            if !pose.iter().all(|v| v.is_finite()) {
                return Err(invalid(
                    &path,
                    format!("keyframe {} pose is not finite", kf.name),
                ));
            }
            let correction = kf.correction.as_ref().map(pose_to_wxyz_t);
            if correction.is_some_and(|c| !c.iter().all(|v| v.is_finite())) {
                return Err(invalid(
                    &path,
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
        self.push_f16(GLOBAL_SECTION, &[keyframes.len(), gdim], &globals)?;
        if let Some(v) = &header.vlad {
            if v.dim() != header.features.local.dim || v.output_dim() != gdim {
                return Err(invalid(
                    &path,
                    format!(
                        "VLAD codebook of {} x {} does not give the header's {gdim}-d global \
                         descriptors of {}-d local ones",
                        v.k(),
                        v.dim(),
                        header.features.local.dim
                    ),
                ));
            }
            self.push_f32(VLAD_SECTION, &[v.k(), v.dim()], v.centres())?;
        }
        for s in submaps {
            s.validate(keyframes.len()).map_err(|e| invalid(&path, e))?;
        }
        let mut index = Index {
            header: header.clone(),
            keyframes: metas,
            submaps: submaps.to_vec(),
            sections: std::mem::take(&mut self.sections),
            file_length: 0,
        };
        // The length is part of the index: serialise once to know the index's size, then with
        // the length (the digits of a length only grow the index by a few bytes; retry if the
        // count changed).
        let mut json = Vec::new();
        for _ in 0..3 {
            json = serde_json::to_vec(&index)
                .map_err(|e| invalid(&path, format!("header does not serialize: {e}")))?;
            let total = (PREAMBLE as u64) + self.offset + json.len() as u64 + TRAILER as u64;
            if index.file_length == total {
                break;
            }
            index.file_length = total;
        }
        let total = index.file_length;
        let io = |source| MapFileError::Io {
            path: path.clone(),
            source,
        };
        self.out.write_all(&json).map_err(io)?;
        self.out
            .write_all(&(json.len() as u64).to_le_bytes())
            .map_err(io)?;
        self.out.write_all(&Sha256::digest(&json)).map_err(io)?;
        self.out.seek(SeekFrom::Start(12)).map_err(io)?;
        self.out.write_all(&total.to_le_bytes()).map_err(io)?;
        self.out.commit().map_err(io)?;
        Ok(total)
    }
}

/// The bytes of an opened map file.
enum Backing {
    /// Version 4: mapped; sections are checked when read.
    Mapped(memmap2::Mmap),
    /// Version 3: read whole and checked whole when opened.
    Owned(Vec<u8>),
}

impl Backing {
    fn bytes(&self) -> &[u8] {
        match self {
            Backing::Mapped(m) => m,
            Backing::Owned(v) => v,
        }
    }

    /// Unmaps the pages of `len` bytes at `start` once their contents are copied out, so that
    /// the process's resident memory holds what it decoded and not, besides it, every section
    /// it ever read: pages of a mapped file count as resident until unmapped, and a localizer
    /// that cycles through a building's submaps, or the mapping pass that reads them all,
    /// would otherwise end up holding the whole file (measured on the 12-room building of
    /// `bench scale`, 79 MB: the look-alike pass peaked at 211 MiB resident, 138 MiB with the
    /// pages handed back). The pages stay in the page cache; the next read maps them again.
    fn release(&self, start: usize, len: usize) {
        #[cfg(unix)]
        if let Backing::Mapped(m) = self {
            // SAFETY: the mapping is private and read-only, so none of its pages was ever
            // written: MADV_DONTNEED drops them and a later access reads the same bytes back
            // from the file, which maps never change in place (module doc). A borrow into the
            // range therefore still sees what it saw. Failure only leaves the pages mapped.
            let _ =
                unsafe { m.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, len) };
        }
        #[cfg(not(unix))]
        let _ = (start, len);
    }
}

/// An opened map file: its verified index, and its sections read on demand.
pub(crate) struct Container {
    path: PathBuf,
    pub version: u32,
    pub header: MapHeader,
    keyframes: Vec<KeyframeMeta>,
    pub submaps: Vec<SubmapInfo>,
    sections: Vec<SectionInfo>,
    bytes: Backing,
    /// Where the payload starts in the file.
    payload_start: usize,
}

impl Container {
    /// Opens a container of either version: checks magic, version, length and the index's
    /// checksum (version 3: the whole file's), and that the sections tile the payload.
    pub fn open(path: &Path) -> Result<Self, MapFileError> {
        let p = || path.to_path_buf();
        let io = |source| MapFileError::Io { path: p(), source };
        let file = fs::File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len() as usize;
        let truncated = |detail: String| MapFileError::Truncated { path: p(), detail };
        let mut head = [0u8; PREAMBLE];
        let got = read_prefix(&file, &mut head).map_err(io)?;
        if got < MAGIC.len() || head[..MAGIC.len()] != MAGIC {
            // A file cut inside the magic is still recognisably ours.
            if got > 0 && got < MAGIC.len() && MAGIC.starts_with(&head[..got]) {
                return Err(truncated(format!("{got} bytes")));
            }
            return Err(MapFileError::NotAMap { path: p() });
        }
        if got < PREAMBLE {
            return Err(truncated(format!("{got} bytes")));
        }
        let version = u32::from_le_bytes(head[8..12].try_into().unwrap());
        let word = u64::from_le_bytes(head[12..20].try_into().unwrap());
        match version {
            FORMAT_VERSION => Self::open_v4(path, file, len, word),
            3 => {
                drop(file);
                let bytes = fs::read(path).map_err(io)?;
                Self::open_v3(path, bytes)
            }
            found => Err(MapFileError::Version {
                path: p(),
                found,
                expected: FORMAT_VERSION,
            }),
        }
    }

    fn open_v4(
        path: &Path,
        file: fs::File,
        len: usize,
        recorded: u64,
    ) -> Result<Self, MapFileError> {
        let truncated = |detail: String| MapFileError::Truncated {
            path: path.to_path_buf(),
            detail,
        };
        if (len as u64) < recorded {
            return Err(truncated(format!("{len} bytes, the file says {recorded}")));
        }
        if (len as u64) > recorded || len < PREAMBLE + TRAILER {
            // Longer than it says, or a length that cannot hold an index: a damaged preamble.
            return Err(MapFileError::Checksum {
                path: path.to_path_buf(),
            });
        }
        // SAFETY: maps are replaced by rename, never modified in place (module doc), so the
        // mapped bytes do not change while this container holds them.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let trailer = &map[len - TRAILER..];
        let index_len = u64::from_le_bytes(trailer[..8].try_into().unwrap());
        if index_len > MAX_INDEX_BYTES || index_len as usize > len - PREAMBLE - TRAILER {
            return Err(MapFileError::Checksum {
                path: path.to_path_buf(),
            });
        }
        let index_start = len - TRAILER - index_len as usize;
        let json = &map[index_start..len - TRAILER];
        if Sha256::digest(json)[..] != trailer[8..] {
            return Err(MapFileError::Checksum {
                path: path.to_path_buf(),
            });
        }
        let index: Index =
            serde_json::from_slice(json).map_err(|e| corrupt(path, format!("index: {e}")))?;
        if index.file_length != recorded {
            return Err(corrupt(
                path,
                "the index and the preamble disagree on the length",
            ));
        }
        let payload = index_start - PREAMBLE;
        Self::from_index(path, FORMAT_VERSION, index, Backing::Mapped(map), payload)
    }

    fn open_v3(path: &Path, bytes: Vec<u8>) -> Result<Self, MapFileError> {
        let p = || path.to_path_buf();
        let truncated = |detail: String| MapFileError::Truncated { path: p(), detail };
        if bytes.len() < PREAMBLE + CHECKSUM_LEN {
            return Err(truncated(format!("{} bytes", bytes.len())));
        }
        let header_len = u64::from_le_bytes(bytes[12..20].try_into().unwrap());
        if header_len > MAX_INDEX_BYTES {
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
        let index: Option<Index> = serde_json::from_slice(&bytes[PREAMBLE..header_end]).ok();
        if Sha256::digest(&bytes[..body_end])[..] != bytes[body_end..] {
            // The payload size the header promises: tells a cut file from a damaged one.
            let expected = index.as_ref().and_then(|h| {
                h.sections
                    .iter()
                    .try_fold(0u64, |acc, s| Some(acc + s.byte_len()?))
            });
            if let Some(expected) = expected {
                if header_end as u64 + expected + CHECKSUM_LEN as u64 > bytes.len() as u64 {
                    return Err(truncated(format!(
                        "{} bytes, the header promises {}",
                        bytes.len(),
                        header_end as u64 + expected + CHECKSUM_LEN as u64
                    )));
                }
            }
            return Err(MapFileError::Checksum { path: p() });
        }
        let index = index.ok_or_else(|| {
            let err = serde_json::from_slice::<Index>(&bytes[PREAMBLE..header_end])
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            corrupt(path, format!("header: {err}"))
        })?;
        let payload = body_end - header_end;
        let mut c = Self::from_index(path, 3, index, Backing::Owned(bytes), payload)?;
        // Version 3 sections follow the header, not the preamble.
        c.payload_start = header_end;
        Ok(c)
    }

    /// Checks the index against the payload's size and loads the VLAD codebook.
    fn from_index(
        path: &Path,
        version: u32,
        index: Index,
        bytes: Backing,
        payload_len: usize,
    ) -> Result<Self, MapFileError> {
        index
            .header
            .bounds
            .validate()
            .map_err(|e| corrupt(path, e))?;
        let mut cursor = 0u64;
        for info in &index.sections {
            let len = info
                .byte_len()
                .ok_or_else(|| corrupt(path, format!("section {} shape overflows", info.name)))?;
            if info.offset != cursor || info.offset + len > payload_len as u64 {
                return Err(corrupt(
                    path,
                    format!("section {} lies outside the payload", info.name),
                ));
            }
            cursor += len;
        }
        if cursor != payload_len as u64 {
            return Err(corrupt(path, "payload is longer than its sections"));
        }
        for s in &index.submaps {
            s.validate(index.keyframes.len())
                .map_err(|e| corrupt(path, e))?;
        }
        let mut c = Self {
            path: path.to_path_buf(),
            version,
            header: index.header,
            keyframes: index.keyframes,
            submaps: index.submaps,
            sections: index.sections,
            bytes,
            payload_start: PREAMBLE,
        };
        if c.has(VLAD_SECTION) {
            let ldim = c.header.features.local.dim;
            let centres = c.f32(VLAD_SECTION, Some(ldim))?;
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

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn expect_kind(&self, expected: MapKind) -> Result<(), MapFileError> {
        if self.header.kind != expected {
            return Err(MapFileError::WrongKind {
                path: self.path.clone(),
                found: self.header.kind,
                expected,
            });
        }
        Ok(())
    }

    pub fn has(&self, name: &str) -> bool {
        self.sections.iter().any(|s| s.name == name)
    }

    /// The names of the sections, in file order.
    pub fn section_names(&self) -> impl Iterator<Item = &str> {
        self.sections.iter().map(|s| s.name.as_str())
    }

    /// The shape of a section, if it exists.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.sections
            .iter()
            .find(|s| s.name == name)
            .map(|s| s.shape.as_slice())
    }

    /// A section's bytes, after its checksum (version 4; version 3 was checked whole).
    fn verified_bytes(&self, name: &str) -> Result<(&SectionInfo, &[u8]), MapFileError> {
        let info = self
            .sections
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| corrupt(&self.path, format!("section {name} is missing")))?;
        let start = self.payload_start + info.offset as usize;
        let len = info.byte_len().unwrap_or(0) as usize;
        let raw = &self.bytes.bytes()[start..start + len];
        if self.version >= 4 && hex(&Sha256::digest(raw)) != info.sha256 {
            return Err(MapFileError::Checksum {
                path: self.path.clone(),
            });
        }
        Ok((info, raw))
    }

    /// Hands back the mapped pages of a section whose bytes were copied out.
    fn release_section(&self, info: &SectionInfo) {
        let start = self.payload_start + info.offset as usize;
        self.bytes
            .release(start, info.byte_len().unwrap_or(0) as usize);
    }

    /// A section, verified, of this dtype and (optionally) `[N, cols]` shape.
    fn read(
        &self,
        name: &str,
        dtype: Dtype,
        cols: Option<usize>,
    ) -> Result<SectionData, MapFileError> {
        let (info, raw) = self.verified_bytes(name)?;
        if info.dtype != dtype {
            return Err(corrupt(
                &self.path,
                format!("section {name} is {:?}", info.dtype),
            ));
        }
        if let Some(cols) = cols {
            if info.shape.len() != 2 || info.shape[1] != cols {
                return Err(corrupt(
                    &self.path,
                    format!(
                        "section {name} has shape {:?}, expected [N, {cols}]",
                        info.shape
                    ),
                ));
            }
        }
        let data = SectionData::read_le(info.dtype, raw);
        self.release_section(info);
        let finite = match &data {
            SectionData::F16(v) => v.iter().all(|x| x.is_finite()),
            SectionData::F32(v) => v.iter().all(|x| x.is_finite()),
            _ => true,
        };
        if !finite {
            return Err(corrupt(&self.path, format!("section {name} is not finite")));
        }
        Ok(data)
    }

    pub fn u16(&self, name: &str, cols: Option<usize>) -> Result<Vec<u16>, MapFileError> {
        match self.read(name, Dtype::U16, cols)? {
            SectionData::U16(v) => Ok(v),
            _ => unreachable!("dtype checked"),
        }
    }

    pub fn u32(&self, name: &str, cols: Option<usize>) -> Result<Vec<u32>, MapFileError> {
        match self.read(name, Dtype::U32, cols)? {
            SectionData::U32(v) => Ok(v),
            _ => unreachable!("dtype checked"),
        }
    }

    pub fn f32(&self, name: &str, cols: Option<usize>) -> Result<Vec<f32>, MapFileError> {
        match self.read(name, Dtype::F32, cols)? {
            SectionData::F32(v) => Ok(v),
            _ => unreachable!("dtype checked"),
        }
    }

    /// An f16 section, widened to f32, with its shape.
    pub fn f16_as_f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), MapFileError> {
        let shape = self.shape(name).map(<[usize]>::to_vec).unwrap_or_default();
        match self.read(name, Dtype::F16, None)? {
            SectionData::F16(v) => Ok((shape, v.iter().map(|h| h.to_f32()).collect())),
            _ => unreachable!("dtype checked"),
        }
    }

    /// The keyframes, with their global descriptors from the f16 section.
    pub fn keyframes(&self) -> Result<Vec<Keyframe>, MapFileError> {
        let path = &self.path;
        let gdim = self.header.features.global.dim;
        let SectionData::F16(globals) = self.read(GLOBAL_SECTION, Dtype::F16, Some(gdim))? else {
            unreachable!("dtype checked")
        };
        if globals.len() != self.keyframes.len() * gdim {
            return Err(corrupt(
                path,
                format!(
                    "{} keyframes but {} global descriptors",
                    self.keyframes.len(),
                    globals.len() / gdim.max(1)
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

    /// The number of keyframes the index lists.
    pub fn num_keyframes(&self) -> usize {
        self.keyframes.len()
    }
}

/// Reads as many bytes as the file has, up to `buf`'s length.
fn read_prefix(mut file: &fs::File, buf: &mut [u8]) -> std::io::Result<usize> {
    use std::io::Read;
    let mut got = 0;
    while got < buf.len() {
        match file.read(&mut buf[got..])? {
            0 => break,
            n => got += n,
        }
    }
    Ok(got)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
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
