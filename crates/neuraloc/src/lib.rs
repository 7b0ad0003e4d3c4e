//! neuraloc: 6-DoF visual localization in a neural implicit map. This crate holds the map file,
//! the mapping and localization pipelines, evaluation, and the command-line tool; the stages
//! themselves live in `neuraloc-geometry`, `neuraloc-data`, `neuraloc-features` and
//! `neuraloc-field`.

pub use neuraloc_data as data;
pub use neuraloc_features as features;
pub use neuraloc_field as field;
pub use neuraloc_geometry as geometry;

pub mod evaluate;
pub mod localize;

pub mod explicit_map;
pub mod map_file;
pub mod mapping;
pub mod serve;
