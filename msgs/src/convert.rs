//! Conversions between the vocabulary types and the ROS 2 messages that carry them.
//!
//! LiDAR frames travel as `sensor_msgs/PointCloud2` with the fields below (24 bytes a point, little-endian, one
//! row). The time field is named `t`, `uint32` nanoseconds after `header.stamp` (the Ouster convention that FAST-LIO
//! and KISS-ICP read); `intensity` is Livox reflectivity as `float32`, and `tag` / `line` keep Livox's meaning:
//!
//! | field | offset | type |
//! | --- | --- | --- |
//! | x, y, z | 0, 4, 8 | float32 |
//! | intensity | 12 | float32 |
//! | tag | 16 | uint8 |
//! | line | 17 | uint8 |
//! | t | 20 | uint32 |
//!
//! Reading accepts other drivers' layouts too: `float64` coordinates, `uint8`/`uint16` intensity or `reflectivity`,
//! time as `t`/`offset_time` (`uint32` ns), `time` (`float32` s after the stamp) or `timestamp` (`float64`
//! absolute, s or ns), big-endian data, several rows.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::MsgsError;
use crate::ros::geometry_msgs::{self as gm, TransformStamped};
use crate::ros::nav_msgs::Odometry;
use crate::ros::sensor_msgs::{self as sm, PointField};
use crate::ros::std_msgs::Header;
use crate::sensor::{
    CameraIntrinsics, Codec, Image, ImageEncoding, ImuSample, JointStateSample, LidarFrame, LidarPoint,
};
use crate::{Stamp, StampedTransform};

/// A header for `frame_id` at `stamp`.
pub fn header(stamp: Stamp, frame_id: &str) -> Header {
    Header { stamp: stamp.to_ros(), frame_id: frame_id.to_string() }
}

pub fn stamp_of(header: &Header) -> Stamp {
    Stamp::from_ros(header.stamp)
}

pub fn quaternion_to_ros(q: &UnitQuaternion<f64>) -> gm::Quaternion {
    gm::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

/// Normalises; a zero quaternion (which some drivers send for "unknown") becomes the identity.
pub fn quaternion_from_ros(q: &gm::Quaternion) -> UnitQuaternion<f64> {
    let raw = Quaternion::new(q.w, q.x, q.y, q.z);
    if raw.norm() < 1e-12 { UnitQuaternion::identity() } else { UnitQuaternion::from_quaternion(raw) }
}

pub fn vector_to_ros(v: &Vector3<f64>) -> gm::Vector3 {
    gm::Vector3 { x: v.x, y: v.y, z: v.z }
}

pub fn vector_from_ros(v: &gm::Vector3) -> Vector3<f64> {
    Vector3::new(v.x, v.y, v.z)
}

pub fn pose_to_ros(p: &Isometry3<f64>) -> gm::Pose {
    let t = &p.translation.vector;
    gm::Pose { position: gm::Point { x: t.x, y: t.y, z: t.z }, orientation: quaternion_to_ros(&p.rotation) }
}

pub fn pose_from_ros(p: &gm::Pose) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p.position.x, p.position.y, p.position.z),
        quaternion_from_ros(&p.orientation),
    )
}

pub fn transform_to_ros(p: &Isometry3<f64>) -> gm::Transform {
    gm::Transform { translation: vector_to_ros(&p.translation.vector), rotation: quaternion_to_ros(&p.rotation) }
}

pub fn transform_from_ros(t: &gm::Transform) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(vector_from_ros(&t.translation)), quaternion_from_ros(&t.rotation))
}

impl StampedTransform {
    pub fn to_ros(&self) -> TransformStamped {
        TransformStamped {
            header: header(self.stamp, &self.parent),
            child_frame_id: self.child.clone(),
            transform: transform_to_ros(&self.transform),
        }
    }

    pub fn from_ros(t: &TransformStamped) -> StampedTransform {
        StampedTransform {
            stamp: stamp_of(&t.header),
            parent: t.header.frame_id.clone(),
            child: t.child_frame_id.clone(),
            transform: transform_from_ros(&t.transform),
        }
    }
}

