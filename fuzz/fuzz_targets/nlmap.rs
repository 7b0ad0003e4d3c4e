#![no_main]
//! The .nlmap readers: header, neural map, and `open_map` (which dispatches on the header).
use libfuzzer_sys::fuzz_target;
use neuraloc::localize::{candidates::CandidateSettings, open_map};
use neuraloc::map::{read_header, NeuralMap};

fuzz_target!(|data: &[u8]| {
    neuraloc_fuzz::with_file("m.nlmap", &[], &[], data, |_, f| {
        let _ = read_header(f);
        let _ = NeuralMap::load(f);
        let _ = open_map(f, CandidateSettings::default());
    });
});
