//! The shared vocabulary: stamps, poses, sensor frames, ROS 2 message types (CDR), MCAP read/write. (Being written.)
