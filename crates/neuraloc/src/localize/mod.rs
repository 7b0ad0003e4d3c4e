//! Localization of a query image in a map: configuration ([`config`]), candidate 3D points of
//! the retrieved keyframes ([`candidates`]), the matching graph ([`graph`]) and the pipeline
//! that runs every stage ([`pipeline`]).

pub mod candidates;
pub mod config;
pub mod graph;

pub use config::{GraphConfig, LocalizeConfig, Matcher, Variant};
pub use graph::{build_graph, GraphError, Side, SparseGraph};
