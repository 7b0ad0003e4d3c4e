//! Whether a leftover training checkpoint belongs to this run. Beside `<map>.ckpt` a run writes
//! `<map>.ckpt.fit.json` before training starts: a hash of the mapping frames (names and
//! poses), the number of training rays, and the mapping settings that shape training. A later
//! run resumes only when all of them agree (the trainer checks the field and training
//! configuration on top); otherwise it is an error that says what differs.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{MappingError, MappingJob};
use crate::map::{Keyframe, MapFileError};

/// The fingerprint of a run's training inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingFingerprint {
    pub frames: usize,
    pub frames_sha256: String,
    pub pixel_rays: usize,
    /// The mapping run's settings, less those that do not change what is trained (folders,
    /// checkpoint interval, the resume switch).
    pub settings: serde_json::Map<String, serde_json::Value>,
}

/// `<map>.ckpt.fit.json`.
pub fn fingerprint_path(map: &Path) -> PathBuf {
    fingerprint_path_of_checkpoint(&super::checkpoint_path(map))
}

/// The fingerprint beside a checkpoint: `<checkpoint>.fit.json`.
pub fn fingerprint_path_of_checkpoint(checkpoint: &Path) -> PathBuf {
    let mut s = checkpoint.as_os_str().to_os_string();
    s.push(".fit.json");
    PathBuf::from(s)
}

/// A mapping run's settings (as JSON) less those that do not change what is trained: folders,
/// the checkpoint interval, the resume switch.
pub fn training_settings(job: serde_json::Value) -> serde_json::Map<String, serde_json::Value> {
    let mut settings = match job {
        serde_json::Value::Object(m) => m,
        _ => serde_json::Map::new(),
    };
    for k in ["models_dir", "cache_dir", "resume"] {
        settings.remove(k);
    }
    let section = |settings: &mut serde_json::Map<_, _>, name: &str, keys: &[&str]| {
        if let Some(serde_json::Value::Object(s)) = settings.get_mut(name) {
            keys.iter().for_each(|k| {
                s.remove(*k);
            });
        }
    };
    section(&mut settings, "features", &["models_dir", "cache_dir"]);
    section(&mut settings, "mapping", &["checkpoint_every"]);
    settings
}

impl TrainingFingerprint {
    pub fn new(keyframes: &[Keyframe], pixel_rays: usize, job: &MappingJob) -> Self {
        let mut h = Sha256::new();
        for k in keyframes {
            h.update(k.name.as_bytes());
            h.update([0]);
            for v in k.pose.to_homogeneous().iter() {
                h.update(v.to_le_bytes());
            }
        }
        let settings = training_settings(serde_json::to_value(job).unwrap_or_default());
        Self {
            frames: keyframes.len(),
            frames_sha256: h.finalize().iter().map(|b| format!("{b:02x}")).collect(),
            pixel_rays,
            settings,
        }
    }

    /// Writes the fingerprint atomically.
    pub fn write(&self, path: &Path) -> Result<(), MapFileError> {
        let text = serde_json::to_vec_pretty(self).map_err(|e| MapFileError::Invalid {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })?;
        neuraloc_util::fs::write_atomically(path, &text).map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Checks that the fingerprint at `path` (written by the run that left `checkpoint`) is
    /// this one.
    pub fn check(&self, path: &Path, checkpoint: &Path) -> Result<(), MappingError> {
        let mismatch = |detail: String| MappingError::CheckpointMismatch {
            checkpoint: checkpoint.to_path_buf(),
            detail,
        };
        let bytes = std::fs::read(path).map_err(|e| {
            mismatch(format!(
                "its fingerprint {} cannot be read ({e})",
                path.display()
            ))
        })?;
        let old: TrainingFingerprint = serde_json::from_slice(&bytes).map_err(|e| {
            mismatch(format!(
                "its fingerprint {} is corrupt ({e})",
                path.display()
            ))
        })?;
        if old.frames != self.frames || old.frames_sha256 != self.frames_sha256 {
            return Err(mismatch(format!(
                "it was trained on other mapping frames ({} then, {} now)",
                old.frames, self.frames
            )));
        }
        if old.pixel_rays != self.pixel_rays {
            return Err(mismatch(format!(
                "it was trained on {} rays, this run has {}",
                old.pixel_rays, self.pixel_rays
            )));
        }
        let mut keys: Vec<&String> = old.settings.keys().chain(self.settings.keys()).collect();
        keys.sort();
        keys.dedup();
        let differ: Vec<String> = keys
            .into_iter()
            .filter(|k| old.settings.get(*k) != self.settings.get(*k))
            .map(|k| {
                let show = |v: Option<&serde_json::Value>| {
                    v.map_or_else(|| "-".to_string(), |v| v.to_string())
                };
                format!(
                    "{k} ({} then, {} now)",
                    show(old.settings.get(k)),
                    show(self.settings.get(k))
                )
            })
            .collect();
        if !differ.is_empty() {
            return Err(mismatch(format!(
                "other mapping settings: {}",
                differ.join(", ")
            )));
        }
        Ok(())
    }
}
