//! Atomic file writes: the bytes go to a temporary file in the destination's folder, are synced,
//! and the temporary file is renamed over the destination. A reader (or a rerun after a crash)
//! sees the old file or the complete new one, never a partial one.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Distinguishes the temporary files of concurrent writes within one process.
static WRITE_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh temporary file name beside `path` for one [`write_atomically`] call: hidden, and
/// named after the process and the call so that two writers of one path (two processes, or two
/// threads storing the same cache entry) never share it.
fn partial_path(path: &Path) -> std::io::Result<PathBuf> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path.file_name().ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "the path has no file name",
        )
    })?;
    Ok(dir.join(format!(
        ".{}.{}-{}.partial",
        name.to_string_lossy(),
        std::process::id(),
        WRITE_COUNTER.fetch_add(1, Ordering::Relaxed)
    )))
}

/// Writes `bytes` to `path` atomically (see the module doc). On an error the temporary file is
/// removed and `path` is untouched.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut w = AtomicWriter::create(path)?;
    w.write_all(bytes)?;
    w.commit()
}

/// A file written piece by piece and published whole: the bytes go to a temporary file beside
/// `path`; [`AtomicWriter::commit`] syncs it and renames it over `path`. Dropped without a
/// commit (an error, a panic), it removes its temporary file and leaves `path` untouched. For
/// outputs too large to assemble in memory first (a building's map).
pub struct AtomicWriter {
    target: PathBuf,
    tmp: PathBuf,
    file: Option<std::io::BufWriter<std::fs::File>>,
}

impl AtomicWriter {
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let tmp = partial_path(path)?;
        let file = std::fs::File::create(&tmp)?;
        Ok(Self {
            target: path.to_path_buf(),
            tmp,
            file: Some(std::io::BufWriter::with_capacity(1 << 20, file)),
        })
    }

    /// Syncs the bytes written and renames the temporary file over the target.
    pub fn commit(mut self) -> std::io::Result<()> {
        let file = self.file.take().expect("an AtomicWriter commits once");
        let result = (|| {
            let f = file.into_inner().map_err(|e| e.into_error())?;
            f.sync_all()?;
            std::fs::rename(&self.tmp, &self.target)
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        result
    }
}

impl Write for AtomicWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.as_mut().expect("not committed").write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.as_mut().expect("not committed").flush()
    }
}

/// Seeking flushes what is buffered first: a writer may go back to patch a length it learns
/// at the end.
impl std::io::Seek for AtomicWriter {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.file.as_mut().expect("not committed").seek(pos)
    }
}

impl Drop for AtomicWriter {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_file_whole_and_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        write_atomically(&path, b"first").unwrap();
        write_atomically(&path, b"second, longer").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second, longer");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("out.bin")]);
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        write_atomically(&path, b"old").unwrap();
        // A folder where the file should go: the rename fails, nothing else changes.
        let blocked = dir.path().join("sub");
        std::fs::create_dir(&blocked).unwrap();
        std::fs::write(blocked.join("x"), b"x").unwrap();
        assert!(write_atomically(&blocked, b"new").is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let mut names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        names.sort();
        assert_eq!(names, vec!["out.bin", "sub"]);
        assert!(write_atomically(Path::new("/"), b"x").is_err());
    }

    #[test]
    fn a_writer_dropped_without_commit_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.bin");
        write_atomically(&path, b"old").unwrap();
        {
            let mut w = AtomicWriter::create(&path).unwrap();
            w.write_all(b"half of the new").unwrap();
        }
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        let mut w = AtomicWriter::create(&path).unwrap();
        w.write_all(b"new, ").unwrap();
        w.write_all(b"in two pieces").unwrap();
        w.commit().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new, in two pieces");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn concurrent_writers_of_one_path_do_not_share_a_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("entry.bin");
        let payloads: Vec<Vec<u8>> = (0..8u8).map(|i| vec![i; 64 * 1024]).collect();
        std::thread::scope(|s| {
            for p in &payloads {
                let path = &path;
                s.spawn(move || write_atomically(path, p).unwrap());
            }
        });
        // Whichever write landed last, the file is one writer's bytes, whole.
        let got = std::fs::read(&path).unwrap();
        assert!(payloads.contains(&got));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
