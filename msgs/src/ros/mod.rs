//! ROS 2 message types as plain serde structs, fields in `.msg` order (CDR is positional: the order is the format),
//! one Rust module per ROS package. [`RosMessage`] ties each to its ROS name and its MCAP schema text.

mod defs;

use serde::{Deserialize, Serialize, de::DeserializeOwned};

use crate::cdr::{self, CdrError};

/// A ROS 2 message type: its name (`pkg/msg/Type`, as rosbag2 names schemas) and its CDR form.
pub trait RosMessage: Serialize + DeserializeOwned {
    /// `pkg/msg/Type`, e.g. `sensor_msgs/msg/PointCloud2`.
    const NAME: &'static str;

    /// The ROS 2 `ros2msg` schema text: this type's `.msg` text followed by every dependency's, each after a line of
    /// 80 `=` and a `MSG: pkg/Type` line (what rosbag2 and Foxglove write and read).
    fn schema_text() -> String {
        schema_text(Self::NAME).unwrap_or_default()
    }

    /// The message as a ROS 2 CDR payload (encapsulation header included).
    fn to_cdr(&self) -> Result<Vec<u8>, CdrError> {
        cdr::to_vec(self)
    }

    /// Decodes a ROS 2 CDR payload.
    fn from_cdr(payload: &[u8]) -> Result<Self, CdrError> {
        cdr::from_slice(payload)
    }
}

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
    "uint64", "string", "wstring",
];

fn short_name(name: &str) -> String {
    // `pkg/msg/Type` -> `pkg/Type`
    let parts: Vec<&str> = name.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg", ty] => format!("{pkg}/{ty}"),
        _ => name.to_string(),
    }
}

fn definition(name: &str) -> Option<&'static str> {
    defs::DEFINITIONS.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

/// The complex field types a `.msg` text refers to, resolved to `pkg/Type`, in order of first use.
fn field_types(pkg: &str, text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        let mut words = line.split_whitespace();
        let (Some(ty), Some(rest)) = (words.next(), words.next()) else { continue };
        if rest.contains('=') || line.split_whitespace().nth(2) == Some("=") {
            continue; // a constant
        }
        let base = ty.split('[').next().unwrap_or(ty).split("<=").next().unwrap_or(ty);
        if PRIMITIVES.contains(&base) {
            continue;
        }
        let full = if base.contains('/') {
            short_name(base)
        } else if base == "Header" {
            "std_msgs/Header".to_string()
        } else {
            format!("{pkg}/{base}")
        };
        if !out.contains(&full) {
            out.push(full);
        }
    }
    out
}

/// The `ros2msg` schema text of `name` (`pkg/msg/Type` or `pkg/Type`), or `None` when a type in it is unknown here.
pub fn schema_text(name: &str) -> Option<String> {
    let root = short_name(name);
    let root_text = definition(&root)?;
    // Depth-first, each dependency once, in the order rosbag2 emits them.
    let mut order: Vec<String> = Vec::new();
    fn visit(name: &str, order: &mut Vec<String>) -> Option<()> {
        let text = definition(name)?;
        let pkg = name.split('/').next().unwrap_or("");
        for dep in field_types(pkg, text) {
            if !order.contains(&dep) {
                order.push(dep.clone());
                visit(&dep, order)?;
            }
        }
        Some(())
    }
    visit(&root, &mut order)?;
    let mut out = root_text.to_string();
    for dep in &order {
        out.push_str(&"=".repeat(80));
        out.push_str("\nMSG: ");
        out.push_str(dep);
        out.push('\n');
        out.push_str(definition(dep)?);
    }
    Some(out)
}

macro_rules! ros_message {
    ($ty:ty, $name:literal) => {
        impl RosMessage for $ty {
            const NAME: &'static str = $name;
        }
    };
}

/// `builtin_interfaces`
pub mod builtin_interfaces {
    use super::*;

