#![no_main]
//! 12-Scenes info.txt (camera calibration) and split.txt.
use libfuzzer_sys::fuzz_target;
use neuraloc::data::{open, Format};

const INFO: &[u8] = b"m_colorWidth = 640\nm_colorHeight = 480\nm_depthWidth = 640\nm_depthHeight = 480\nm_depthShift = 1000\nm_calibrationColorIntrinsic = 572 0 320 0 0 572 240 0 0 0 1 0 0 0 0 1\nm_calibrationDepthIntrinsic = 572 0 320 0 0 572 240 0 0 0 1 0 0 0 0 1\n";

fuzz_target!(|data: &[u8]| {
    neuraloc_fuzz::with_file(
        "info.txt",
        &["data"],
        &[("split.txt", b"sequence0 [frames=0:2]\n")],
        data,
        |dir, _| {
            let _ = open(dir, Some(Format::TwelveScenes), None);
        },
    );
    neuraloc_fuzz::with_file(
        "split.txt",
        &["data"],
        &[("info.txt", INFO)],
        data,
        |dir, _| {
            let _ = open(dir, Some(Format::TwelveScenes), None);
        },
    );
});
