//! Where the robot is and what the world looks like, from its sensors alone.
//!
//! Owns the LiDAR-inertial odometry ([`lio`]: an iterated error-state Kalman filter with reliability-aware updates),
//! the 3D Gaussian splatting map ([`gs`]: rendering, gradient tracking, mapping) and their evaluation ([`eval`]:
//! ATE/RPE for trajectories, PSNR/SSIM for images).
//!
//! Must not know about the simulator, the servos or the gait: it sees only `msgs` data (LiDAR frames, IMU samples,
//! images, extrinsics), so it runs the same on the robot, in simulation and in replay, and cannot peek at ground truth.

pub mod eval;
pub mod gs;
pub mod lio;
