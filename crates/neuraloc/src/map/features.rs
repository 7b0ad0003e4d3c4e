//! What a map records of the 2D features it was built with: each extractor's name and
//! dimension ([`FeatureInfo`]), the names mapping gives the context features and the global
//! descriptors, and which global descriptor the keyframes carry ([`RetrievalKind`]). Queries
//! must be featurized with the same networks, and are checked against these records.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// The GeM exponent of the context map's global descriptor.
pub use neuraloc_features::global::GEM_P;

/// The name the map header gives GeM keyframe descriptors (of the DeepLab context map).
pub const GEM_NAME: &str = "gem3-deeplab-context";
/// The name the map header gives VLAD keyframe descriptors (over the local descriptors named
/// in `features.local`, with the codebook stored in the map).
pub const VLAD_NAME: &str = "vlad-local-descriptors";
/// The name the map header gives the context features.
pub const CONTEXT_NAME: &str = "deeplabv3-mnv2-pascal-concat-projection";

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

/// Which global descriptor the keyframes store (and queries are retrieved with).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum RetrievalKind {
    /// VLAD over the local descriptors, codebook learnt on the mapping frames.
    #[default]
    Vlad,
    /// GeM (p = 3) of the DeepLab context map.
    Gem,
}

impl RetrievalKind {
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "vlad" => Some(Self::Vlad),
            "gem" => Some(Self::Gem),
            _ => None,
        }
    }

    /// The name a map header gives the keyframe descriptors of this kind.
    pub fn global_name(self) -> &'static str {
        match self {
            Self::Vlad => VLAD_NAME,
            Self::Gem => GEM_NAME,
        }
    }

    /// The kind a map header's global descriptor name stands for.
    pub fn of(info: &FeatureInfo) -> Option<Self> {
        match info.global.name.as_str() {
            VLAD_NAME => Some(Self::Vlad),
            GEM_NAME => Some(Self::Gem),
            _ => None,
        }
    }
}
