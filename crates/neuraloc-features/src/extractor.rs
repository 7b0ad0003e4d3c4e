//! Choosing a local feature network by kind (`LocalModel`, the name the config and the map
//! record) and loading it from the models folder as a boxed `LocalFeatureExtractor`. This
//! module names the concrete models; they depend only on [`crate::local`], whose types are
//! re-exported here for the callers that load an extractor and use its output.

use std::path::Path;

use crate::alike::Alike;
pub use crate::local::{
    mutual_nearest_neighbours, DenseDescriptors, LocalFeatureExtractor, LocalFeatures,
};
use crate::weights::WeightsError;
use crate::xfeat::XFeat;

/// Which local feature network to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LocalModel {
    Xfeat,
    AlikeN,
}

impl LocalModel {
    /// The weight file name in the models directory.
    pub fn weight_file(self) -> &'static str {
        match self {
            LocalModel::Xfeat => "xfeat.pt",
            LocalModel::AlikeN => "alike-n.pth",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "xfeat" => Some(LocalModel::Xfeat),
            "alike" | "alike-n" | "aliken" => Some(LocalModel::AlikeN),
            _ => None,
        }
    }
}

/// Loads `model` from `models_dir` keeping at most `top_k` keypoints (0: the model default).
pub fn load_extractor(
    model: LocalModel,
    models_dir: &Path,
    top_k: usize,
) -> Result<Box<dyn LocalFeatureExtractor>, WeightsError> {
    let path = models_dir.join(model.weight_file());
    Ok(match model {
        LocalModel::Xfeat => {
            let mut x = XFeat::load(&path)?;
            if top_k > 0 {
                x.top_k = top_k;
            }
            Box::new(x)
        }
        LocalModel::AlikeN => {
            let mut a = Alike::load(&path)?;
            if top_k > 0 {
                a.top_k = top_k;
            }
            Box::new(a)
        }
    })
}
