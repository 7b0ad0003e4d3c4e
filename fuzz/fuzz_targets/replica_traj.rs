#![no_main]
//! Replica trajectories: NICE-SLAM traj.txt and Semantic-NeRF traj_w_c.txt.
use libfuzzer_sys::fuzz_target;
use neuraloc::data::{open, Format};

fuzz_target!(|data: &[u8]| {
    neuraloc_fuzz::with_file("traj.txt", &["results"], &[], data, |dir, _| {
        let _ = open(dir, Some(Format::ReplicaNiceSlam), None);
    });
    neuraloc_fuzz::with_file("traj_w_c.txt", &["rgb", "depth"], &[], data, |dir, _| {
        let _ = open(dir, Some(Format::ReplicaSemanticNerf), None);
    });
});