/// A `nav_msgs/Odometry` of `T_frame_child` with the twist of `child` expressed in `child` (ROS convention);
/// covariances zero (the truth) unless set afterwards.
pub fn odometry(
    stamp: Stamp,
    frame: &str,
    child: &str,
    pose: &Isometry3<f64>,
    linear_in_child: &Vector3<f64>,
    angular_in_child: &Vector3<f64>,
) -> Odometry {
    Odometry {
        header: header(stamp, frame),
        child_frame_id: child.to_string(),
        pose: gm::PoseWithCovariance { pose: pose_to_ros(pose), covariance: [0.0; 36] },
        twist: gm::TwistWithCovariance {
            twist: gm::Twist { linear: vector_to_ros(linear_in_child), angular: vector_to_ros(angular_in_child) },
            covariance: [0.0; 36],
        },
    }
}

const POINT_STEP: u32 = 24;

fn field(name: &str, offset: u32, datatype: u8) -> PointField {
    PointField { name: name.to_string(), offset, datatype, count: 1 }
}

/// Coloured points as a one-row `PointCloud2` `x y z rgb` (float32; `rgb` packed `0x00RRGGBB` in a float32, the
/// PCL/RViz convention Foxglove also reads), colours in [0, 1].
pub fn coloured_points_to_pointcloud2(
    stamp: Stamp,
    frame_id: &str,
    points: &[([f32; 3], [f32; 3])],
) -> sm::PointCloud2 {
    let mut data = Vec::with_capacity(points.len() * 16);
    for (p, c) in points {
        for v in p {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let byte = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u32;
        let rgb = (byte(c[0]) << 16) | (byte(c[1]) << 8) | byte(c[2]);
        data.extend_from_slice(&rgb.to_le_bytes());
    }
    let n = points.len() as u32;
    sm::PointCloud2 {
        header: header(stamp, frame_id),
        height: 1,
        width: n,
        fields: vec![
            field("x", 0, PointField::FLOAT32),
            field("y", 4, PointField::FLOAT32),
            field("z", 8, PointField::FLOAT32),
            field("rgb", 12, PointField::FLOAT32),
        ],
        is_bigendian: false,
        point_step: 16,
        row_step: 16 * n,
        data,
        is_dense: points.iter().all(|(p, _)| p.iter().all(|v| v.is_finite())),
    }
}

impl LidarFrame {
    /// The frame as a one-row `PointCloud2` in the layout of this module's table.
    pub fn to_pointcloud2(&self) -> sm::PointCloud2 {
        let mut data = Vec::with_capacity(self.points.len() * POINT_STEP as usize);
        for p in &self.points {
            data.extend_from_slice(&p.x.to_le_bytes());
            data.extend_from_slice(&p.y.to_le_bytes());
            data.extend_from_slice(&p.z.to_le_bytes());
            data.extend_from_slice(&p.intensity.to_le_bytes());
            data.extend_from_slice(&[p.tag, p.line, 0, 0]);
            data.extend_from_slice(&p.offset_ns.to_le_bytes());
        }
        let n = self.points.len() as u32;
        sm::PointCloud2 {
            header: header(self.stamp, &self.frame_id),
            height: 1,
            width: n,
            fields: vec![
                field("x", 0, PointField::FLOAT32),
                field("y", 4, PointField::FLOAT32),
                field("z", 8, PointField::FLOAT32),
                field("intensity", 12, PointField::FLOAT32),
                field("tag", 16, PointField::UINT8),
                field("line", 17, PointField::UINT8),
                field("t", 20, PointField::UINT32),
            ],
            is_bigendian: false,
            point_step: POINT_STEP,
            row_step: POINT_STEP * n,
            data,
            is_dense: self.points.iter().all(|p| p.x.is_finite() && p.y.is_finite() && p.z.is_finite()),
        }
    }

    /// Reads a `PointCloud2` of this or another driver's layout (see the module docs). Points with a non-finite
    /// coordinate are left out. When point times precede `header.stamp`, the frame stamp moves to the earliest.
    pub fn from_pointcloud2(msg: &sm::PointCloud2) -> Result<LidarFrame, MsgsError> {
        let cloud = CloudView::new(msg)?;
        let x = cloud.field(&["x"]).ok_or(MsgsError::MissingField { field: "x" })?;
        let y = cloud.field(&["y"]).ok_or(MsgsError::MissingField { field: "y" })?;
        let z = cloud.field(&["z"]).ok_or(MsgsError::MissingField { field: "z" })?;
        let intensity = cloud.field(&["intensity", "reflectivity"]);
        let tag = cloud.field(&["tag"]);
        let line = cloud.field(&["line", "ring"]);
        let time = cloud.field(&["t", "offset_time", "time", "timestamp"]);
        let stamp = stamp_of(&msg.header);

        // Point times as i64 ns relative to the header stamp.
        let rel_ns = |i: usize| -> i64 {
            let Some(f) = &time else { return 0 };
            match (f.name.as_str(), f.datatype) {
                ("timestamp", _) => {
                    let v = cloud.read_f64(i, f);
                    // Absolute: nanoseconds if it is that large, else seconds.
                    let abs_ns = if v.abs() > 1e12 { v } else { v * 1e9 };
                    (abs_ns - stamp.nanos() as f64).round() as i64
                }
                (_, PointField::FLOAT32 | PointField::FLOAT64) => (cloud.read_f64(i, f) * 1e9).round() as i64,
                _ => cloud.read_f64(i, f).round() as i64,
            }
        };
        let n = cloud.len();
        let rel: Vec<i64> = (0..n).map(rel_ns).collect();
        let min_rel = rel.iter().copied().min().unwrap_or(0).min(0);
        let mut points = Vec::with_capacity(n);
        for (i, r) in rel.iter().enumerate() {
            let p = LidarPoint {
                x: cloud.read_f64(i, &x) as f32,
                y: cloud.read_f64(i, &y) as f32,
                z: cloud.read_f64(i, &z) as f32,
                intensity: intensity.as_ref().map_or(0.0, |f| cloud.read_f64(i, f) as f32),
                tag: tag.as_ref().map_or(0, |f| cloud.read_f64(i, f) as u8),
                line: line.as_ref().map_or(0, |f| cloud.read_f64(i, f) as u8),
                offset_ns: u32::try_from(r - min_rel).map_err(|_| MsgsError::PointTime { index: i, offset_ns: *r })?,
            };
            if p.x.is_finite() && p.y.is_finite() && p.z.is_finite() {
                points.push(p);
            }
        }
        Ok(LidarFrame { stamp: stamp.add_nanos(min_rel), frame_id: msg.header.frame_id.clone(), points })
    }
}

struct FieldRef {
    name: String,
    offset: usize,
    datatype: u8,
}

struct CloudView<'a> {
    msg: &'a sm::PointCloud2,
}

