//! Errors: [`ModelError`] for loading and validating `robot.toml`, [`KinematicsError`] for queries (IK, servo steps,
//! joint names). Each names the key or input and the offending value.

use std::path::PathBuf;

/// Loading or validating the robot model failed. `key` is the TOML path, e.g. `joint.l_knee_pitch.lower`.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("cannot read robot model {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// `message` names the key path and the line, e.g. "key `joint.l_knee_pitch.lower`: invalid type: ... (line 9,
    /// column 9)".
    #[error("robot model {}: {message}", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("{key} = {value}: must be positive")]
    NonPositive { key: String, value: f64 },
    #[error("{key} = {value}: must be a finite number")]
    NotFinite { key: String, value: f64 },
    #[error("{key}: lower limit {lower} is not below upper limit {upper}")]
    ReversedLimits { key: String, lower: f64, upper: f64 },
    #[error("{key} = {id}: servo id already used by joint `{other}`")]
    DuplicateServoId { key: String, id: i64, other: String },
    #[error("{key}: unknown joint `{name}` (a moving joint must be one of the 18 canonical joints)")]
    UnknownJoint { key: String, name: String },
    #[error("{key}: joint `{name}` is missing from the model")]
    MissingJoint { key: String, name: String },
    #[error("{key}: the joint's zero (q = 0) lies outside its limits [{lower}, {upper}]")]
    ZeroOutsideLimits { key: String, lower: f64, upper: f64 },
    #[error("{key} = \"{name}\": no such link")]
    UnknownLink { key: String, name: String },
    #[error("{key}: frame `{name}` is required but missing")]
    MissingFrame { key: String, name: String },
    #[error("{key}: name `{name}` is used twice")]
    DuplicateName { key: String, name: String },
    #[error("{key} = {value}: {reason}")]
    Invalid { key: String, value: String, reason: String },
    #[error("{key}: {reason}")]
    Structure { key: String, reason: String },
}

/// A kinematic query failed: bad input, an unreachable IK target, or a joint limit. Never a NaN result.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    #[error("unknown joint `{name}`")]
    UnknownJoint { name: String },
    #[error("unknown frame `{name}`")]
    UnknownFrame { name: String },
    #[error("unknown side `{name}` (left or right)")]
    UnknownSide { name: String },
    #[error("{what} = {value}: not a finite number")]
    NotFinite { what: String, value: f64 },
    #[error("{leg} leg: target at {distance:.6} m from the hip is out of reach ({min:.6}..={max:.6} m)")]
    OutOfReach { leg: &'static str, distance: f64, min: f64, max: f64 },
    #[error(
        "{leg} leg: the foot orientation is not reachable with 5 joints (no hip yaw): {residual:.3e} rad off the nearest reachable one"
    )]
    OrientationUnreachable { leg: &'static str, residual: f64 },
    #[error("{joint} = {value:.6} rad is outside its limits [{lower}, {upper}]")]
    JointLimit { joint: &'static str, value: f64, lower: f64, upper: f64 },
    #[error("{leg} leg: sole tilt roll {roll}, pitch {pitch} rad is outside (-π/2, π/2) (the sole must face up)")]
    TiltOutOfRange { leg: &'static str, roll: f64, pitch: f64 },
    #[error("{leg} leg IK did not converge in {iterations} iterations (residual {residual:.3e})")]
    NoConvergence { leg: &'static str, iterations: usize, residual: f64 },
    #[error("{leg} leg: closed-form IK does not apply to this geometry: {reason}")]
    UnsupportedGeometry { leg: &'static str, reason: String },
    #[error("{joint}: servo step {steps} is outside the servo's range 0..{steps_per_turn}")]
    StepsOutOfRange { joint: &'static str, steps: i64, steps_per_turn: u32 },
}
