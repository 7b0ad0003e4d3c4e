//! Localization of a query image in a map: configuration ([`config`]), candidate 3D points of
//! the retrieved keyframes ([`candidates`]), the matching graph ([`graph`]), the two maps behind
//! one trait ([`maps`]) and the pipeline that runs every stage ([`pipeline`]).

pub mod candidates;
pub mod config;
pub mod featurizer;
pub mod field_renderer;
pub mod graph;
pub mod guided;
pub mod lru;
pub mod maps;
pub mod open;
pub mod pipeline;
pub mod scores;
pub mod spares;
#[cfg(test)]
mod tests;
pub mod verify;
pub mod wire;

pub use config::{CandidateDepth, GraphConfig, LocalizeConfig, Matcher, Variant};
pub use featurizer::ModelFeaturizer;
pub use field_renderer::FieldRenderer;
pub use graph::{build_graph, GraphError, Side, SparseGraph};
pub use maps::{ExplicitLocalizationMap, NeuralLocalizationMap};
pub use open::{open_map, OpenedMap};
pub use pipeline::{
    keyframes_near, localize_features, localize_features_near, localize_image, localize_image_near,
    query_global, retrieve, Correspondence, Localization, LocalizationMap, LocalizeError,
    PriorOutcome, QueryFeatures, QueryFeaturizer, Residency, SubmapAttempt, STAGES,
};
