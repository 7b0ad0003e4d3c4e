//! Opening a map file for localization: reads the header, then opens the neural map (its
//! submaps read from the file when queries reach them, rendered through `FieldRenderer`) or
//! loads the explicit baseline, behind
//! [`LocalizationMap`]; also the facts a report needs (file size, mapping time from the
//! sidecar `<map>.json`).

use super::candidates::CandidateSettings;
use super::maps::{ExplicitLocalizationMap, NeuralLocalizationMap};
use super::pipeline::LocalizationMap;
use crate::map::ExplicitMap;
use crate::map::{read_header, MapFileError, MapHeader, MapKind, NeuralMapFile};
use std::path::{Path, PathBuf};

/// A map ready for queries, with what the reports say about it.
pub struct OpenedMap {
    pub path: PathBuf,
    pub header: MapHeader,
    pub map: Box<dyn LocalizationMap>,
    pub bytes: u64,
    /// From the sidecar, when it has a total.
    pub mapping_seconds: Option<f64>,
}

/// Opens a neural or explicit map (the header says which).
pub fn open_map(path: &Path, settings: CandidateSettings) -> Result<OpenedMap, MapFileError> {
    let header = read_header(path)?;
    let bytes = std::fs::metadata(path)
        .map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .len();
    let map: Box<dyn LocalizationMap> = match header.kind {
        MapKind::Explicit => Box::new(
            ExplicitLocalizationMap::new(ExplicitMap::load(path)?)
                .with_cache_budget(settings.cache_bytes),
        ),
        MapKind::Neural => {
            let file = NeuralMapFile::open(path)?;
            let (vlad, lens) = (file.header().vlad.clone(), file.header().colour_distortion);
            let budget = settings.submap_cache_bytes;
            let map = NeuralLocalizationMap::from_file(file, settings, budget)?;
            Box::new(map.with_vlad(vlad).with_colour_distortion(lens))
        }
    };
    Ok(OpenedMap {
        path: path.to_path_buf(),
        header,
        map,
        bytes,
        mapping_seconds: sidecar_seconds(path),
    })
}

/// The mapping time from `<map>.json` (mapping writes `timings_s.total_s`); also accepted: a
/// top-level `mapping_seconds` or `total_seconds`, or a
/// `total_s`/`total` inside a `timings` object, or the sum of that object's numbers.
pub fn sidecar_seconds(map_path: &Path) -> Option<f64> {
    let mut p = map_path.as_os_str().to_owned();
    p.push(".json");
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(PathBuf::from(p)).ok()?).ok()?;
    for key in ["mapping_seconds", "total_seconds", "seconds"] {
        if let Some(s) = v.get(key).and_then(|s| s.as_f64()) {
            return Some(s);
        }
    }
    for obj in ["timings_s", "timings", "phases"] {
        if let Some(t) = v.get(obj).and_then(|t| t.as_object()) {
            for key in ["total_s", "total", "total_seconds"] {
                if let Some(s) = t.get(key).and_then(|s| s.as_f64()) {
                    return Some(s);
                }
            }
            let sum: f64 = t.values().filter_map(|x| x.as_f64()).sum();
            if sum > 0.0 {
                return Some(sum);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sidecar_seconds_reads_the_usual_shapes() {
        let dir = tempfile::tempdir().unwrap();
        let map = dir.path().join("a.nlmap");
        assert_eq!(sidecar_seconds(&map), None);
        std::fs::write(
            dir.path().join("a.nlmap.json"),
            br#"{"total_seconds": 12.5}"#,
        )
        .unwrap();
        assert_eq!(sidecar_seconds(&map), Some(12.5));
        std::fs::write(
            dir.path().join("a.nlmap.json"),
            br#"{"timings": {"features": 2.0, "training": 3.0}}"#,
        )
        .unwrap();
        assert_eq!(sidecar_seconds(&map), Some(5.0));
        std::fs::write(dir.path().join("a.nlmap.json"), b"not json").unwrap();
        assert_eq!(sidecar_seconds(&map), None);
    }

    #[test]
    fn a_missing_or_foreign_map_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("none.nlmap");
        let e = open_map(&missing, CandidateSettings::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("none.nlmap"), "{e}");
        let foreign = dir.path().join("foreign.nlmap");
        std::fs::write(&foreign, b"PK\x03\x04 this is a zip file, not a map").unwrap();
        let e = open_map(&foreign, CandidateSettings::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("foreign.nlmap"), "{e}");
    }
}