impl<'a> CloudView<'a> {
    fn new(msg: &'a sm::PointCloud2) -> Result<Self, MsgsError> {
        let (w, h, step, row) =
            (msg.width as usize, msg.height as usize, msg.point_step as usize, msg.row_step as usize);
        if row < w * step || msg.data.len() < row * h.saturating_sub(1) + w * step {
            return Err(MsgsError::CloudSize {
                width: msg.width,
                height: msg.height,
                row_step: msg.row_step,
                len: msg.data.len(),
            });
        }
        for f in &msg.fields {
            let size = PointField::datatype_size(f.datatype)
                .ok_or_else(|| MsgsError::FieldType { field: f.name.clone(), datatype: f.datatype })?;
            if f.offset as usize + size > step {
                return Err(MsgsError::FieldOffset {
                    field: f.name.clone(),
                    offset: f.offset,
                    point_step: msg.point_step,
                });
            }
        }
        Ok(CloudView { msg })
    }

    fn len(&self) -> usize {
        self.msg.width as usize * self.msg.height as usize
    }

    fn field(&self, names: &[&str]) -> Option<FieldRef> {
        names.iter().find_map(|n| {
            self.msg.fields.iter().find(|f| f.name == *n).map(|f| FieldRef {
                name: f.name.clone(),
                offset: f.offset as usize,
                datatype: f.datatype,
            })
        })
    }

