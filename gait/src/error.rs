//! Errors of the gait crate: each names the parameter (its `gait.toml` key) or the moment of the walk, and the value.

use std::path::PathBuf;

/// A gait could not be configured or planned. Returned before any motion: nothing here is a mid-walk surprise.
#[derive(Debug, thiserror::Error)]
pub enum GaitError {
    #[error("cannot read gait config {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// `message` names the key path and the line, e.g. "key `walk.steps`: invalid type: ... (line 3, column 9)".
    #[error("gait config {}: {message}", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("{key} = {value}: {reason}")]
    Invalid { key: &'static str, value: f64, reason: String },
    #[error(
        "walk.step_length = {step_length} m: longer than the legs reach at pelvis height {pelvis_height} m (at most {max} m)"
    )]
    StepTooLong { step_length: f64, max: f64, pelvis_height: f64 },
    #[error(
        "walk.period = {period} s is too short for the servos: {joint} would turn at {speed:.2} rad/s at t = {t:.2} s, over the {limit} rad/s limit (limits.max_joint_speed)"
    )]
    TooFastForServos { period: f64, joint: &'static str, speed: f64, limit: f64, t: f64 },
    #[error(
        "the ZMP reference leaves the feet at t = {t:.2} s: ({x:.4}, {y:.4}) m is {margin_mm:.1} mm inside the support polygon, below limits.min_zmp_ref_margin"
    )]
    ZmpOutsideFeet { t: f64, x: f64, y: f64, margin_mm: f64 },
    #[error("the targets at t = {t:.2} s are out of the robot's reach: {source}")]
    Ik {
        t: f64,
        #[source]
        source: kinematics::KinematicsError,
    },
    #[error("the robot model has no usable foot: {reason}")]
    Model { reason: String },
    #[error(
        "the preview controller's Riccati iteration did not converge ({iterations} iterations, change {change:.3e})"
    )]
    Riccati { iterations: usize, change: f64 },
}
