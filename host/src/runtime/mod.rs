//! The robot's runtime (`humanoid run`): the servo loop on a [`clock::Clock`] (wall time on the robot, simulated time
//! in simulation), the estimators and the simulated sensors on their own threads, per-module timing and deadline
//! misses, safety (servo faults, watchdog, target limits), and the MCAP log of every run.

pub mod clock;
pub mod config;
pub mod control;
pub mod gaussian;
pub mod log;
pub mod odometry;
pub mod safety;
pub mod sensors;
pub mod timing;
