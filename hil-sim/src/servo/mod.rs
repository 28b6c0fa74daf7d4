//! The virtual STS3215. (Being written.)
