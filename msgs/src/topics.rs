//! The one registry of the robot's topics: each name with its message type and the QoS it is offered with, so the
//! log, the ROS 2 bridge, the recorder and every reader agree (before it, the names lived in eleven files and had
//! drifted: `/gait/com` was a `PoseStamped` in one command and a `PointStamped` in another).
//!
//! A [`TopicDef`] carries its message type, so writing the wrong message on a topic does not compile:
//! `log.write(topics::GAIT_COM, stamp, &point)` needs a `geometry_msgs::PointStamped`. [`ALL`] lists every topic
//! for the writers that declare their channels up front.

use std::marker::PhantomData;

use crate::Qos;
use crate::ros::{RosMessage, geometry_msgs, nav_msgs, rosgraph_msgs, sensor_msgs, std_msgs, tf2_msgs};

/// A topic of the registry, untyped: what a writer declares and a reader checks against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicSpec {
    pub name: &'static str,
    /// `pkg/msg/Type`.
    pub type_name: &'static str,
    pub qos: Qos,
    /// One line for the docs and `humanoid log topics`.
    pub about: &'static str,
}

/// A topic that carries messages of type `M`.
#[derive(Debug)]
pub struct TopicDef<M> {
    pub name: &'static str,
    pub qos: Qos,
    pub about: &'static str,
    _type: PhantomData<fn(M)>,
}

impl<M> Clone for TopicDef<M> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M> Copy for TopicDef<M> {}

impl<M: RosMessage> TopicDef<M> {
    pub const fn new(name: &'static str, qos: Qos, about: &'static str) -> TopicDef<M> {
        TopicDef { name, qos, about, _type: PhantomData }
    }

    pub const fn spec(self) -> TopicSpec {
        TopicSpec { name: self.name, type_name: M::NAME, qos: self.qos, about: self.about }
    }
}

use Qos::{Latched, Reliable, SensorData};

/// Measured joint angles (every control tick), names in the robot model's joint order.
pub const JOINT_STATES: TopicDef<sensor_msgs::JointState> =
    TopicDef::new("/joint_states", Reliable, "measured joint angles, every control tick");
/// The targets sent to the servos, after the safety limiter.
pub const JOINT_TARGETS: TopicDef<sensor_msgs::JointState> =
    TopicDef::new("/joint_targets", Reliable, "joint targets as sent to the servos (after the limiter)");
/// The robot's IMU (400 Hz).
pub const IMU: TopicDef<sensor_msgs::Imu> = TopicDef::new("/imu/data", SensorData, "IMU samples (400 Hz)");
/// Full LiDAR frames with a per-point time field `t` [ns after the stamp] (the Livox driver's topic name).
pub const LIDAR: TopicDef<sensor_msgs::PointCloud2> =
    TopicDef::new("/livox/lidar", SensorData, "full LiDAR frames (10 Hz) with per-point times");
/// Every n-th point of each LiDAR frame, for viewers on a thin link (`ros.lidar_stride`).
pub const LIDAR_PREVIEW: TopicDef<sensor_msgs::PointCloud2> =
    TopicDef::new("/lidar/preview", SensorData, "every n-th point of each LiDAR frame, for display");
/// Where recordings made before the registry carried their full LiDAR frames; read, never written.
pub const LIDAR_LEGACY: TopicDef<sensor_msgs::PointCloud2> =
    TopicDef::new("/lidar/points", SensorData, "full LiDAR frames in older recordings (read only)");
/// The head camera's colour image.
pub const CAMERA_IMAGE: TopicDef<sensor_msgs::Image> =
    TopicDef::new("/camera/image_raw", SensorData, "head camera colour image");
/// The head camera's colour image as JPEG or PNG (image_transport's `compressed` transport): what recordings and
/// logs keep by default.
pub const CAMERA_IMAGE_COMPRESSED: TopicDef<sensor_msgs::CompressedImage> =
    TopicDef::new("/camera/image_raw/compressed", SensorData, "head camera colour image, JPEG or PNG");
