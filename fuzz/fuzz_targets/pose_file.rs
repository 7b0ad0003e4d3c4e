#![no_main]
//! 7-Scenes style pose files (a 4x4 camera-to-world matrix).
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    neuraloc_fuzz::with_file("frame-000000.pose.txt", &[], &[], data, |_, f| {
        let _ = neuraloc::data::io::read_pose_file(f);
    });
});
