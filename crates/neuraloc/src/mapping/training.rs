//! The `[train]` section: overrides of the trainer's batch settings and the loss weights.
//! `"auto"` keeps what the trainer derives for the data
//! ([`TrainConfig::for_data`](neuraloc_field::trainer::TrainConfig::for_data)); the sampling
//! range and the truncation always come from the data.

use neuraloc_field::losses::LossWeights;
use neuraloc_field::trainer::TrainConfig;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::config_value::{first_failure, Auto, InvalidValue};

/// Batch settings of training; "auto": what the trainer derives for the data. The sampling
/// range and truncation always come from the data.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingConfig {
    /// Pixel rays per iteration (colour, depth, SDF, free-space losses).
    pub rays_per_batch: Auto<usize>,
    /// Keypoints of one frame per iteration (descriptor, context and KL losses).
    pub keypoints_per_batch: Auto<usize>,
    /// Pixel rays per iteration that also train the context head.
    pub context_rays_per_batch: Auto<usize>,
    /// Stratified samples per ray over the sampling range.
    pub stratified_samples: Auto<usize>,
    /// Samples per ray near the measured surface.
    pub surface_samples: Auto<usize>,
    /// Samples of the semantic branch per ray, around the surface.
    pub semantic_samples: Auto<usize>,
    /// Temperature of the 2D-3D similarity distributions of the KL loss.
    pub kl_temperature: Auto<f32>,
    /// Weights of the loss terms (the paper's values).
    pub loss: LossWeights,
}

impl TrainingConfig {
    /// Applies the overrides to the trainer's configuration for the data.
    pub fn apply(&self, t: &mut TrainConfig) {
        self.rays_per_batch.set(&mut t.rays_per_batch);
        self.keypoints_per_batch.set(&mut t.keypoints_per_batch);
        self.context_rays_per_batch
            .set(&mut t.context_rays_per_batch);
        self.stratified_samples.set(&mut t.sampling.n_stratified);
        self.surface_samples.set(&mut t.sampling.n_surface);
        self.semantic_samples.set(&mut t.semantic_samples);
        self.kl_temperature.set(&mut t.kl_temperature);
        t.loss = self.loss;
    }

    /// Checks every value; the error names the key within `[train]`.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        let l = &self.loss;
        first_failure(&[
            (
                [
                    self.rays_per_batch,
                    self.keypoints_per_batch,
                    self.context_rays_per_batch,
                    self.semantic_samples,
                ]
                .iter()
                .all(|a| *a != Auto::Value(0)),
                "rays_per_batch",
                "batch sizes and sample counts must be at least 1",
            ),
            (
                match self.kl_temperature {
                    Auto::Value(t) => t.is_finite() && t > 0.0,
                    Auto::Auto => true,
                },
                "kl_temperature",
                "must be positive",
            ),
            (
                [l.colour, l.depth, l.sdf, l.free_space, l.distill, l.kl]
                    .iter()
                    .all(|w| w.is_finite() && *w >= 0.0),
                "loss",
                "weights must be finite and >= 0",
            ),
        ])
    }
}
