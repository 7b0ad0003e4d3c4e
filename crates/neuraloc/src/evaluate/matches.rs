//! `evaluate --dump-matches`: every 2D-3D match that PnP was given, per query, as JSON lines
//! (`matches/<variant>.jsonl`), with the query's intrinsics, ground truth and estimate, so that
//! where matches land can be studied offline: e.g. their reprojection at the ground-truth pose,
//! which separates matching errors from pose-estimation errors.
//!
//! Each line is one [`QueryMatches`]. The lines are written as the queries run, to a temporary
//! file that takes its final name only in [`MatchDump::finish`]: an interrupted run leaves no
//! partial dump under the final name.

use crate::data::FrameInfo;
use crate::geometry::pose::pose_to_wxyz_t;
use crate::localize::{Correspondence, Localization};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// One line of a dump.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryMatches {
    pub query: String,
    /// Colour intrinsics of the query: fx, fy, cx, cy.
    pub intrinsics: [f64; 4],
    /// Ground-truth camera-to-world pose, qw qx qy qz tx ty tz.
    pub truth: [f64; 7],
    /// The estimate in the same form; `None` when the query was not localized.
    pub estimate: Option<[f64; 7]>,
    /// Retrieved keyframes, best first.
    pub retrieved: Vec<usize>,
    pub matches: Vec<Correspondence>,
}

impl QueryMatches {
    pub fn new(info: &FrameInfo, l: &Localization) -> Self {
        let k = &info.k_colour;
        Self {
            query: info.name.clone(),
            intrinsics: [k.fx, k.fy, k.cx, k.cy],
            truth: pose_to_wxyz_t(&info.pose),
            estimate: l.pose.as_ref().map(pose_to_wxyz_t),
            retrieved: l.retrieved.iter().map(|r| r.0).collect(),
            matches: l.correspondences.clone(),
        }
    }
}

/// Dump files being written, one per variant.
pub struct MatchDump {
    files: Vec<(PathBuf, PathBuf, std::io::BufWriter<std::fs::File>)>,
}

fn io_error(path: &Path, e: std::io::Error) -> std::io::Error {
    std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

impl MatchDump {
    /// Starts `dir/<name>.jsonl` for each variant name (`/` in a name becomes `_`).
    pub fn create(dir: &Path, variant_names: &[String]) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
        let mut files = Vec::new();
        for name in variant_names {
            let stem = name.replace(['/', '\\'], "_");
            let path = dir.join(format!("{stem}.jsonl"));
            let tmp = dir.join(format!(".{stem}.jsonl.partial-{}", std::process::id()));
            let f = std::fs::File::create(&tmp).map_err(|e| io_error(&tmp, e))?;
            files.push((path, tmp, std::io::BufWriter::new(f)));
        }
        Ok(Self { files })
    }

    /// Appends one query's matches to the file of variant `variant`.
    pub fn record(
        &mut self,
        variant: usize,
        info: &FrameInfo,
        l: &Localization,
    ) -> std::io::Result<()> {
        let (_, tmp, w) = &mut self.files[variant];
        let line = serde_json::to_string(&QueryMatches::new(info, l))
            .map_err(|e| io_error(tmp, std::io::Error::other(e)))?;
        writeln!(w, "{line}").map_err(|e| io_error(tmp, e))
    }

    /// Flushes every file and gives it its final name; returns the final paths.
    pub fn finish(mut self) -> std::io::Result<Vec<PathBuf>> {
        let mut done = Vec::new();
        for (path, tmp, w) in std::mem::take(&mut self.files) {
            let f = w.into_inner().map_err(|e| io_error(&tmp, e.into_error()))?;
            f.sync_all().map_err(|e| io_error(&tmp, e))?;
            std::fs::rename(&tmp, &path).map_err(|e| io_error(&path, e))?;
            done.push(path);
        }
        Ok(done)
    }
}

impl Drop for MatchDump {
    /// A dump that was not finished (an error, an interrupt) removes its temporary files.
    fn drop(&mut self) {
        for (_, tmp, _) in &self.files {
            let _ = std::fs::remove_file(tmp);
        }
    }
}

/// Reads a dump back (one [`QueryMatches`] per line).
pub fn read_dump(path: &Path) -> std::io::Result<Vec<QueryMatches>> {
    let text = std::fs::read_to_string(path).map_err(|e| io_error(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| {
                io_error(
                    path,
                    std::io::Error::new(
                        std::io::ErrorKind::InvalidData,
                        format!("line {}: {e}", i + 1),
                    ),
                )
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{DepthEncoding, FrameSource, Role};
    use crate::geometry::{Intrinsics, Pose};

    fn info(name: &str) -> FrameInfo {
        let k = Intrinsics::new(500.0, 500.0, 320.0, 240.0, 640, 480).unwrap();
        FrameInfo {
            name: name.into(),
            role: Role::Query,
            sequence: String::new(),
            index: 0,
            source: FrameSource::Synthetic { index: 0 },
            pose: Pose::translation(0.5, 0.0, 1.0),
            k_colour: k,
            k_depth: k,
            t_colour_depth: Pose::identity(),
            depth_encoding: DepthEncoding::new(1000.0, vec![]),
        }
    }

    fn localization(n: usize) -> Localization {
        Localization {
            pose: Some(Pose::translation(0.5, 0.01, 1.0)),
            retrieved: vec![(3, 0.9)],
            correspondences: (0..n)
                .map(|i| Correspondence {
                    pixel: [i as f32, 2.0 * i as f32],
                    point_id: i as u32,
                    point: [0.1 * i as f64, 0.0, 2.0],
                    score: 1.5,
                    inlier: i % 2 == 0,
                })
                .collect(),
            ..Default::default()
        }
    }

    #[test]
    fn a_finished_dump_reads_back_and_an_unfinished_one_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let names = vec![
            "neural/full".to_string(),
            "neural/descriptors_nn".to_string(),
        ];
        let mut dump = MatchDump::create(dir.path(), &names).unwrap();
        dump.record(0, &info("q0"), &localization(3)).unwrap();
        dump.record(0, &info("q1"), &Localization::default())
            .unwrap();
        dump.record(1, &info("q0"), &localization(1)).unwrap();
        let paths = dump.finish().unwrap();
        assert_eq!(paths[0], dir.path().join("neural_full.jsonl"));
        let back = read_dump(&paths[0]).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[0].query, "q0");
        assert_eq!(back[0].matches, localization(3).correspondences);
        assert_eq!(back[0].retrieved, vec![3]);
        assert_eq!(back[0].intrinsics, [500.0, 500.0, 320.0, 240.0]);
        assert!(back[0].estimate.is_some() && back[1].estimate.is_none());
        assert_eq!(read_dump(&paths[1]).unwrap()[0].matches.len(), 1);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);

        // Dropped before `finish` (an error, an interrupt): no file, final or temporary.
        let other = dir.path().join("other");
        let mut dump = MatchDump::create(&other, &names[..1]).unwrap();
        dump.record(0, &info("q0"), &localization(2)).unwrap();
        drop(dump);
        assert_eq!(std::fs::read_dir(&other).unwrap().count(), 0);

        // A damaged line is an error naming the file and the line.
        let bad = dir.path().join("bad.jsonl");
        std::fs::write(&bad, "{\"query\": 1}\n").unwrap();
        let e = read_dump(&bad).unwrap_err().to_string();
        assert!(e.contains("bad.jsonl") && e.contains("line 1"), "{e}");
    }
}
