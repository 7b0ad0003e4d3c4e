//! The library's front door for localization: [`Localizer`] opens a map with the networks it
//! was built with and localizes images, without the command-line tool.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::geometry::Intrinsics;
use crate::localize::maps::preload_candidates;
use crate::localize::wire::localization_json;
use crate::localize::{
    localize_image_near, open_map, Localization, LocalizationMap, LocalizeConfig, LocalizeError,
    ModelFeaturizer, OpenedMap, QueryFeaturizer,
};
use crate::map::{MapFileError, MapHeader};

/// Why a [`Localizer`] could not be made.
#[derive(Debug, thiserror::Error)]
pub enum LocalizerError {
    #[error(transparent)]
    Map(#[from] MapFileError),
    #[error("{path}: the map has no keyframes")]
    NoKeyframes { path: PathBuf },
    #[error("bad localization settings: {0}")]
    Config(String),
    #[error("loading the query networks: {0}")]
    Networks(#[from] LocalizeError),
    #[error("{path}: preloading the candidates: {detail}")]
    Preload { path: PathBuf, detail: String },
}

/// A loaded map with its query networks, ready to localize images. `Send + Sync`: one
/// localizer serves many threads.
pub struct Localizer {
    opened: OpenedMap,
    featurizer: Box<dyn QueryFeaturizer>,
    config: LocalizeConfig,
}

impl Localizer {
    /// Opens `map_path` (neural or explicit) and loads the networks it was built with from
    /// `models_dir` (see [`Config::models_dir`](crate::Config::models_dir)), to localize with
    /// the `[localize]` settings `config`.
    pub fn open(
        map_path: &Path,
        config: &LocalizeConfig,
        models_dir: &Path,
    ) -> Result<Self, LocalizerError> {
        config
            .validate()
            .map_err(|e| LocalizerError::Config(e.in_section("localize").to_string()))?;
        let opened = open_map(map_path, config.candidate_settings())?;
        if opened.map.num_keyframes() == 0 {
            return Err(LocalizerError::NoKeyframes {
                path: map_path.to_path_buf(),
            });
        }
        let featurizer = ModelFeaturizer::for_map(
            &opened.header.features,
            models_dir,
            config.max_keypoints,
            config.context_scale,
        )?;
        if config.preload_candidates {
            preload_candidates(opened.map.as_ref()).map_err(|detail| LocalizerError::Preload {
                path: map_path.to_path_buf(),
                detail,
            })?;
        }
        Ok(Self::from_parts(
            opened,
            Box::new(featurizer),
            config.clone(),
        ))
    }

    /// A localizer from an opened map and any featurizer (other networks, precomputed
    /// features).
    pub fn from_parts(
        opened: OpenedMap,
        featurizer: Box<dyn QueryFeaturizer>,
        config: LocalizeConfig,
    ) -> Self {
        Self {
            opened,
            featurizer,
            config,
        }
    }

    /// The camera-to-world pose of `image`, seen by a camera with intrinsics `k` (of the
    /// image's size), with inliers, matches, the retrieved keyframes and milliseconds per
    /// stage. A query that cannot be localized is `Ok` with `pose: None` and the reason in
    /// `failure`; bad input (intrinsics of another size, non-finite features) is an error.
    pub fn localize(
        &self,
        image: &image::RgbImage,
        k: &Intrinsics,
    ) -> Result<Localization, LocalizeError> {
        self.localize_near(image, k, None)
    }

    /// [`Localizer::localize`] with a prior pose (camera-to-world), e.g. the previous frame's
    /// answer in a video: the keyframes near it are tried first, retrieval only when they do
    /// not give a confident pose (`Localization::prior` says which).
    pub fn localize_near(
        &self,
        image: &image::RgbImage,
        k: &Intrinsics,
        prior: Option<&crate::geometry::Pose>,
    ) -> Result<Localization, LocalizeError> {
        localize_image_near(
            self.opened.map.as_ref(),
            self.featurizer.as_ref(),
            image,
            k,
            &self.config,
            prior,
        )
    }

    /// The colour camera of the map's first keyframe: the query camera when queries come from
    /// the mapping sensor.
    pub fn map_camera(&self) -> Intrinsics {
        *self.opened.map.keyframe(0).intrinsics
    }

    /// The radial distortion a query camera with intrinsics `k` is localized with.
    pub fn query_lens(&self, k: &Intrinsics) -> crate::geometry::RadialDistortion {
        crate::localize::pipeline::query_lens(self.opened.map.as_ref(), &self.config, k)
    }

    /// The name of keyframe `i` (e.g. of [`Localization::retrieved`]).
    pub fn keyframe_name(&self, i: usize) -> &str {
        self.opened.map.keyframe(i).name
    }

    /// The opened map: its file, header and the map itself.
    pub fn opened(&self) -> &OpenedMap {
        &self.opened
    }

    /// The query networks, for the map's features.
    pub fn featurizer(&self) -> &dyn QueryFeaturizer {
        self.featurizer.as_ref()
    }

    pub fn map(&self) -> &dyn LocalizationMap {
        self.opened.map.as_ref()
    }

    pub fn header(&self) -> &MapHeader {
        &self.opened.header
    }

    /// The map file's path and size in bytes.
    pub fn map_file(&self) -> (&Path, u64) {
        (&self.opened.path, self.opened.bytes)
    }

    pub fn config(&self) -> &LocalizeConfig {
        &self.config
    }

    /// A localization as JSON (see [`localization_json`]).
    pub fn to_json(&self, l: &Localization) -> Value {
        localization_json(self.map(), l)
    }

    /// The parts, for a caller that shares them differently (the HTTP service).
    pub fn into_parts(self) -> (OpenedMap, Box<dyn QueryFeaturizer>, LocalizeConfig) {
        (self.opened, self.featurizer, self.config)
    }
}
