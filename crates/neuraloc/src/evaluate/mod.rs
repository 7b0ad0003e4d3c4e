//! Evaluation of a localizer on a split: the per-query records and the summary that
//! `results.json` holds ([`results`]), and the human-facing report around it (markdown table,
//! PNG plots, index.html: [`report`]), and the optional dump of every query's matches
//! ([`mod@matches`]); scoring estimates in the field's exchange format against any ground
//! truth ([`score`]); the estimates scored under another ground truth of the same frames
//! ([`truth`]).

pub mod ablation;
pub mod colmap;
pub mod match_view;
pub mod matches;
pub mod plot;
pub mod record;
pub mod report;
pub mod results;
pub mod retrieval;
pub mod run;
pub mod score;
pub mod truth;

pub use report::{write_report, write_report_with, ReportError};
pub use results::{QueryRecord, Results, ResultsError};
pub use run::{evaluate_variants, run_queries, EvalError, RunEvent};
