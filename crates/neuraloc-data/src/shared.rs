//! Finding the read-only `shared/` folder (datasets, model weights) that sits beside the
//! repository, for tools and tests. The folder is never copied into the repository.
//!
//! Lookup order: the `NEURALOC_SHARED` environment variable, then a `shared/` folder beside any
//! ancestor of the current directory or of this crate's source directory. Model weights: the
//! `NEURALOC_MODELS` environment variable, then `<shared>/models`.

use std::path::{Path, PathBuf};

/// The shared folder, if it can be found.
pub fn shared_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("NEURALOC_SHARED") {
        let dir = PathBuf::from(dir);
        return dir.is_dir().then_some(dir);
    }
    let mut starts: Vec<PathBuf> = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        starts.push(cwd);
    }
    starts.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    starts
        .iter()
        .find_map(|start| find_beside_ancestor(start, "shared"))
}

/// The model-weights folder, if it can be found.
pub fn models_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("NEURALOC_MODELS") {
        let dir = PathBuf::from(dir);
        return dir.is_dir().then_some(dir);
    }
    shared_dir()
        .map(|s| s.join("models"))
        .filter(|d| d.is_dir())
}

/// The pseudo ground-truth folder (`sfm/`, `dslam/` inside), if it can be found: the
/// `NEURALOC_PGT` environment variable, then `<shared>/data/pgt`.
pub fn pgt_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("NEURALOC_PGT") {
        let dir = PathBuf::from(dir);
        return dir.is_dir().then_some(dir);
    }
    shared_dir()
        .map(|s| s.join("data").join("pgt"))
        .filter(|d| d.is_dir())
}

fn find_beside_ancestor(start: &Path, name: &str) -> Option<PathBuf> {
    start.ancestors().find_map(|a| {
        let candidate = a.join(name);
        // `shared/README.md` tells the real folder from any other directory called `shared`.
        (candidate.join("README.md").is_file() && candidate.is_dir()).then_some(candidate)
    })
}

/// For tests that need a file under the shared folder: the path when it exists. When it does
/// not, the test is skipped (with a message) on a developer's machine, and fails under CI
/// (`CI=true`), where the shared folder is always laid out.
pub fn require_shared(relative: &str) -> Option<PathBuf> {
    let found = shared_dir()
        .map(|s| s.join(relative))
        .filter(|p| p.exists());
    match found {
        Some(path) => Some(path),
        None if std::env::var("CI").is_ok_and(|v| v == "true") => {
            panic!("CI=true but shared/{relative} was not found (set NEURALOC_SHARED)")
        }
        None => {
            eprintln!(
                "skipped: shared/{relative} not found (set NEURALOC_SHARED to run this test)"
            );
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    /// Under CI, or where a `shared/` folder stands beside this checkout, the lookup must find
    /// the shared folder, and it must hold the datasets and the model weights. Only on a machine
    /// without one (and not under CI) is the test skipped.
    #[test]
    fn finds_the_shared_folder_here() {
        let checkout = Path::new(env!("CARGO_MANIFEST_DIR"))
            .ancestors()
            .nth(2)
            .expect("the crate sits at crates/NAME of the checkout");
        let beside = checkout.parent().map(|p| p.join("shared"));
        let ci = std::env::var("CI").is_ok_and(|v| v == "true");
        let expected = ci || beside.as_ref().is_some_and(|d| d.is_dir());
        let Some(dir) = super::shared_dir() else {
            assert!(
                !expected,
                "the shared folder was not found (CI={ci}, beside the checkout: {beside:?}; \
                 set NEURALOC_SHARED)"
            );
            eprintln!("skipped: shared/ not found (set NEURALOC_SHARED to run this test)");
            return;
        };
        for entry in ["README.md", "models", "data"] {
            assert!(dir.join(entry).exists(), "{} has no {entry}", dir.display());
        }
        if std::env::var_os("NEURALOC_SHARED").is_none() {
            if let Some(beside) = beside.filter(|d| d.is_dir()) {
                assert_eq!(
                    dir.canonicalize().unwrap(),
                    beside.canonicalize().unwrap(),
                    "found a shared folder other than the one beside the checkout"
                );
            }
        }
    }
}
