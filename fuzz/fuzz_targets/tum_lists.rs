#![no_main]
//! TUM RGB-D lists: the input is rgb.txt, then groundtruth.txt, beside valid other lists, in a
//! folder named as the published sequences are (the reader tells the sensor, and so the
//! camera, from that name: in any other folder it stops before reading a list).
use libfuzzer_sys::fuzz_target;
use neuraloc::data::{open, Format};

const SEQUENCE: &str = "rgbd_dataset_freiburg1_xyz";
const RGB: &[u8] = b"1.000 rgb/1.000.png\n1.033 rgb/1.033.png\n";
const DEPTH: &[u8] = b"1.000 depth/1.000.png\n1.033 depth/1.033.png\n";
const GT: &[u8] = b"1.000 0 0 0 0 0 0 1\n1.033 0.01 0 0 0 0 0 1\n";

fn in_sequence(name: &str) -> String {
    format!("{SEQUENCE}/{name}")
}

fuzz_target!(|data: &[u8]| {
    let (rgb_dir, depth_dir) = (in_sequence("rgb"), in_sequence("depth"));
    let (depth_txt, gt_txt, rgb_txt) = (
        in_sequence("depth.txt"),
        in_sequence("groundtruth.txt"),
        in_sequence("rgb.txt"),
    );
    let read = |_: &std::path::Path, file: &std::path::Path| {
        if let Some(dir) = file.parent() {
            let _ = open(dir, Some(Format::Tum), None);
        }
    };
    neuraloc_fuzz::with_file(
        &rgb_txt,
        &[rgb_dir.as_str(), depth_dir.as_str()],
        &[(depth_txt.as_str(), DEPTH), (gt_txt.as_str(), GT)],
        data,
        read,
    );
    neuraloc_fuzz::with_file(
        &gt_txt,
        &[rgb_dir.as_str(), depth_dir.as_str()],
        &[(depth_txt.as_str(), DEPTH), (rgb_txt.as_str(), RGB)],
        data,
        read,
    );
});