/// The head camera's calibration, one per image.
pub const CAMERA_INFO: TopicDef<sensor_msgs::CameraInfo> =
    TopicDef::new("/camera/camera_info", SensorData, "head camera intrinsics, one per image");
/// Depth aligned to the colour camera (32FC1, metres).
pub const CAMERA_DEPTH: TopicDef<sensor_msgs::Image> =
    TopicDef::new("/camera/depth", SensorData, "depth aligned to the colour image (32FC1, m)");
/// The odometry: `T_odom_base`, twist in `base`.
pub const ODOM: TopicDef<nav_msgs::Odometry> = TopicDef::new("/odom", Reliable, "LiDAR-inertial odometry");
/// The simulator's truth `T_world_base` (never in `/tf`, so it cannot conflict with an estimate).
pub const GROUND_TRUTH: TopicDef<nav_msgs::Odometry> =
    TopicDef::new("/ground_truth/odom", Reliable, "simulator truth T_world_base (simulation only)");
pub const TF: TopicDef<tf2_msgs::TFMessage> = TopicDef::new("/tf", Reliable, "moving transforms");
pub const TF_STATIC: TopicDef<tf2_msgs::TFMessage> = TopicDef::new("/tf_static", Latched, "mounts");
/// The gait's multibody ZMP, in `odom`.
pub const GAIT_ZMP: TopicDef<geometry_msgs::PointStamped> =
    TopicDef::new("/gait/zmp", Reliable, "multibody ZMP of the gait's targets (odom)");
/// The ZMP reference through the support polygons, in `odom`.
pub const GAIT_ZMP_REF: TopicDef<geometry_msgs::PointStamped> =
    TopicDef::new("/gait/zmp_ref", Reliable, "ZMP reference (odom)");
/// The gait's centre of mass, in `odom`.
pub const GAIT_COM: TopicDef<geometry_msgs::PointStamped> =
    TopicDef::new("/gait/com", Reliable, "centre of mass of the gait's targets (odom)");
/// Walk commands: `linear.x` forward speed [m/s], `linear.y` lateral step [m].
pub const CMD_WALK: TopicDef<geometry_msgs::Twist> =
    TopicDef::new("/cmd_walk", Reliable, "walk command: linear.x forward m/s, linear.y lateral step m");
/// Raw servo status (JSON: position, speed, load, voltage, temperature, errors).
pub const SERVO_STATUS: TopicDef<std_msgs::String> =
    TopicDef::new("/servo/status", Reliable, "raw servo status per tick (JSON)");
/// Per-module timing and deadline misses (JSON).
pub const RUNTIME_TIMING: TopicDef<std_msgs::String> =
    TopicDef::new("/runtime/timing", Reliable, "per-module timing and deadline misses (JSON)");
/// Commands, refusals, safety trips, falls (JSON).
pub const RUNTIME_EVENTS: TopicDef<std_msgs::String> =
    TopicDef::new("/runtime/events", Reliable, "commands, refusals, safety trips, falls (JSON)");
/// The loop's estimate of the body: attitude from the IMU, tilt, fall state (JSON).
pub const RUNTIME_STATE: TopicDef<std_msgs::String> =
    TopicDef::new("/runtime/state", Reliable, "IMU attitude, tilt and fall detector state (JSON)");
/// Simulated time (simulation only).
pub const CLOCK: TopicDef<rosgraph_msgs::Clock> = TopicDef::new("/clock", Reliable, "simulated time");
/// The camera as tracked by the Gaussian map, in `odom`.
pub const GS_CAMERA_POSE: TopicDef<geometry_msgs::PoseStamped> =
    TopicDef::new("/gs/camera_pose", Reliable, "camera pose tracked by the Gaussian map (odom)");
