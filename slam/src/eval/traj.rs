//! Trajectory metrics: ATE after SE(3) Umeyama alignment, RPE, TUM-format trajectories.
