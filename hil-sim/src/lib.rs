//! The robot's simulated twin, so everything above it runs with no hardware.
//!
//! Owns the virtual STS3215 servos (their firmware semantics and a fitted motor model, [`servo`]), the half-duplex bus
//! they share with its wire timing and fault injection ([`bus`]), the links that reach it — in-process and a Linux
//! pseudo-terminal ([`link`]), and in simulated time ([`simtime`]) — and, with feature `sensors`, the simulated LiDAR, camera, IMU and worlds
//! ([`sensors`]); with feature `physics`, the robot as a rapier3d multibody driven by those servos, with its IMU and
//! ground truth, in simulated time ([`physics`]). Protocol handling is servo-ctl's no_std core, the same code the
//! driver uses.
//!
//! Must not know about gait, odometry or calibration: the algorithms see the twin only through the servo bus and
//! `msgs` data, exactly as they see the robot, so they cannot peek at ground truth.

pub mod bus;
pub mod link;
#[cfg(feature = "physics")]
pub mod physics;
#[cfg(feature = "sensors")]
pub mod sensors;
pub mod servo;
pub mod simtime;

pub use bus::{BusFaults, Capture, ServoFaults, SimBus, SimBusConfig};
pub use link::{PtyServer, SharedBus, SimTransport};
#[cfg(feature = "physics")]
pub use physics::{PhysicsConfig, PhysicsRobot, PhysicsTransport, SharedRobot};
pub use simtime::{SimTimeHost, SimTimeTransport};

/// A shared simulated bus of `cfg.servos` factory servos.
pub fn shared_bus(cfg: &SimBusConfig, params: &servo::ServoParams) -> SharedBus {
    std::sync::Arc::new(std::sync::Mutex::new(SimBus::new(cfg, params)))
}
