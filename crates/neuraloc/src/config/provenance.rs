//! What produced a result: the command line, the crate version, the git commit, the model files
//! (names and sizes) and the seeds. Runs write it as the `[provenance]` table of their
//! effective config.
//!
//! The commit: `NEURALOC_GIT_COMMIT` when it was set at build time (release and CI builds);
//! otherwise the HEAD of the source checkout when the run starts, with whether it had
//! uncommitted changes, and `git_commit_source` says which. A build script could stamp every
//! build, but it would rebuild the crate on every commit, which on a shared 2-core machine
//! costs each engineer minutes per commit; the checkout's HEAD is what a rerun needs anyway.

use std::path::Path;
use std::process::Command;

use serde::{Deserialize, Serialize};

/// The commit given at build time, if any.
pub const GIT_COMMIT: Option<&str> = option_env!("NEURALOC_GIT_COMMIT");

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(env!("CARGO_MANIFEST_DIR"))
        .args(args)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// (commit, where it came from).
fn git_commit() -> (String, String) {
    if let Some(c) = GIT_COMMIT {
        return (c.to_string(), "build".into());
    }
    match git(&["rev-parse", "HEAD"]).filter(|c| !c.is_empty()) {
        Some(c) => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            let source = if dirty {
                "checkout at run time, with uncommitted changes"
            } else {
                "checkout at run time"
            };
            (c, source.into())
        }
        None => ("unknown".into(), "unknown".into()),
    }
}

/// One weight file of the models folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    pub name: String,
    pub bytes: u64,
}

/// The provenance table of a run's config.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Provenance {
    /// The command line of the run.
    pub command: String,
    pub neuraloc_version: String,
    /// `"unknown"` when neither the build nor a source checkout tells it.
    pub git_commit: String,
    /// "build", "checkout at run time" (possibly "with uncommitted changes"), or "unknown".
    pub git_commit_source: String,
    /// Seconds since 1970 when the run started.
    pub started_unix_s: u64,
    pub models_dir: String,
    /// The weight files the networks were loaded from.
    pub models: Vec<ModelFile>,
    pub mapping_seed: u64,
    pub localize_seed: u64,
}

/// Weight file extensions that the networks load.
const WEIGHT_EXTENSIONS: [&str; 4] = ["pt", "pth", "safetensors", "json"];

impl Provenance {
    /// The provenance of the current process, with the weight files found in `models_dir`.
    pub fn of_this_run(models_dir: Option<&Path>, mapping_seed: u64, localize_seed: u64) -> Self {
        let mut models = Vec::new();
        if let Some(entries) = models_dir.and_then(|d| std::fs::read_dir(d).ok()) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                let ext = Path::new(&name)
                    .extension()
                    .map(|x| x.to_string_lossy().into_owned())
                    .unwrap_or_default();
                // Parity fixtures sit beside the weights; they are not loaded by a run.
                if !WEIGHT_EXTENSIONS.contains(&ext.as_str()) || name.contains(".reference.") {
                    continue;
                }
                if let Ok(m) = e.metadata() {
                    if m.is_file() {
                        models.push(ModelFile {
                            name,
                            bytes: m.len(),
                        });
                    }
                }
            }
        }
        models.sort_by(|a, b| a.name.cmp(&b.name));
        let (git_commit, git_commit_source) = git_commit();
        Self {
            command: std::env::args().collect::<Vec<_>>().join(" "),
            neuraloc_version: env!("CARGO_PKG_VERSION").to_string(),
            git_commit,
            git_commit_source,
            started_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            models_dir: models_dir
                .map(|d| d.display().to_string())
                .unwrap_or_default(),
            models,
            mapping_seed,
            localize_seed,
        }
    }
}
