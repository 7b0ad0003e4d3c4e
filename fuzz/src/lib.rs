//! Shared by the fuzz targets: the readers take paths, not bytes (no parse-from-bytes entry
//! points exist), so each input is written to a file in a fresh temporary folder first.

use std::path::{Path, PathBuf};

/// Writes `data` to `dir/name` (creating `dirs` inside `dir` first) and calls `read` on the
/// folder; the folder is removed afterwards. Errors are expected; only panics and crashes are
/// findings.
pub fn with_file(
    name: &str,
    dirs: &[&str],
    others: &[(&str, &[u8])],
    data: &[u8],
    read: impl FnOnce(&Path, &Path),
) {
    let Ok(tmp) = tempfile::tempdir() else { return };
    for d in dirs {
        let _ = std::fs::create_dir_all(tmp.path().join(d));
    }
    for (n, bytes) in others {
        let _ = std::fs::write(tmp.path().join(n), bytes);
    }
    let file: PathBuf = tmp.path().join(name);
    if let Some(parent) = file.parent() {
        let _ = std::fs::create_dir_all(parent);
    }
    if std::fs::write(&file, data).is_err() {
        return;
    }
    read(tmp.path(), &file);
}
