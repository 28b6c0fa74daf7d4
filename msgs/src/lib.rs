//! The shared vocabulary of the robot's data: one timestamp type ([`Stamp`], integer nanoseconds), frame names and
//! stamped transforms, sensor frames (LiDAR frames with per-point time, images, IMU samples, joint states, the camera
//! model), the ROS 2 message types we exchange ([`ros`], serde structs in `.msg` order), their CDR encoding as ROS 2
//! writes it ([`cdr`]), MCAP recordings in the ROS 2 profile ([`mcap_io`] writes them, [`recording`] reads them, a
//! cut-off one too, and rewrites a cut one as complete), and the one registry of topic names, types and QoS
//! ([`topics`]).
//!
//! It must not know where data comes from or what is done with it: no simulator, no robot model, no algorithm.
//! Everything that produces or consumes sensor data depends on this crate; it depends on nothing of ours.

pub mod cdr;
pub mod convert;
mod error;
pub mod mcap_io;
pub mod pose;
pub mod recording;
pub mod ros;
pub mod sensor;
mod stamp;
pub mod topics;

pub use error::MsgsError;
pub use mcap_io::{McapExtras, McapMessage, McapReader, McapSummary, McapWriter, Qos, Topic};
pub use pose::{StampedTransform, Trajectory, frames};
pub use recording::{ChannelInfo, Damage, Messages, Recording, Recovered, recover};
pub use ros::RosMessage;
pub use sensor::{
    CameraIntrinsics, Codec, Image, ImageEncoding, ImageFormat, ImuSample, JointStateSample, LidarFrame, LidarPoint,
};
pub use stamp::Stamp;
pub use topics::{TopicDef, TopicSpec};
