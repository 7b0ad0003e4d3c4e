//! The command-line tool's subcommands, one module each.

pub mod bench;
pub mod bench_field;
