#![no_main]
//! TUM RGB-D lists: the input is rgb.txt, then groundtruth.txt, beside valid other lists.
use libfuzzer_sys::fuzz_target;
use neuraloc::data::{open, Format};

const RGB: &[u8] = b"1.000 rgb/1.000.png\n1.033 rgb/1.033.png\n";
const DEPTH: &[u8] = b"1.000 depth/1.000.png\n1.033 depth/1.033.png\n";
const GT: &[u8] = b"1.000 0 0 0 0 0 0 1\n1.033 0.01 0 0 0 0 0 1\n";

fuzz_target!(|data: &[u8]| {
    neuraloc_fuzz::with_file(
        "rgb.txt",
        &["rgb", "depth"],
        &[("depth.txt", DEPTH), ("groundtruth.txt", GT)],
        data,
        |dir, _| {
            let _ = open(dir, Some(Format::Tum), None);
        },
    );
    neuraloc_fuzz::with_file(
        "groundtruth.txt",
        &["rgb", "depth"],
        &[("depth.txt", DEPTH), ("rgb.txt", RGB)],
        data,
        |dir, _| {
            let _ = open(dir, Some(Format::Tum), None);
        },
    );
});