/// The camera bracket `T_head_camera` in use (latched: a late subscriber gets the current one).
/// The Gaussian map's centres with their colour (x y z rgb, at most 20 000 of them), about once a second.
pub const GS_PREVIEW: TopicDef<sensor_msgs::PointCloud2> =
    TopicDef::new("/gs/preview", Reliable, "Gaussian map centres with colour, for display (about 1 Hz)");
/// The robot model as URDF (what RViz's and Foxglove's robot displays read), once at the start.
pub const ROBOT_DESCRIPTION: TopicDef<std_msgs::String> =
    TopicDef::new("/robot_description", Latched, "the robot model as URDF (for the viewers' robot display)");
pub const CALIB_HEAD_CAMERA: TopicDef<geometry_msgs::TransformStamped> =
    TopicDef::new("/calib/head_camera", Latched, "camera bracket T_head_camera in use");
/// Online recalibration: each monitored frame's residual and each update with its evidence (JSON).
pub const CALIB_EVENTS: TopicDef<std_msgs::String> =
    TopicDef::new("/calib/events", Reliable, "online recalibration residuals and updates (JSON)");

/// Every topic the robot writes (the legacy LiDAR name excluded: nothing writes it).
pub const ALL: &[TopicSpec] = &[
    JOINT_STATES.spec(),
    JOINT_TARGETS.spec(),
    IMU.spec(),
    LIDAR.spec(),
    LIDAR_PREVIEW.spec(),
    CAMERA_IMAGE.spec(),
    CAMERA_IMAGE_COMPRESSED.spec(),
    CAMERA_INFO.spec(),
    CAMERA_DEPTH.spec(),
    ODOM.spec(),
    GROUND_TRUTH.spec(),
    TF.spec(),
    TF_STATIC.spec(),
    GAIT_ZMP.spec(),
    GAIT_ZMP_REF.spec(),
    GAIT_COM.spec(),
    CMD_WALK.spec(),
    SERVO_STATUS.spec(),
    RUNTIME_TIMING.spec(),
    RUNTIME_EVENTS.spec(),
    RUNTIME_STATE.spec(),
    CLOCK.spec(),
    GS_CAMERA_POSE.spec(),
    GS_PREVIEW.spec(),
    ROBOT_DESCRIPTION.spec(),
    CALIB_HEAD_CAMERA.spec(),
    CALIB_EVENTS.spec(),
];

/// The registry's entry for `name` (the legacy LiDAR topic included).
pub fn spec(name: &str) -> Option<TopicSpec> {
    ALL.iter().copied().chain([LIDAR_LEGACY.spec()]).find(|t| t.name == name)
}

/// The topics a recording may carry the colour images on, compressed or raw (read both:
/// [`crate::McapMessage::decode_image`], [`crate::Recording::colour_images`]).
pub const CAMERA_COLOUR: [&str; 2] = [CAMERA_IMAGE_COMPRESSED.name, CAMERA_IMAGE.name];

/// Whether `name` carries the colour images, in either form.
pub fn is_camera_colour(name: &str) -> bool {
    CAMERA_COLOUR.contains(&name)
}

/// The topics a recording may carry full LiDAR frames on, in order of preference.
pub const LIDAR_FULL_FRAMES: [TopicDef<sensor_msgs::PointCloud2>; 2] = [LIDAR, LIDAR_LEGACY];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_every_type_has_a_schema() {
        let mut names: Vec<&str> = ALL.iter().map(|t| t.name).collect();
        names.sort();
        let n = names.len();
        names.dedup();
        assert_eq!(names.len(), n, "a topic name is registered twice");
        for t in ALL {
            assert!(t.name.starts_with('/'), "{}", t.name);
            assert!(crate::ros::schema_text(t.type_name).is_some(), "{} has no schema", t.type_name);
        }
        assert_eq!(spec("/gait/com").map(|s| s.type_name), Some("geometry_msgs/msg/PointStamped"));
        assert_eq!(spec("/lidar/points").map(|s| s.type_name), Some("sensor_msgs/msg/PointCloud2"));
        assert!(spec("/nope").is_none());
    }
}
