//! The command-line tool's subcommands, one module each.

pub mod bench;
pub mod bench_data;
pub mod bench_features;
pub mod bench_field;
pub mod bench_geometry;
pub mod bench_localize;
pub mod check_field;
pub mod config;
pub mod consistency;
pub mod dataset;
pub mod demo;
pub mod evaluate;
pub mod features;
pub mod localize;
pub mod map;
pub mod mesh;
pub mod report_output;
pub mod serve;
