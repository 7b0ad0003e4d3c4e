//! The `.nlmap` file: what mapping writes and localization reads.
//!
//! Layout (version 4; details and the version 3 layout still read in [`container`](self)):
//! ```text
//! magic "NLMAP\0\x1a\n" (8 bytes)   format version u32   file length u64
//! sections, back to back (f16 / f32 / u16 / u32 arrays)
//! index: UTF-8 JSON {header, keyframes, submaps, sections (dtype, shape, offset, SHA-256)}
//! index length u64   SHA-256 of the index
//! ```
//! The index is self-describing (map kind, feature extractors and dimensions, scene bounds,
//! hyper-parameters, keyframe names, poses and intrinsics, the submaps, and a table of the
//! binary sections with dtype, shape, byte range and checksum), so a map can be inspected with
//! `tail -c`. The field's tensors are stored as f16 (their values are small and the renders
//! change by far less than the localization error), keyframe global descriptors as f16, and the
//! sparse surface points as u16 per axis quantized in their submap's box (a step of extent /
//! 65535: 0.1 mm in a 6 m room).
//!
//! A neural map is a list of submaps ([`SubmapInfo`]): each has its own field over its own box
//! and is home to a contiguous range of the keyframes; a room is one submap, a building one per
//! room or part of a corridor. Each submap's sections are read and verified on their own
//! ([`NeuralMapFile`]), so that a localizer holds only the submaps its queries reach. Retrieval
//! is global: every keyframe's descriptor is in one section.
//!
//! Retrieval: `header.features.global` names what the keyframe descriptors are. For VLAD
//! (the default, see [`RetrievalKind`]) the codebook learnt on the mapping
//! frames travels with the map in the f32 section `retrieval.vlad_centres` [k, local dim]
//! (in memory: [`MapHeader::vlad`]), so that localization encodes a query exactly as mapping
//! encoded the keyframes. Version 3 maps (one field, the surface points grouped by keyframe)
//! still load, as one submap; older ones are refused.
//!
//! The same container carries the explicit baseline map (`MapKind::Explicit`, see
//! [`ExplicitMap`]), with f32 sections. Files are written to a temporary file beside the target
//! and renamed, so an interrupted write never leaves a partial map. Opening checks magic,
//! version, length and the index's checksum before it trusts anything, reading a section checks
//! its own, and every error names the file.
//!
//! One concept a file: [`container`](self) (the binary layout shared by both kinds), the
//! [`MapHeader`] with its typed [`MapHyper`], the [`FeatureInfo`] records, the [`Submap`], the
//! [`NeuralMap`] (in memory, opened by its index, written one submap at a time) and the
//! [`ExplicitMap`].

mod container;
mod error;
mod explicit;
mod features;
mod header;
mod neural;
mod submap;

pub use container::{read_header, FORMAT_VERSION, MAGIC, OLDEST_READ_VERSION, VLAD_SECTION};
pub use error::MapFileError;
pub use explicit::ExplicitMap;
pub use features::{
    ExtractorInfo, FeatureInfo, RetrievalKind, CONTEXT_NAME, GEM_NAME, GEM_P, VLAD_NAME,
};
pub use header::{
    Keyframe, MapHeader, MapHyper, MapKind, SceneBounds, TrainRecord, MAX_SCENE_EXTENT_M,
};
pub use neural::{submap_info, NeuralMap, NeuralMapFile, NeuralMapWriter, KEYFRAME_START_SECTION};
pub use submap::{
    bounds_of, check_keyframe_start, check_submaps_tile, keyframe_slice, LookAlikeMotion, Submap,
    SubmapInfo, Tensor,
};

pub(crate) use container::Container;

#[cfg(test)]
pub(crate) mod tests;
