//! The crate's one error type: each variant names the input and the value that was wrong.

use std::path::PathBuf;

use crate::cdr::CdrError;

#[derive(Debug, thiserror::Error)]
pub enum MsgsError {
    #[error("{type_name}: {source}")]
    Cdr { type_name: &'static str, source: CdrError },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("MCAP {path}: {source}")]
    Mcap { path: PathBuf, source: mcap::McapError },
    #[error("{path}: not an MCAP file ({found} without the MCAP magic at the start)")]
    NotMcap { path: PathBuf, found: String },
    #[error("MCAP {path}: the recording ends early ({damage}); `humanoid log recover` rewrites it as a complete file")]
    Damaged { path: PathBuf, damage: crate::recording::Damage },
    #[error("MCAP {path}: {reason}")]
    Recording { path: PathBuf, reason: String },
    #[error("topic {topic}: message {sequence} has schema {found:?}, not {expected}")]
    SchemaMismatch { topic: String, sequence: u32, found: String, expected: &'static str },
    #[error("topic {topic}: message encoding {encoding:?} is not \"cdr\"")]
    MessageEncoding { topic: String, encoding: String },
    #[error("no ros2msg schema text for {type_name} (a dependency is not defined in msgs)")]
    UnknownType { type_name: &'static str },
    #[error("stamp {stamp_ns} ns on topic {topic} is negative: MCAP times are unsigned")]
    NegativeTime { topic: String, stamp_ns: i64 },
    #[error("PointCloud2 has no field {field:?}")]
    MissingField { field: &'static str },
    #[error("PointCloud2 field {field:?} has unknown datatype {datatype}")]
    FieldType { field: String, datatype: u8 },
    #[error("PointCloud2 field {field:?} at offset {offset} does not fit point_step {point_step}")]
    FieldOffset { field: String, offset: u32, point_step: u32 },
    #[error("PointCloud2 {width}x{height} with row_step {row_step} does not fit its {len} data bytes")]
    CloudSize { width: u32, height: u32, row_step: u32, len: usize },
    #[error("PointCloud2 point {index} has time offset {offset_ns} ns, outside 0..2^32 ns of the frame")]
    PointTime { index: usize, offset_ns: i64 },
    #[error("image encoding {encoding:?} is not one of rgb8, mono8, 16UC1, 32FC1")]
    ImageEncoding { encoding: String },
    #[error("compressed image {format:?} stamped {stamp}: {reason}")]
    CompressedImage { format: String, stamp: crate::Stamp, reason: String },
    #[error("topic {topic}, message {sequence} logged at {log_time}: {source}")]
    Message { topic: String, sequence: u32, log_time: crate::Stamp, source: Box<MsgsError> },
    #[error("{encoding} image {width}x{height} has {len} data bytes, expected {expected}")]
    ImageSize { encoding: &'static str, width: u32, height: u32, len: usize, expected: usize },
    #[error("JointState {field} has {len} entries for {names} names")]
    JointStateLength { field: &'static str, len: usize, names: usize },
    #[error("CameraInfo distortion model {model:?} is not plumb_bob")]
    DistortionModel { model: String },
    #[error("CameraInfo focal lengths fx={fx}, fy={fy} must be positive")]
    Intrinsics { fx: f64, fy: f64 },
}
