//! The robot's simulated twin. (Being written.)
pub mod sensors;
pub mod servo;
