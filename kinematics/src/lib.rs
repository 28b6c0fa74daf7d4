//! The robot model loaded from `config/robot.toml`: FK, IK, COM, head chain, URDF/MJCF export. (Being written.)