    fn read_f64(&self, i: usize, f: &FieldRef) -> f64 {
        let (w, step, row) = (self.msg.width as usize, self.msg.point_step as usize, self.msg.row_step as usize);
        let at = (i / w) * row + (i % w) * step + f.offset;
        let size = PointField::datatype_size(f.datatype).unwrap_or(1);
        let mut b = [0u8; 8];
        b[..size].copy_from_slice(&self.msg.data[at..at + size]);
        if self.msg.is_bigendian {
            b[..size].reverse();
        }
        match f.datatype {
            PointField::INT8 => f64::from(b[0] as i8),
            PointField::UINT8 => f64::from(b[0]),
            PointField::INT16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
            PointField::UINT16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
            PointField::INT32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            PointField::UINT32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            PointField::FLOAT32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            _ => f64::from_le_bytes(b),
        }
    }
}

impl Image {
    pub fn to_ros(&self) -> sm::Image {
        sm::Image {
            header: header(self.stamp, &self.frame_id),
            height: self.height,
            width: self.width,
            encoding: self.encoding.ros_name().to_string(),
            is_bigendian: 0,
            step: self.step() as u32,
            data: self.data.clone(),
        }
    }

    /// Reads an image of a known encoding; rows padded beyond `width` are repacked, big-endian pixels swapped.
    pub fn from_ros(msg: &sm::Image) -> Result<Image, MsgsError> {
        let encoding = ImageEncoding::from_ros_name(&msg.encoding)
            .ok_or_else(|| MsgsError::ImageEncoding { encoding: msg.encoding.clone() })?;
        let bpp = encoding.bytes_per_pixel();
        let (w, h, step) = (msg.width as usize, msg.height as usize, msg.step as usize);
        if step < w * bpp || msg.data.len() < step * h {
            return Err(MsgsError::ImageSize {
                encoding: encoding.ros_name(),
                width: msg.width,
                height: msg.height,
                len: msg.data.len(),
                expected: step.max(w * bpp) * h,
            });
        }
        let mut data = Vec::with_capacity(w * h * bpp);
        for r in 0..h {
            data.extend_from_slice(&msg.data[r * step..r * step + w * bpp]);
        }
        if msg.is_bigendian != 0 && bpp > 1 && encoding != ImageEncoding::Rgb8 {
            data.chunks_exact_mut(bpp).for_each(|px| px.reverse());
        }
        Ok(Image {
            stamp: stamp_of(&msg.header),
            frame_id: msg.header.frame_id.clone(),
            width: msg.width,
            height: msg.height,
            encoding,
            data,
        })
    }
}

