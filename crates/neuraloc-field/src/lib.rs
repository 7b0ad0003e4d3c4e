//! The neural implicit map: multi-resolution hash-grid encodings, shallow MLPs, SDF volume
//! rendering, the geometry and semantic losses, Adam and the trainer. Every forward pass has a
//! hand-written backward pass (no autograd framework: see the README for the measurements that
//! decided this). The field knows nothing of images or datasets: it sees rays, targets, weights.
//! [`box_room`] is the analytic scene its tests and the kernel benchmarks train on.

pub mod adam;
pub mod box_room;
#[cfg(target_arch = "x86_64")]
mod gemm_avx512;
pub mod gemm_util;
#[doc(hidden)]
pub mod gradcheck;
pub mod hash_grid;
pub mod mlp;
pub mod rays;

pub mod field;
pub mod losses;
pub mod mesh;
pub mod render;
pub mod sampling;
pub mod trainer;