    /// `builtin_interfaces/msg/Time`: seconds and nanoseconds (0..1e9) since the epoch of the clock.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
    pub struct Time {
        pub sec: i32,
        pub nanosec: u32,
    }
    ros_message!(Time, "builtin_interfaces/msg/Time");
}

/// `std_msgs`
pub mod std_msgs {
    use super::*;

    /// `std_msgs/msg/Header`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct Header {
        pub stamp: builtin_interfaces::Time,
        pub frame_id: std::string::String,
    }
    ros_message!(Header, "std_msgs/msg/Header");

    /// `std_msgs/msg/String`.
    #[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
    pub struct String {
        pub data: std::string::String,
    }
    ros_message!(String, "std_msgs/msg/String");
}

/// `rosgraph_msgs`
pub mod rosgraph_msgs {
    use super::*;

    /// `rosgraph_msgs/msg/Clock`: what `/clock` carries when a simulator owns time (`use_sim_time`).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
    pub struct Clock {
        pub clock: builtin_interfaces::Time,
    }
    ros_message!(Clock, "rosgraph_msgs/msg/Clock");
}

/// `geometry_msgs`
pub mod geometry_msgs {
    use super::*;

    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Point {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }
    ros_message!(Point, "geometry_msgs/msg/Point");

    #[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
    pub struct Quaternion {
        pub x: f64,
        pub y: f64,
        pub z: f64,
        pub w: f64,
    }
    ros_message!(Quaternion, "geometry_msgs/msg/Quaternion");

    impl Default for Quaternion {
        fn default() -> Self {
            Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
        }
    }

    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Vector3 {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }
    ros_message!(Vector3, "geometry_msgs/msg/Vector3");

    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Pose {
        pub position: Point,
        pub orientation: Quaternion,
    }
    ros_message!(Pose, "geometry_msgs/msg/Pose");

    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct PoseStamped {
        pub header: std_msgs::Header,
        pub pose: Pose,
    }
    ros_message!(PoseStamped, "geometry_msgs/msg/PoseStamped");

    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct PointStamped {
        pub header: std_msgs::Header,
        pub point: Point,
    }
    ros_message!(PointStamped, "geometry_msgs/msg/PointStamped");

    /// Row-major 6×6 covariance over (x, y, z, rot x, rot y, rot z).
    #[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
    pub struct PoseWithCovariance {
        pub pose: Pose,
        #[serde(with = "crate::cdr::array")]
        pub covariance: [f64; 36],
    }
    ros_message!(PoseWithCovariance, "geometry_msgs/msg/PoseWithCovariance");

    impl Default for PoseWithCovariance {
        fn default() -> Self {
            PoseWithCovariance { pose: Pose::default(), covariance: [0.0; 36] }
        }
    }

    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Twist {
        pub linear: Vector3,
        pub angular: Vector3,
    }
    ros_message!(Twist, "geometry_msgs/msg/Twist");

    #[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
    pub struct TwistWithCovariance {
        pub twist: Twist,
        #[serde(with = "crate::cdr::array")]
        pub covariance: [f64; 36],
    }
    ros_message!(TwistWithCovariance, "geometry_msgs/msg/TwistWithCovariance");

    impl Default for TwistWithCovariance {
        fn default() -> Self {
            TwistWithCovariance { twist: Twist::default(), covariance: [0.0; 36] }
        }
    }

    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Transform {
        pub translation: Vector3,
        pub rotation: Quaternion,
    }
    ros_message!(Transform, "geometry_msgs/msg/Transform");

    /// `header.frame_id` is the parent frame a, `child_frame_id` the child b: the transform is `T_a_b`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct TransformStamped {
        pub header: std_msgs::Header,
        pub child_frame_id: String,
        pub transform: Transform,
    }
    ros_message!(TransformStamped, "geometry_msgs/msg/TransformStamped");
}

/// `tf2_msgs`
pub mod tf2_msgs {
    use super::*;

    /// `tf2_msgs/msg/TFMessage`: what `/tf` and `/tf_static` carry.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct TFMessage {
        pub transforms: Vec<geometry_msgs::TransformStamped>,
    }
    ros_message!(TFMessage, "tf2_msgs/msg/TFMessage");
}

