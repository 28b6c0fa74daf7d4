//! Targetless LiDAR-camera calibration, and the online monitor that recalibrates after impacts.
