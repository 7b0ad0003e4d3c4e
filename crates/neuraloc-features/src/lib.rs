//! The 2D side of every match: XFeat (and ALIKE-N) keypoints and local descriptors, the
//! DeepLabV3-MobileNetV2 semantic context map, global descriptors for retrieval, and the
//! on-disk feature cache.

pub mod alike;
pub mod buffer_pool;
pub mod cache;
pub mod conv;
pub mod deeplab;
pub mod extractor;
pub mod gemm_conv;
pub mod global;
pub mod image_input;
pub mod keypoints;
pub mod local;
mod matmul;
pub mod resample;
pub mod retrieval;
pub mod weights;
pub mod xfeat;