/// `nav_msgs`
pub mod nav_msgs {
    use super::*;

    /// `nav_msgs/msg/Odometry`: pose of `child_frame_id` in `header.frame_id`; twist expressed in `child_frame_id`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct Odometry {
        pub header: std_msgs::Header,
        pub child_frame_id: String,
        pub pose: geometry_msgs::PoseWithCovariance,
        pub twist: geometry_msgs::TwistWithCovariance,
    }
    ros_message!(Odometry, "nav_msgs/msg/Odometry");
}

/// `sensor_msgs`
pub mod sensor_msgs {
    use super::*;

    /// `sensor_msgs/msg/PointField`.
    #[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
    pub struct PointField {
        pub name: String,
        pub offset: u32,
        pub datatype: u8,
        pub count: u32,
    }
    ros_message!(PointField, "sensor_msgs/msg/PointField");

    impl PointField {
        pub const INT8: u8 = 1;
        pub const UINT8: u8 = 2;
        pub const INT16: u8 = 3;
        pub const UINT16: u8 = 4;
        pub const INT32: u8 = 5;
        pub const UINT32: u8 = 6;
        pub const FLOAT32: u8 = 7;
        pub const FLOAT64: u8 = 8;

        /// Bytes of one element of `datatype`, or `None` for an unknown code.
        pub fn datatype_size(datatype: u8) -> Option<usize> {
            match datatype {
                Self::INT8 | Self::UINT8 => Some(1),
                Self::INT16 | Self::UINT16 => Some(2),
                Self::INT32 | Self::UINT32 | Self::FLOAT32 => Some(4),
                Self::FLOAT64 => Some(8),
                _ => None,
            }
        }
    }

