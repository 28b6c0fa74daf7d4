//! The robot's simulated sensors and the worlds they see, and recording them as a ROS 2 MCAP dataset.
//!
//! - [`world`]: worlds as TOML data (textured planes, rectangles, boxes, walls, cylinders; lights; the walk's loop);
//!   [`raycast`] casts rays into them.
//! - [`lidar`]: the Livox Mid-70 (Risley-prism rosette at the true prism speeds, per-point time and motion
//!   distortion, range noise, reflectivity from reflectance and incidence, range-limited dropouts).
//! - [`camera`]: the head camera (pinhole + radial-tangential distortion, RGB, optional aligned 32FC1 depth).
//! - [`imu`]: the IMU (white noise and bias random walk).
//! - [`motion`]: what moves the sensors ([`MotionSource`]) and the scripted humanoid-like walk.
//! - [`recorder`]: one run to MCAP with the topics a real robot's log has, and the ground truth.
//! - [`stream`]: LiDAR + IMU + truth only, in memory (no camera) or as a small MCAP, for odometry tests.
//!
//! Sensor mounts and the head chain come from the robot model (`kinematics`); data goes out as `msgs` types. This
//! module must not know about servos, the bus or the algorithms that will consume its data. Everything random is
//! drawn from ChaCha streams derived from the run's seed and the item's index, so results do not depend on thread
//! count or scheduling: the same seed gives the same bytes.

pub mod camera;
pub mod config;
pub mod imu;
pub mod lidar;
pub mod motion;
pub mod raycast;
pub mod recorder;
pub mod stream;
pub mod world;

use std::path::PathBuf;

pub use camera::{CameraFrame, HeadCamera};
pub use config::SensorsConfig;
pub use imu::{Imu, imu_truth};
pub use lidar::Mid70;
pub use motion::{ClosedPath, MotionSource, ScriptedMotion};
pub use raycast::{Hit, Scene};
pub use recorder::{RecordOptions, RecordStats, record};
pub use stream::{LidarImuRun, generate_lidar_imu, write_lidar_imu_mcap};
pub use world::World;

/// Errors of the sensor simulation, naming the file, key or value at fault.
#[derive(Debug, thiserror::Error)]
pub enum SensorError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Toml { path: PathBuf, message: String },
    #[error("{path}: world key `{key}`: {reason}")]
    World { path: PathBuf, key: String, reason: String },
    #[error("{path}: `{key}`: {reason}")]
    Config { path: PathBuf, key: String, reason: String },
    #[error("motion: {reason}")]
    Motion { reason: String },
    #[error("recording: {reason}")]
    Record { reason: String },
    #[error(transparent)]
    Msgs(#[from] msgs::MsgsError),
}

/// A seed for the random stream of item `(kind, a, b)` of a run (SplitMix64 finalisation of the mix).
pub(crate) fn stream_seed(seed: u64, kind: u64, a: u64, b: u64) -> u64 {
    let mut z = seed
        .wrapping_add(kind.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(a.wrapping_mul(0xBF58_476D_1CE4_E5B9))
        .wrapping_add(b.wrapping_mul(0x94D0_49BB_1331_11EB));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