impl Image {
    /// The image as a `sensor_msgs/CompressedImage` (rgb8 and mono8 only: depth has no lossless 8-bit form), with
    /// image_transport's `format` string, e.g. `"rgb8; jpeg compressed bgr8"`.
    // The encoder is generic and compiles here: msgs is optimised in dev and test builds too (Cargo.toml), since
    // unoptimised JPEG takes ≈50 ms a 640×480 frame (7 ms optimised).
    pub fn to_ros_compressed(&self, codec: Codec) -> Result<sm::CompressedImage, MsgsError> {
        use image::ImageEncoder;
        let (colour, after) = match self.encoding {
            ImageEncoding::Rgb8 => (image::ExtendedColorType::Rgb8, "bgr8"),
            ImageEncoding::Mono8 => (image::ExtendedColorType::L8, "mono8"),
            e => {
                return Err(MsgsError::CompressedImage {
                    format: codec.name().into(),
                    stamp: self.stamp,
                    reason: format!("{} images are not compressed (only rgb8 and mono8)", e.ros_name()),
                });
            }
        };
        // image_transport names the source encoding, then the codec and the order it handed OpenCV (bgr8 for
        // colour); the JPEG or PNG itself is ordinary RGB.
        let format = format!("{}; {} compressed {after}", self.encoding.ros_name(), codec.name());
        let mut data = Vec::with_capacity(self.data.len() / 8);
        let r = match codec {
            Codec::Jpeg { quality } => image::codecs::jpeg::JpegEncoder::new_with_quality(
                &mut data,
                quality.clamp(1, 100),
            )
            .write_image(&self.data, self.width, self.height, colour),
            Codec::Png => image::codecs::png::PngEncoder::new_with_quality(
                &mut data,
                image::codecs::png::CompressionType::Fast,
                image::codecs::png::FilterType::Adaptive,
            )
            .write_image(&self.data, self.width, self.height, colour),
        };
        r.map_err(|e| MsgsError::CompressedImage { format: format.clone(), stamp: self.stamp, reason: e.to_string() })?;
        Ok(sm::CompressedImage { header: header(self.stamp, &self.frame_id), format, data })
    }

    /// The colour image as a log or recording holds it: a `CompressedImage` with `codec`, the raw `Image` without;
    /// its topic and CDR payload.
    pub fn to_colour_cdr(&self, codec: Option<Codec>) -> Result<(&'static str, Vec<u8>), MsgsError> {
        use crate::ros::RosMessage;
        let cdr = |r: Result<Vec<u8>, crate::cdr::CdrError>, type_name| {
            r.map_err(|source| MsgsError::Cdr { type_name, source })
        };
        Ok(match codec {
            Some(c) => (
                crate::topics::CAMERA_IMAGE_COMPRESSED.name,
                cdr(self.to_ros_compressed(c)?.to_cdr(), sm::CompressedImage::NAME)?,
            ),
            None => (crate::topics::CAMERA_IMAGE.name, cdr(self.to_ros().to_cdr(), sm::Image::NAME)?),
        })
    }

    /// Reads a JPEG or PNG `sensor_msgs/CompressedImage` (the codec from `format`, else from the data's magic
    /// bytes) as rgb8, or mono8 when `format` says the source was mono8 or the file is grey.
    pub fn from_ros_compressed(msg: &sm::CompressedImage) -> Result<Image, MsgsError> {
        let stamp = stamp_of(&msg.header);
        let bad = |reason: String| MsgsError::CompressedImage { format: msg.format.clone(), stamp, reason };
        let (source, codec) = match msg.format.split_once(';') {
            Some((s, c)) => (s.trim(), c.trim()),
            None => ("", msg.format.trim()),
        };
        let codec = codec.to_ascii_lowercase();
        let kind = if codec.contains("jpeg") || codec.contains("jpg") {
            image::ImageFormat::Jpeg
        } else if codec.contains("png") {
            image::ImageFormat::Png
        } else if codec.contains("compresseddepth") {
            return Err(bad("compressedDepth images are not read (depth is recorded raw)".into()));
        } else {
            image::guess_format(&msg.data).map_err(|_| bad("neither JPEG nor PNG data".into()))?
        };
        let decoded = image::load_from_memory_with_format(&msg.data, kind).map_err(|e| bad(e.to_string()))?;
        let mono = match source {
            "mono8" | "8UC1" => true,
            "" => matches!(decoded.color(), image::ColorType::L8 | image::ColorType::La8),
            _ => false,
        };
        let (width, height) = (decoded.width(), decoded.height());
        let (encoding, data) = if mono {
            (ImageEncoding::Mono8, decoded.into_luma8().into_raw())
        } else {
            (ImageEncoding::Rgb8, decoded.into_rgb8().into_raw())
        };
        Ok(Image { stamp, frame_id: msg.header.frame_id.clone(), width, height, encoding, data })
    }
}

