#![no_main]
//! Split files (`role name` lines) and name lists.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    neuraloc_fuzz::with_file("split.txt", &[], &[], data, |_, f| {
        let _ = neuraloc::data::split::read_split_file(f);
        let _ = neuraloc::data::split::read_name_list(f);
    });
});
