//! Simulated LiDAR, camera and IMU, and the worlds they see. (Being written.)
