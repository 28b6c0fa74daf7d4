//! LiDAR-inertial odometry: an iterated error-state Kalman filter (FAST-LIO2 style) with reliability-aware updates.