impl ImuSample {
    pub fn to_ros(&self) -> sm::Imu {
        let diag = |v: f64| [v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v];
        // REP 145: element 0 of the covariance at -1 says "no orientation estimate".
        let (orientation, orientation_covariance) = match &self.orientation {
            Some(q) => (quaternion_to_ros(q), [0.0; 9]),
            None => (gm::Quaternion::default(), [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        };
        sm::Imu {
            header: header(self.stamp, &self.frame_id),
            orientation,
            orientation_covariance,
            angular_velocity: vector_to_ros(&self.angular_velocity),
            angular_velocity_covariance: diag(self.gyro_variance),
            linear_acceleration: vector_to_ros(&self.linear_acceleration),
            linear_acceleration_covariance: diag(self.accel_variance),
        }
    }

    pub fn from_ros(msg: &sm::Imu) -> ImuSample {
        ImuSample {
            stamp: stamp_of(&msg.header),
            frame_id: msg.header.frame_id.clone(),
            angular_velocity: vector_from_ros(&msg.angular_velocity),
            linear_acceleration: vector_from_ros(&msg.linear_acceleration),
            orientation: (msg.orientation_covariance[0] >= 0.0).then(|| quaternion_from_ros(&msg.orientation)),
            gyro_variance: msg.angular_velocity_covariance[0].max(0.0),
            accel_variance: msg.linear_acceleration_covariance[0].max(0.0),
        }
    }
}

impl JointStateSample {
    pub fn to_ros(&self) -> sm::JointState {
        sm::JointState {
            header: header(self.stamp, ""),
            name: self.names.clone(),
            position: self.position.clone(),
            velocity: self.velocity.clone(),
            effort: self.effort.clone(),
        }
    }

    /// Checks that every non-empty array has one entry a name.
    pub fn from_ros(msg: &sm::JointState) -> Result<JointStateSample, MsgsError> {
        for (what, len) in
            [("position", msg.position.len()), ("velocity", msg.velocity.len()), ("effort", msg.effort.len())]
        {
            if len != 0 && len != msg.name.len() {
                return Err(MsgsError::JointStateLength { field: what, len, names: msg.name.len() });
            }
        }
        Ok(JointStateSample {
            stamp: stamp_of(&msg.header),
            names: msg.name.clone(),
            position: msg.position.clone(),
            velocity: msg.velocity.clone(),
            effort: msg.effort.clone(),
        })
    }
}

impl CameraIntrinsics {
    /// `sensor_msgs/CameraInfo` with the `plumb_bob` model, `R = I` and `P = [K | 0]` (a monocular camera).
    pub fn to_camera_info(&self, stamp: Stamp, frame_id: &str) -> sm::CameraInfo {
        let (fx, fy, cx, cy) = (self.fx, self.fy, self.cx, self.cy);
        sm::CameraInfo {
            header: header(stamp, frame_id),
            height: self.height,
            width: self.width,
            distortion_model: "plumb_bob".to_string(),
            d: self.distortion.to_vec(),
            k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: sm::RegionOfInterest::default(),
        }
    }

    /// Reads `plumb_bob` (or `rational_polynomial` with its extra terms zero, or no distortion) camera info.
    pub fn from_camera_info(msg: &sm::CameraInfo) -> Result<CameraIntrinsics, MsgsError> {
        let mut distortion = [0.0; 5];
        match msg.distortion_model.as_str() {
            "plumb_bob" | "rational_polynomial" | "" => {
                if msg.distortion_model == "rational_polynomial" && msg.d.iter().skip(5).any(|v| *v != 0.0) {
                    return Err(MsgsError::DistortionModel { model: msg.distortion_model.clone() });
                }
                for (slot, v) in distortion.iter_mut().zip(&msg.d) {
                    *slot = *v;
                }
            }
            other => return Err(MsgsError::DistortionModel { model: other.to_string() }),
        }
        if msg.k[0] <= 0.0 || msg.k[4] <= 0.0 {
            return Err(MsgsError::Intrinsics { fx: msg.k[0], fy: msg.k[4] });
        }
        Ok(CameraIntrinsics {
            width: msg.width,
            height: msg.height,
            fx: msg.k[0],
            fy: msg.k[4],
            cx: msg.k[2],
            cy: msg.k[5],
            distortion,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::RosMessage;

    /// A smooth colour gradient with an edge (what JPEG keeps well).
    fn picture(w: u32, h: u32) -> Image {
        let data = (0..h)
            .flat_map(|y| (0..w).flat_map(move |x| [(x * 4) as u8, (y * 4) as u8, if x < w / 2 { 40 } else { 200 }]))
            .collect();
        Image::new(Stamp(1_700_000_000_033_333_333), "camera", w, h, ImageEncoding::Rgb8, data).expect("size")
    }

    #[test]
    fn images_roundtrip_as_jpeg_and_png() {
        let img = picture(48, 32);
        let jpeg = img.to_ros_compressed(Codec::Jpeg { quality: 90 }).expect("encodes");
        assert_eq!(jpeg.format, "rgb8; jpeg compressed bgr8");
        assert_eq!(&jpeg.data[..2], &[0xff, 0xd8], "a JPEG file");
        let back =
            Image::from_ros_compressed(&sm::CompressedImage::from_cdr(&jpeg.to_cdr().expect("cdr")).expect("cdr"))
                .expect("decodes");
        assert_eq!((back.width, back.height, back.encoding, back.stamp), (48, 32, ImageEncoding::Rgb8, img.stamp));
        assert_eq!(back.frame_id, "camera");
        let err = back.data.iter().zip(&img.data).map(|(a, b)| (i32::from(*a) - i32::from(*b)).abs()).max();
        assert!(err.is_some_and(|e| e < 40), "JPEG error {err:?}");
        let mean = back.data.iter().zip(&img.data).map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs()).sum::<f64>()
            / img.data.len() as f64;
        assert!(mean < 3.0, "mean JPEG error {mean}");

        let png = img.to_ros_compressed(Codec::Png).expect("encodes");
        assert_eq!(png.format, "rgb8; png compressed bgr8");
        assert_eq!(Image::from_ros_compressed(&png).expect("decodes"), img, "PNG is lossless");

        let mono = Image::new(img.stamp, "camera", 4, 2, ImageEncoding::Mono8, vec![0, 30, 60, 90, 120, 150, 180, 210])
            .expect("size");
        let m = mono.to_ros_compressed(Codec::Png).expect("encodes");
        assert_eq!(m.format, "mono8; png compressed mono8");
        assert_eq!(Image::from_ros_compressed(&m).expect("decodes"), mono);
        // Another writer's bare format string, or none: the data's magic decides.
        let bare = sm::CompressedImage { format: String::new(), ..png.clone() };
        assert_eq!(Image::from_ros_compressed(&bare).expect("decodes"), img);
        let depth = Image::from_depth_m(img.stamp, "camera", 2, 1, &[1.0, 2.0]);
        assert!(depth.to_ros_compressed(Codec::Png).unwrap_err().to_string().contains("32FC1"));
    }

    #[test]
    fn a_corrupt_compressed_image_is_an_error_with_its_stamp() {
        let jpeg = picture(32, 32).to_ros_compressed(Codec::Jpeg { quality: 80 }).expect("encodes");
        let mut broken = jpeg.clone();
        broken.data.truncate(2);
        let e = Image::from_ros_compressed(&broken).expect_err("two bytes are no image").to_string();
        assert!(e.contains("1700000000.033333333") && e.contains("jpeg"), "{e}");
        // Cut or scribbled anywhere: an error or an image, never a panic.
        for cut in (0..jpeg.data.len()).step_by(7) {
            let mut m = jpeg.clone();
            m.data.truncate(cut);
            let _ = Image::from_ros_compressed(&m);
            let mut m = jpeg.clone();
            m.data[cut] ^= 0x5a;
            let _ = Image::from_ros_compressed(&m);
        }
        let junk = sm::CompressedImage { format: "gif".into(), data: vec![1, 2, 3], ..Default::default() };
        assert!(Image::from_ros_compressed(&junk).unwrap_err().to_string().contains("neither JPEG nor PNG"));
    }

    #[test]
    fn lidar_frame_roundtrips_through_cdr() {
        let frame = LidarFrame {
            stamp: Stamp(1_700_000_000_000_000_000),
            frame_id: "lidar".into(),
            points: (0..100)
                .map(|i| LidarPoint {
                    x: i as f32,
                    y: -(i as f32) * 0.5,
                    z: 0.25,
                    intensity: 42.0,
                    tag: (i % 3) as u8,
                    line: 0,
                    offset_ns: i * 10_000,
                })
                .collect(),
        };
        let msg = frame.to_pointcloud2();
        assert_eq!(msg.data.len(), 2400);
        let back = sm::PointCloud2::from_cdr(&msg.to_cdr().expect("encodes")).expect("decodes");
        assert_eq!(LidarFrame::from_pointcloud2(&back).expect("layout"), frame);
    }

    #[test]
    fn reads_a_float_time_layout_and_rebases_negative_times() {
        // x y z float32 and `time` float32 seconds relative to the stamp (the Velodyne driver's layout).
        let mut data = Vec::new();
        for (i, t) in [-0.01f32, 0.0, 0.05].iter().enumerate() {
            for v in [i as f32, 0.0, 1.0, *t] {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
        let msg = sm::PointCloud2 {
            header: header(Stamp(1_000_000_000), "velodyne"),
            height: 1,
            width: 3,
            fields: vec![
                field("x", 0, PointField::FLOAT32),
                field("y", 4, PointField::FLOAT32),
                field("z", 8, PointField::FLOAT32),
                field("time", 12, PointField::FLOAT32),
            ],
            is_bigendian: false,
            point_step: 16,
            row_step: 48,
            data,
            is_dense: true,
        };
        let f = LidarFrame::from_pointcloud2(&msg).expect("reads");
        assert_eq!(f.stamp, Stamp(990_000_000));
        assert_eq!(f.points[0].offset_ns, 0);
        assert!((i64::from(f.points[2].offset_ns) - 60_000_000).abs() < 10);
        let mut bad = msg.clone();
        bad.row_step = 10;
        assert!(matches!(LidarFrame::from_pointcloud2(&bad), Err(MsgsError::CloudSize { .. })));
        bad = msg;
        bad.fields.retain(|f| f.name != "y");
        assert!(matches!(LidarFrame::from_pointcloud2(&bad), Err(MsgsError::MissingField { field: "y" })));
    }

    #[test]
    fn imu_without_orientation_says_so() {
        let s = ImuSample {
            stamp: Stamp(5),
            frame_id: "imu".into(),
            angular_velocity: Vector3::new(0.1, 0.2, 0.3),
            linear_acceleration: Vector3::new(0.0, 0.0, 9.81),
            orientation: None,
            gyro_variance: 1e-4,
            accel_variance: 1e-3,
        };
        let msg = s.to_ros();
        assert_eq!(msg.orientation_covariance[0], -1.0);
        assert_eq!(msg.angular_velocity_covariance[4], 1e-4);
        assert_eq!(ImuSample::from_ros(&msg), s);
    }

    #[test]
    fn camera_info_roundtrips() {
        let c = CameraIntrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 601.0,
            cx: 320.0,
            cy: 240.0,
            distortion: [0.1, -0.2, 0.001, 0.002, 0.0],
        };
        let info = c.to_camera_info(Stamp(0), "camera");
        assert_eq!(CameraIntrinsics::from_camera_info(&info).expect("plumb_bob"), c);
        let mut other = info;
        other.distortion_model = "equidistant".into();
        assert!(CameraIntrinsics::from_camera_info(&other).is_err());
    }
}
