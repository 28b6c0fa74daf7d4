//! Targetless LiDAR–camera extrinsic calibration from natural edges (the humanoid paper §2), and the online monitor
//! that re-estimates the extrinsic after impacts (the fusion supplement's Alg. S3). It owns: reading clouds (PCD
//! ascii/binary/binary_compressed, PLY), camera models (ROS camera_info YAML) and extrinsic files; accumulating LiDAR
//! frames into a dense cloud; LiDAR edge features (depth-continuous geometric edges from voxel RANSAC planes, and
//! intensity edges from per-plane virtual intensity images, Eq. 1–4; for one frame of a spinning LiDAR, depth and
//! intensity jumps along its rings, [`rings`]); image edges (Canny with sub-pixel positions and
//! contour-length filtering); matching and solving (point-to-line residuals, Eq. 5–6, Levenberg–Marquardt on SE(3)
//! with a robust loss, coarse-to-fine gates and a rotation search); for one spinning-LiDAR frame, the dense
//! correspondence-free score of ring steps against the image's inverse distance transform ([`dense`], rotation
//! only by default); the optical axis from the camera's own depth, a rectified stereo pair or a depth image
//! ([`depth`]), which edges cannot fix; and the online recalibrator ([`online`]).
//!
//! It sees only data (`msgs`) and the robot model (`kinematics`, for the head chain): it must not know the simulator,
//! the servos or where the data came from, so it can never peek at ground truth.

pub mod cloud;
pub mod config;
pub mod dense;
pub mod depth;
pub mod edges2d;
pub mod features;
pub mod io;
pub mod kitti;
pub mod lidar_imu;
pub mod online;
pub mod overlay;
pub mod plane;
pub mod rings;
pub mod solve;

pub use cloud::{Cloud, CloudPoint, IntensityUnit, NO_RING};
pub use config::CalibConfig;
pub use edges2d::{ImageEdges, detect_image_edges};
pub use features::{EdgeKind, EdgePoint, LidarFeatures, extract_features};
/// The image crate the overlay pictures are made with.
pub use image;
pub use solve::{CalibResult, calibrate, calibrate_with_features};

use std::path::PathBuf;

/// Errors of the calibration, naming the input and the value at fault.
#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error("{path}: `{key}`: {reason}")]
    Config { path: PathBuf, key: String, reason: String },
    #[error("image: {reason}")]
    NoImageEdges { reason: String },
    #[error("cloud: {reason}")]
    NoLidarEdges { reason: String },
    #[error("initial extrinsic: {reason}")]
    NoOverlap { reason: String },
    #[error("input: {reason}")]
    Input { reason: String },
    #[error("solver: {reason}")]
    Solver { reason: String },
}
