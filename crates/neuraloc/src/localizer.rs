//! The library's front door for localization: [`Localizer`] opens a map with the networks it
//! was built with and localizes images, without the command-line tool. Also the two pieces the
//! CLI and the service share: reading `fx,fy,cx,cy` ([`parse_intrinsics`]) and a localization
//! as JSON ([`localization_json`]).

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::config::Config;
use crate::geometry::pose::pose_to_wxyz_t;
use crate::geometry::Intrinsics;
use crate::localize::maps::preload_candidates;
use crate::localize::{
    localize_image, open_map, Localization, LocalizationMap, LocalizeConfig, LocalizeError,
    ModelFeaturizer, OpenedMap, QueryFeaturizer,
};
use crate::map_file::{MapFileError, MapHeader};

/// Why a [`Localizer`] could not be made.
#[derive(Debug, thiserror::Error)]
pub enum LocalizerError {
    #[error(transparent)]
    Map(#[from] MapFileError),
    #[error("{path}: the map has no keyframes")]
    NoKeyframes { path: PathBuf },
    #[error(
        "no model weights folder: set features.models_dir in the config, NEURALOC_MODELS, or \
         place the checkout beside shared/ (shared/models)"
    )]
    NoModels,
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
    /// Opens `map_path` (neural or explicit) and loads the networks it was built with, from
    /// the config's models folder (`features.models_dir`, `"auto"`: `NEURALOC_MODELS` or
    /// `shared/models`), with the config's `[localize]` settings.
    pub fn open(map_path: &Path, config: &Config) -> Result<Self, LocalizerError> {
        let models = config.models_dir().ok_or(LocalizerError::NoModels)?;
        Self::open_with_models(map_path, &config.localize, &models)
    }

    /// [`Localizer::open`] with the localization settings and weights folder given directly.
    pub fn open_with_models(
        map_path: &Path,
        config: &LocalizeConfig,
        models_dir: &Path,
    ) -> Result<Self, LocalizerError> {
        config.validate().map_err(LocalizerError::Config)?;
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
        localize_image(
            self.opened.map.as_ref(),
            self.featurizer.as_ref(),
            image,
            k,
            &self.config,
        )
    }

    /// The colour camera of the map's first keyframe: the query camera when queries come from
    /// the mapping sensor.
    pub fn map_camera(&self) -> Intrinsics {
        *self.opened.map.keyframe(0).intrinsics
    }

    /// The name of keyframe `i` (e.g. of [`Localization::retrieved`]).
    pub fn keyframe_name(&self, i: usize) -> &str {
        self.opened.map.keyframe(i).name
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

/// `fx,fy,cx,cy` as four finite numbers; the error says which part is wrong.
pub fn parse_intrinsics(s: &str) -> Result<[f64; 4], String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 4 {
        return Err(format!(
            "expected four numbers fx,fy,cx,cy, got {}",
            parts.len()
        ));
    }
    let mut out = [0.0; 4];
    for ((slot, part), name) in out.iter_mut().zip(&parts).zip(["fx", "fy", "cx", "cy"]) {
        *slot = parse_number(name, part)?;
    }
    Ok(out)
}

/// One intrinsic parameter: a finite number.
pub fn parse_number(name: &str, v: &str) -> Result<f64, String> {
    let x: f64 = v
        .trim()
        .parse()
        .map_err(|_| format!("{name}={v:?} is not a number"))?;
    if !x.is_finite() {
        return Err(format!("{name}={v:?} is not finite"));
    }
    Ok(x)
}

/// The JSON of one localization, as `neuraloc localize --json` prints it and the service
/// answers: `success`, `failure`, `t_world_cam` (4x4, camera-to-world), `qw_qx_qy_qz_tx_ty_tz`,
/// `inliers`, `matches`, `keypoints`, `candidates`, `retrieved` (index, name, score),
/// `stage_ms` and `total_ms`.
pub fn localization_json(map: &dyn LocalizationMap, l: &Localization) -> Value {
    let matrix = l.pose.map(|p| {
        let m = p.to_homogeneous();
        (0..4)
            .map(|r| (0..4).map(|c| m[(r, c)]).collect::<Vec<f64>>())
            .collect::<Vec<_>>()
    });
    let retrieved: Vec<Value> = l
        .retrieved
        .iter()
        .map(|&(i, score)| json!({"index": i, "name": map.keyframe(i).name, "score": score}))
        .collect();
    json!({
        "success": l.pose.is_some(),
        "failure": l.failure,
        "t_world_cam": matrix,
        "qw_qx_qy_qz_tx_ty_tz": l.pose.map(|p| pose_to_wxyz_t(&p)),
        "inliers": l.inliers,
        "matches": l.matches,
        "keypoints": l.keypoints,
        "candidates": l.candidates,
        "retrieved": retrieved,
        "keyframe_correction_wxyz_t": l.correction.map(|c| pose_to_wxyz_t(&c)),
        "stage_ms": l.stage_ms,
        "total_ms": l.total_ms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_lists_name_the_bad_part() {
        assert_eq!(
            parse_intrinsics("525, 525,319.5,239.5").unwrap(),
            [525.0, 525.0, 319.5, 239.5]
        );
        assert!(parse_intrinsics("1,2,3").unwrap_err().contains("four"));
        assert!(parse_intrinsics("1,x,3,4").unwrap_err().contains("fy"));
        assert!(parse_intrinsics("1,2,inf,4")
            .unwrap_err()
            .contains("not finite"));
    }
}
