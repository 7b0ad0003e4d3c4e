#![no_main]
//! The configuration file (`--config`): any bytes as TOML, parsed and validated as `neuraloc
//! map / localize / serve` do, then rendered back and parsed again (what `config print` writes
//! must read). Errors are expected; only panics and crashes are findings.
use libfuzzer_sys::fuzz_target;
use neuraloc::config::{render, Config};
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(config) = Config::parse(text, Path::new("fuzz.toml")) else {
        return;
    };
    if config.validate("fuzz.toml").is_err() {
        return;
    }
    let _ = config.serve.limits();
    let again = render(&config);
    Config::parse(&again, Path::new("rendered.toml")).expect("a rendered config reads back");
});
