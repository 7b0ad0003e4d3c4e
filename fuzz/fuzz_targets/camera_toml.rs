#![no_main]
//! camera.toml of the project's own dataset layout, read alone and through the folder.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    neuraloc_fuzz::with_file("camera.toml", &["rgb", "depth"], &[], data, |dir, f| {
        let _ = neuraloc::data::formats::CameraConfig::read(f);
        let _ = neuraloc::data::open(dir, Some(neuraloc::data::Format::Own), None);
    });
});
