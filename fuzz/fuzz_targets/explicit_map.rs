#![no_main]
//! The explicit baseline map reader.
use libfuzzer_sys::fuzz_target;
use neuraloc::map::ExplicitMap;

fuzz_target!(|data: &[u8]| {
    neuraloc_fuzz::with_file("m.nlmap", &[], &[], data, |_, f| {
        let _ = ExplicitMap::load(f);
    });
});
