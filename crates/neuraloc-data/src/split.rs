//! Which frames map and which are queries. Each reader knows its dataset's official split
//! (7-Scenes `TrainSplit.txt`, 12-Scenes `split.txt`, Replica's two sequences, the own-data
//! lists); single-sequence datasets without one use the block split. A split can also be given
//! by name or as a file.
//!
//! The block split (`blocks`, alias `redkitchen-dev`): blocks of 100 consecutive frames
//! alternate between mapping (even blocks, every 5th frame) and query (odd blocks, every frame);
//! `blocks-quick` (alias `redkitchen-dev-quick`) keeps the same mapping frames and every 10th
//! query frame. Because a handheld camera circles the scene, query blocks revisit places seen by
//! mapping blocks from other viewpoints.
//!
//! `all` makes every frame a mapping frame.
//!
//! A split file has one frame per line, `mapping NAME` or `query NAME`; `#` starts a comment.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};
use crate::frame::Role;
use crate::io::read_text;

/// Frames per block in the block split.
pub const BLOCK: usize = 100;

/// A split request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Split {
    /// The dataset's own split (the block split where it has none).
    Official,
    /// The block split; `quick` keeps every 10th query frame.
    Blocks { quick: bool },
    /// Every frame, as a mapping frame (for tools and tests that need any frame).
    All,
    /// Roles listed in a file.
    File(PathBuf),
}

/// The split names accepted besides a file path.
pub const SPLIT_NAMES: [&str; 6] = [
    "official",
    "all",
    "blocks",
    "blocks-quick",
    "redkitchen-dev",
    "redkitchen-dev-quick",
];

impl Split {
    /// Parses a split name or the path of a split file.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "official" | "default" => Ok(Split::Official),
            "all" => Ok(Split::All),
            "blocks" | "redkitchen-dev" => Ok(Split::Blocks { quick: false }),
            "blocks-quick" | "redkitchen-dev-quick" => Ok(Split::Blocks { quick: true }),
            other if Path::new(other).is_file() => Ok(Split::File(PathBuf::from(other))),
            other => Err(DataError::UnknownSplit {
                name: other.to_string(),
                available: format!("{}, or the path of a split file", SPLIT_NAMES.join(", ")),
            }),
        }
    }
}

/// The block-split role of the frame with capture index `index` (`None`: not used).
pub fn block_role(index: usize, quick: bool) -> Option<Role> {
    if (index / BLOCK).is_multiple_of(2) {
        index.is_multiple_of(5).then_some(Role::Mapping)
    } else if !quick || index.is_multiple_of(10) {
        Some(Role::Query)
    } else {
        None
    }
}

/// Reads a split file into a name -> role map.
pub fn read_split_file(path: &Path) -> Result<HashMap<String, Role>> {
    let text = read_text(path)?;
    let mut roles = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(role), Some(name), None) = (parts.next(), parts.next(), parts.next()) else {
            return Err(DataError::parse(
                path,
                i + 1,
                format!("expected `mapping NAME` or `query NAME`, found {line:?}"),
            ));
        };
        let role = match role {
            "mapping" => Role::Mapping,
            "query" => Role::Query,
            other => {
                return Err(DataError::parse(
                    path,
                    i + 1,
                    format!("unknown role {other:?} (mapping or query)"),
                ))
            }
        };
        if roles.insert(name.to_string(), role).is_some() {
            return Err(DataError::parse(
                path,
                i + 1,
                format!("frame {name:?} listed twice"),
            ));
        }
    }
    if roles.is_empty() {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
            detail: "the split file lists no frame".into(),
        });
    }
    Ok(roles)
}

/// Reads a list of frame names, one per line (`#` comments, blank lines ignored).
pub fn read_name_list(path: &Path) -> Result<Vec<String>> {
    let text = read_text(path)?;
    Ok(text
        .lines()
        .map(|l| l.split('#').next().unwrap_or("").trim())
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_split_counts_match_the_redkitchen_readme() {
        let full = (0..1000)
            .filter_map(|i| block_role(i, false))
            .collect::<Vec<_>>();
        assert_eq!(full.iter().filter(|r| **r == Role::Mapping).count(), 100);
        assert_eq!(full.iter().filter(|r| **r == Role::Query).count(), 500);
        let quick = (0..1000)
            .filter_map(|i| block_role(i, true))
            .collect::<Vec<_>>();
        assert_eq!(quick.iter().filter(|r| **r == Role::Mapping).count(), 100);
        assert_eq!(quick.iter().filter(|r| **r == Role::Query).count(), 50);
        assert_eq!(block_role(100, false), Some(Role::Query));
        assert_eq!(block_role(205, false), Some(Role::Mapping));
        assert_eq!(block_role(206, false), None);
    }

    #[test]
    fn unknown_split_names_list_the_known_ones() {
        let err = Split::parse("no-such-split").unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("no-such-split") && msg.contains("redkitchen-dev"),
            "{msg}"
        );
    }
}
