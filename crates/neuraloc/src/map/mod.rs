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
//! (the default, see [`RetrievalKind`]) the codebook learnt on the mapping
//! frames travels with the map in the f32 section `retrieval.vlad_centres` [k, local dim]
//! (in memory: [`MapHeader::vlad`]), so that localization encodes a query exactly as mapping
//! encoded the keyframes. Version 2 added that section. Version 3 groups the surface points by
//! the keyframe that observed them (section `points.keyframe_start`, see [`NeuralMap`]) instead
//! of merging them across keyframes; older maps are refused.
//!
//! The same container carries the explicit baseline map (`MapKind::Explicit`, see
//! [`ExplicitMap`]), with f32 sections. Files are written to a temporary file beside the target
//! and renamed, so an interrupted write never leaves a partial map. Loading checks magic, version,
//! length and checksum before it trusts anything, and names the file in every error.

//!
//! One concept a file: [`container`](self) (the binary layout shared by both kinds), the
//! [`MapHeader`] with its typed [`MapHyper`], the [`FeatureInfo`] records, the [`NeuralMap`]
//! and the [`ExplicitMap`].

mod container;
mod error;
mod explicit;
mod features;
mod header;
mod neural;

pub use container::{read_header, FORMAT_VERSION, MAGIC, VLAD_SECTION};
pub use error::MapFileError;
pub use explicit::ExplicitMap;
pub use features::{
    ExtractorInfo, FeatureInfo, RetrievalKind, CONTEXT_NAME, GEM_NAME, GEM_P, VLAD_NAME,
};
pub use header::{
    Keyframe, MapHeader, MapHyper, MapKind, SceneBounds, TrainRecord, MAX_SCENE_EXTENT_M,
};
pub use neural::{check_keyframe_start, keyframe_slice, NeuralMap, Tensor, KEYFRAME_START_SECTION};

pub(crate) use container::Container;

#[cfg(test)]
pub(crate) mod tests;
