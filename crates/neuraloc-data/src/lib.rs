//! RGB-D data for neuraloc: the `Frame` model (colour and depth with their own intrinsics, the
//! depth-to-colour extrinsic and the camera-to-world pose), readers for the public datasets and
//! for the user's own data, splits, and a synthetic scene renderer with exact ground truth.

pub mod shared;
