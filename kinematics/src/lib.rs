//! The robot model and its kinematics. This crate owns `config/robot.toml` as a typed, validated model of the
//! 18-DOF humanoid — links, masses, inertias, the 18 joints with limits and servo calibration, and the sensor mounts —
//! and everything computed from it alone: forward kinematics of every chain and of the whole body, the centre of mass
//! and its Jacobian, closed-form and general leg IK, servo steps ↔ joint angles, the head chain that carries the
//! camera (so the LiDAR→camera extrinsic can follow the head, with its Jacobian), and URDF/MJCF export.
//! It knows nothing of servos on a bus, gait, sensors' data, simulation or time, and depends on no other crate of
//! this workspace: it answers "where is it?" for a given joint vector, and nothing else.
//!
//! Conventions: SI units and radians; REP 103 frames (x forward, y left, z up; the camera frame is optical, z
//! forward, x right, y down); `T_a_b` maps points in frame b into frame a. Poses are in `base` (the pelvis) unless
//! said otherwise. Hot paths ([`RobotModel::fk_into`], [`RobotModel::leg_fk`], the leg IK, the head chain) do not
//! allocate.

mod chain;
mod config;
mod error;
mod export;
mod ik;
mod joints;
mod model;
mod servo;

pub use config::REQUIRED_FRAMES;
pub use error::{KinematicsError, ModelError};
pub use ik::roll_pitch;
pub use joints::{Joint, JointVector, NUM_JOINTS, Side};
pub use model::{
    Body, BoxShape, ExtrinsicJacobian, FixedFrame, FrameId, Inertial, JointInfo, LinkPoses, Motion, RobotModel,
};

/// The model file shipped with the workspace, `config/robot.toml`, as text (for tests and tools that run anywhere).
pub const DEFAULT_MODEL_TOML: &str = include_str!("../../config/robot.toml");

/// The shipped model, `config/robot.toml`, as compiled in.
pub fn default_model() -> Result<RobotModel, ModelError> {
    RobotModel::from_toml_str(DEFAULT_MODEL_TOML)
}