    /// `sensor_msgs/msg/PointCloud2`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct PointCloud2 {
        pub header: std_msgs::Header,
        pub height: u32,
        pub width: u32,
        pub fields: Vec<PointField>,
        pub is_bigendian: bool,
        pub point_step: u32,
        pub row_step: u32,
        #[serde(with = "crate::cdr::bytes")]
        pub data: Vec<u8>,
        pub is_dense: bool,
    }
    ros_message!(PointCloud2, "sensor_msgs/msg/PointCloud2");

    /// `sensor_msgs/msg/Image`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct Image {
        pub header: std_msgs::Header,
        pub height: u32,
        pub width: u32,
        pub encoding: String,
        pub is_bigendian: u8,
        pub step: u32,
        #[serde(with = "crate::cdr::bytes")]
        pub data: Vec<u8>,
    }
    ros_message!(Image, "sensor_msgs/msg/Image");

    /// `sensor_msgs/msg/CompressedImage`: `format` as image_transport writes it, `"rgb8; jpeg compressed bgr8"`
    /// (the source encoding, then the codec); `data` the whole JPEG or PNG file.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct CompressedImage {
        pub header: std_msgs::Header,
        pub format: String,
        #[serde(with = "crate::cdr::bytes")]
        pub data: Vec<u8>,
    }
    ros_message!(CompressedImage, "sensor_msgs/msg/CompressedImage");

    /// `sensor_msgs/msg/RegionOfInterest`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
    pub struct RegionOfInterest {
        pub x_offset: u32,
        pub y_offset: u32,
        pub height: u32,
        pub width: u32,
        pub do_rectify: bool,
    }
    ros_message!(RegionOfInterest, "sensor_msgs/msg/RegionOfInterest");

    /// `sensor_msgs/msg/CameraInfo`.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    pub struct CameraInfo {
        pub header: std_msgs::Header,
        pub height: u32,
        pub width: u32,
        pub distortion_model: String,
        pub d: Vec<f64>,
        #[serde(with = "crate::cdr::array")]
        pub k: [f64; 9],
        #[serde(with = "crate::cdr::array")]
        pub r: [f64; 9],
        #[serde(with = "crate::cdr::array")]
        pub p: [f64; 12],
        pub binning_x: u32,
        pub binning_y: u32,
        pub roi: RegionOfInterest,
    }
    ros_message!(CameraInfo, "sensor_msgs/msg/CameraInfo");

    /// `sensor_msgs/msg/Imu`. An `orientation_covariance[0]` of -1 says the orientation is not provided.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct Imu {
        pub header: std_msgs::Header,
        pub orientation: geometry_msgs::Quaternion,
        #[serde(with = "crate::cdr::array")]
        pub orientation_covariance: [f64; 9],
        pub angular_velocity: geometry_msgs::Vector3,
        #[serde(with = "crate::cdr::array")]
        pub angular_velocity_covariance: [f64; 9],
        pub linear_acceleration: geometry_msgs::Vector3,
        #[serde(with = "crate::cdr::array")]
        pub linear_acceleration_covariance: [f64; 9],
    }
    ros_message!(Imu, "sensor_msgs/msg/Imu");

    /// `sensor_msgs/msg/JointState`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct JointState {
        pub header: std_msgs::Header,
        pub name: Vec<String>,
        pub position: Vec<f64>,
        pub velocity: Vec<f64>,
        pub effort: Vec<f64>,
    }
    ros_message!(JointState, "sensor_msgs/msg/JointState");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_lists_each_dependency_once_depth_first() {
        let text = sensor_msgs::PointCloud2::schema_text();
        let deps: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("MSG: ")).collect();
        assert_eq!(deps, ["std_msgs/Header", "builtin_interfaces/Time", "sensor_msgs/PointField"]);
        assert!(text.starts_with("std_msgs/Header header\n"));
        assert!(text.contains(&format!("{}\nMSG: std_msgs/Header\n", "=".repeat(80))));

        let odom = nav_msgs::Odometry::schema_text();
        let deps: Vec<&str> = odom.lines().filter_map(|l| l.strip_prefix("MSG: ")).collect();
        assert_eq!(
            deps,
            [
                "std_msgs/Header",
                "builtin_interfaces/Time",
                "geometry_msgs/PoseWithCovariance",
                "geometry_msgs/Pose",
                "geometry_msgs/Point",
                "geometry_msgs/Quaternion",
                "geometry_msgs/TwistWithCovariance",
                "geometry_msgs/Twist",
                "geometry_msgs/Vector3",
            ]
        );
    }

    #[test]
    fn every_type_has_a_complete_schema() {
        for name in [
            sensor_msgs::PointCloud2::NAME,
            sensor_msgs::Image::NAME,
            sensor_msgs::CompressedImage::NAME,
            sensor_msgs::CameraInfo::NAME,
            sensor_msgs::Imu::NAME,
            sensor_msgs::JointState::NAME,
            geometry_msgs::PoseStamped::NAME,
            geometry_msgs::TransformStamped::NAME,
            tf2_msgs::TFMessage::NAME,
            nav_msgs::Odometry::NAME,
            geometry_msgs::PointStamped::NAME,
            geometry_msgs::Twist::NAME,
            std_msgs::String::NAME,
            rosgraph_msgs::Clock::NAME,
        ] {
            assert!(schema_text(name).is_some(), "{name} has an unresolved dependency");
        }
        assert!(schema_text("foo_msgs/msg/Bar").is_none());
    }

    #[test]
    fn header_encodes_like_ros2() {
        // std_msgs/Header{stamp: {sec: 1, nanosec: 2}, frame_id: "ab"} as rclpy serialises it.
        let h = std_msgs::Header { stamp: builtin_interfaces::Time { sec: 1, nanosec: 2 }, frame_id: "ab".into() };
        let bytes = h.to_cdr().expect("encodes");
        assert_eq!(bytes, [0, 1, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 3, 0, 0, 0, b'a', b'b', 0]);
        assert_eq!(std_msgs::Header::from_cdr(&bytes).expect("decodes"), h);
    }
}
