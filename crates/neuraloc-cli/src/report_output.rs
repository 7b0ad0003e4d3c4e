//! What the per-query check commands (`dataset consistency`, `check-field`) share: a progress
//! bar over the query frames, and the report written as JSON to a file (atomically) and printed
//! either whole or as a summary.

use std::path::Path;

use indicatif::{ProgressBar, ProgressStyle};
use neuraloc_util::fs::write_atomically;
use serde::Serialize;

/// A bar over `len` query frames, labelled with what is done to them (e.g. "aligning").
pub fn query_progress(len: usize, doing: &str) -> ProgressBar {
    ProgressBar::new(len as u64).with_style(
        ProgressStyle::with_template(&format!(
            "{doing} queries {{bar:30}} {{pos}}/{{len}} {{eta}}"
        ))
        .expect("a valid template"),
    )
}

/// Writes `report` to `out` when given, then prints it whole (`json`) or through `summary`.
pub fn emit_report<R: Serialize>(
    report: &R,
    out: Option<&Path>,
    json: bool,
    summary: impl Fn(&R),
) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(report)?;
    if let Some(out) = out {
        write_atomically(out, text.as_bytes())?;
    }
    if json {
        println!("{text}");
    } else {
        summary(report);
    }
    Ok(())
}
