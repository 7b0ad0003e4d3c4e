//! neuraloc: 6-DoF visual localization in a neural implicit map. This crate is the library: the
//! map file ([`map`]), the mapping and localization pipelines, evaluation, the configuration
//! and the HTTP service; the stages' building blocks live in `neuraloc-geometry`,
//! `neuraloc-data`, `neuraloc-features` and `neuraloc-field`, and the `neuraloc` command-line
//! tool in `neuraloc-cli` (see ARCHITECTURE.md for the layout).
//!
//! # Library use
//! Build a map with [`mapping::build_map`] (or `neuraloc map`), open it with a [`Localizer`]
//! and localize colour images: the result carries the camera-to-world pose, the inliers and
//! matches, the retrieved keyframes and the milliseconds of each stage. All settings come from
//! a [`Config`] (the same TOML file the CLI reads, see [`config`]).
//!
//! ```
//! use neuraloc::config::Auto;
//! use neuraloc::data::{Dataset, SynthConfig, SyntheticScene};
//! use neuraloc::mapping::build_map;
//! use neuraloc::{Config, Localizer};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // The XFeat and DeepLab weights (the example is skipped where they are not found).
//! let Some(models) = neuraloc::data::shared::require_shared("models") else {
//!     return Ok(());
//! };
//! let mut config = Config::default();
//! config.features.models_dir = Auto::Value(models.clone());
//! let models = config.models_dir().expect("configured above");
//!
//! // A small synthetic room, mapped as the explicit baseline (no training, so it is quick).
//! let dir = tempfile::tempdir()?;
//! let scene = SyntheticScene::new(SynthConfig::small(5).with_frames(16, 1))?;
//! let mut job = config.mapping_job(models.clone(), dir.path().join("cache"));
//! job.explicit = true;
//! let map = dir.path().join("room.nlmap");
//! build_map(&scene, "synthetic", "official", &job, &map, &mut |_| {})?;
//!
//! // Open it once, then localize any number of images (from any number of threads).
//! let localizer = Localizer::open(&map, &config.localize, &models)?;
//! let query = &scene.query()[0];
//! let image = scene.load_colour(query)?;
//! let result = localizer.localize(&image, &query.k_colour)?;
//! match result.pose {
//!     Some(t_world_cam) => println!("camera at {:?}", t_world_cam.translation.vector),
//!     None => println!("not localized: {:?}", result.failure),
//! }
//! println!(
//!     "{} inliers of {} matches, {:.0} ms ({:?})",
//!     result.inliers, result.matches, result.total_ms, result.stage_ms
//! );
//! assert!(result.keypoints > 0 && !result.retrieved.is_empty());
//! # Ok(())
//! # }
//! ```

pub use neuraloc_data as data;
pub use neuraloc_features as features;
pub use neuraloc_field as field;
pub use neuraloc_geometry as geometry;

pub mod config;
pub mod config_value;
pub mod evaluate;
pub mod localize;
pub mod localizer;

pub mod check_field;
pub mod map;
pub mod mapping;
pub mod poses;
pub mod serve;

pub use config::Config;
pub use localizer::{Localizer, LocalizerError};
