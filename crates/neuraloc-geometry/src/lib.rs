//! Geometry for neuraloc: rigid transforms and their validation, pinhole cameras and radial
//! distortion, absolute-pose solvers (P3P, EPnP, LO-RANSAC with Levenberg-Marquardt
//! refinement), maximum-weight assignment, pose metrics, and seeded synthetic problems.
//!
//! Conventions (see the README): poses are camera-to-world, OpenCV axes (x right, y down,
//! z forward); a transform is named `T_<to>_<from>`; metres and radians inside, centimetres and
//! degrees only in reports.

pub mod assignment;
pub mod camera;
pub mod distortion;
pub mod epnp;
pub mod metrics;
pub mod p3p;
pub mod pose;
pub mod ransac;
pub mod refine;
pub mod rigid;
pub mod similarity;
pub mod synthetic;

pub use assignment::{max_weight_matching_dense, max_weight_matching_sparse, Matching};
pub use camera::Intrinsics;
pub use distortion::{DistortionError, RadialDistortion};
pub use pose::{Pose, PoseError};
pub use ransac::{estimate_absolute_pose, PnpError, PoseEstimate, RansacConfig, RansacOutcome};
pub use rigid::CamFromWorld;
pub use similarity::{fit_scale_translation, fit_similarity, Similarity};
