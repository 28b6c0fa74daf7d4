//! Sensor data as the estimators see it, independent of where it came from (robot driver, simulator, MCAP replay):
//! LiDAR frames with per-point time, images, IMU samples, joint states, and the camera model of an image.

use nalgebra::{Point3, UnitQuaternion, Vector2, Vector3};

use crate::{MsgsError, Stamp};

/// One LiDAR return in the sensor frame at the point's own time (Livox conventions).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LidarPoint {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    /// Livox reflectivity scale: 0–150 diffuse reflectance 0–100 %, 151–255 retro-reflectors.
    pub intensity: f32,
    /// Livox tag: bits 0–1 spatial confidence (0 normal, 1 high-confidence noise, 2 moderate, 3 low), bits 2–3 the
    /// same for intensity, bits 4–5 return number.
    pub tag: u8,
    /// Laser line (0 for the single-beam Mid-70).
    pub line: u8,
    /// Time of the point after the frame stamp, nanoseconds.
    pub offset_ns: u32,
}

impl LidarPoint {
    pub fn position(&self) -> Point3<f64> {
        Point3::new(f64::from(self.x), f64::from(self.y), f64::from(self.z))
    }
}

/// One LiDAR frame: points in the sensor frame, each at `stamp + offset_ns` (so the frame carries motion distortion).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LidarFrame {
    /// Time of the frame's start (points' offsets count from here).
    pub stamp: Stamp,
    pub frame_id: String,
    pub points: Vec<LidarPoint>,
}

impl LidarFrame {
    /// The absolute time of point `i`, `None` when out of range.
    pub fn point_stamp(&self, i: usize) -> Option<Stamp> {
        self.points.get(i).map(|p| self.stamp.add_nanos(i64::from(p.offset_ns)))
    }

    /// The span of point times `(first, last)`, `None` for an empty frame.
    pub fn time_span(&self) -> Option<(Stamp, Stamp)> {
        let lo = self.points.iter().map(|p| p.offset_ns).min()?;
        let hi = self.points.iter().map(|p| p.offset_ns).max()?;
        Some((self.stamp.add_nanos(i64::from(lo)), self.stamp.add_nanos(i64::from(hi))))
    }
}

/// Pixel layouts we read and write (the ROS `encoding` strings).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ImageEncoding {
    /// `rgb8`: 3 bytes a pixel.
    Rgb8,
    /// `mono8`: 1 byte a pixel.
    Mono8,
    /// `16UC1`: depth in millimetres, little-endian `u16`, 0 = no measurement.
    Depth16,
    /// `32FC1`: depth in metres, little-endian `f32`, NaN = no measurement.
    Depth32F,
}

impl ImageEncoding {
    pub fn ros_name(self) -> &'static str {
        match self {
            ImageEncoding::Rgb8 => "rgb8",
            ImageEncoding::Mono8 => "mono8",
            ImageEncoding::Depth16 => "16UC1",
            ImageEncoding::Depth32F => "32FC1",
        }
    }

    pub fn from_ros_name(name: &str) -> Option<ImageEncoding> {
        match name {
            "rgb8" => Some(ImageEncoding::Rgb8),
            "mono8" | "8UC1" => Some(ImageEncoding::Mono8),
            "16UC1" | "mono16" => Some(ImageEncoding::Depth16),
            "32FC1" => Some(ImageEncoding::Depth32F),
            _ => None,
        }
    }

    pub fn bytes_per_pixel(self) -> usize {
        match self {
            ImageEncoding::Rgb8 => 3,
            ImageEncoding::Mono8 => 1,
            ImageEncoding::Depth16 => 2,
            ImageEncoding::Depth32F => 4,
        }
    }
}

/// How colour images are kept in recordings and logs (`[recording] image_format` in sensors.toml, `log.image_format`
/// in host.toml): `sensor_msgs/CompressedImage` on `<image topic>/compressed`, or the raw `sensor_msgs/Image`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    /// Lossy, ≈20× smaller than raw for the simulated camera.
    #[default]
    Jpeg,
    /// Lossless.
    Png,
    /// `sensor_msgs/Image`, as older recordings have it.
    Raw,
}

impl ImageFormat {
    /// The codec for a `CompressedImage`, `None` for raw.
    pub fn codec(self, jpeg_quality: u8) -> Option<Codec> {
        match self {
            ImageFormat::Jpeg => Some(Codec::Jpeg { quality: jpeg_quality }),
            ImageFormat::Png => Some(Codec::Png),
            ImageFormat::Raw => None,
        }
    }
}

/// The codec of a `sensor_msgs/CompressedImage`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Codec {
    /// Quality 1..=100.
    Jpeg {
        quality: u8,
    },
    Png,
}

impl Codec {
    /// image_transport's word for it in the `format` string.
    pub fn name(self) -> &'static str {
        match self {
            Codec::Jpeg { .. } => "jpeg",
            Codec::Png => "png",
        }
    }
}

/// An image, rows top to bottom, tightly packed (`step = width * bytes_per_pixel`), little-endian pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Mid-exposure time.
    pub stamp: Stamp,
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub encoding: ImageEncoding,
    pub data: Vec<u8>,
}

impl Image {
    /// Checks that `data` has exactly `width * height` pixels of `encoding`.
    pub fn new(
        stamp: Stamp,
        frame_id: impl Into<String>,
        width: u32,
        height: u32,
        encoding: ImageEncoding,
        data: Vec<u8>,
    ) -> Result<Image, MsgsError> {
        let expected = width as usize * height as usize * encoding.bytes_per_pixel();
        if data.len() != expected {
            return Err(MsgsError::ImageSize {
                encoding: encoding.ros_name(),
                width,
                height,
                len: data.len(),
                expected,
            });
        }
        Ok(Image { stamp, frame_id: frame_id.into(), width, height, encoding, data })
    }

    /// A `32FC1` depth image from metres (NaN where there is no measurement).
    pub fn from_depth_m(stamp: Stamp, frame_id: impl Into<String>, width: u32, height: u32, depth: &[f32]) -> Image {
        let data = depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        Image { stamp, frame_id: frame_id.into(), width, height, encoding: ImageEncoding::Depth32F, data }
    }

    pub fn step(&self) -> usize {
        self.width as usize * self.encoding.bytes_per_pixel()
    }

    /// The RGB value at `(u, v)` of an `rgb8` image (mono8 gives grey), `None` outside or for depth images.
    pub fn rgb(&self, u: u32, v: u32) -> Option<[u8; 3]> {
        if u >= self.width || v >= self.height {
            return None;
        }
        let i = (v as usize * self.width as usize + u as usize) * self.encoding.bytes_per_pixel();
        match self.encoding {
            ImageEncoding::Rgb8 => Some([self.data[i], self.data[i + 1], self.data[i + 2]]),
            ImageEncoding::Mono8 => Some([self.data[i]; 3]),
            _ => None,
        }
    }

    /// Depth in metres at `(u, v)` of a depth image (`None` outside, for colour images, or with no measurement).
    pub fn depth_m(&self, u: u32, v: u32) -> Option<f32> {
        if u >= self.width || v >= self.height {
            return None;
        }
        let i = (v as usize * self.width as usize + u as usize) * self.encoding.bytes_per_pixel();
        let d = match self.encoding {
            ImageEncoding::Depth32F => {
                f32::from_le_bytes([self.data[i], self.data[i + 1], self.data[i + 2], self.data[i + 3]])
            }
            ImageEncoding::Depth16 => {
                let mm = u16::from_le_bytes([self.data[i], self.data[i + 1]]);
                if mm == 0 {
                    return None;
                }
                f32::from(mm) * 1e-3
            }
            _ => return None,
        };
        d.is_finite().then_some(d).filter(|d| *d > 0.0)
    }
}

/// One IMU sample in the IMU frame: angular velocity (rad/s) and specific force (m/s², gravity included: reads
/// +9.81 up when at rest).
#[derive(Debug, Clone, PartialEq)]
pub struct ImuSample {
    pub stamp: Stamp,
    pub frame_id: String,
    pub angular_velocity: Vector3<f64>,
    pub linear_acceleration: Vector3<f64>,
    /// The device's own attitude estimate, when it gives one.
    pub orientation: Option<UnitQuaternion<f64>>,
    /// Per-axis variances of one sample (rad²/s², m²/s⁴).
    pub gyro_variance: f64,
    pub accel_variance: f64,
}

/// Joint positions (rad), velocities (rad/s) and efforts (N·m) by name; velocity and effort may be empty.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JointStateSample {
    pub stamp: Stamp,
    pub names: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

impl JointStateSample {
    /// The position of joint `name`.
    pub fn position_of(&self, name: &str) -> Option<f64> {
        self.names.iter().position(|n| n == name).and_then(|i| self.position.get(i).copied())
    }
}

/// A pinhole camera with radial-tangential ("plumb_bob", OpenCV) distortion `[k1, k2, p1, p2, k3]`, in the optical
/// frame (z forward, x right, y down). Pixel centres are at integer coordinates, as in OpenCV and ROS.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraIntrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: [f64; 5],
}

impl CameraIntrinsics {
    /// Normalised undistorted coordinates `(x/z, y/z)` to normalised distorted ones.
    pub fn distort(&self, xy: Vector2<f64>) -> Vector2<f64> {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (x, y) = (xy.x, xy.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Inverse of [`Self::distort`] by Newton iteration; `None` where it does not converge (far outside the image).
    pub fn undistort(&self, xy_d: Vector2<f64>) -> Option<Vector2<f64>> {
        let mut xy = xy_d;
        for _ in 0..50 {
            let f = self.distort(xy) - xy_d;
            if f.norm() < 1e-14 {
                return Some(xy);
            }
            // Numerical Jacobian of the distortion (smooth, 2×2).
            let h = 1e-7;
            let jx = (self.distort(xy + Vector2::new(h, 0.0)) - self.distort(xy - Vector2::new(h, 0.0))) / (2.0 * h);
            let jy = (self.distort(xy + Vector2::new(0.0, h)) - self.distort(xy - Vector2::new(0.0, h))) / (2.0 * h);
            let j = nalgebra::Matrix2::from_columns(&[jx, jy]);
            let step = j.try_inverse()? * f;
            xy -= step;
        }
        ((self.distort(xy) - xy_d).norm() < 1e-10).then_some(xy)
    }

    /// Projects a point in the camera frame to pixel coordinates; `None` behind the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 1e-9 {
            return None;
        }
        let d = self.distort(Vector2::new(p.x / p.z, p.y / p.z));
        Some(Vector2::new(self.fx * d.x + self.cx, self.fy * d.y + self.cy))
    }

    /// The unit ray (camera frame) through pixel `(u, v)`.
    pub fn ray(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        let xy = self.undistort(Vector2::new((u - self.cx) / self.fx, (v - self.cy) / self.fy))?;
        Some(Vector3::new(xy.x, xy.y, 1.0).normalize())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> CameraIntrinsics {
        CameraIntrinsics {
            width: 640,
            height: 480,
            fx: 610.0,
            fy: 611.0,
            cx: 319.5,
            cy: 239.5,
            distortion: [-0.12, 0.05, 0.0008, -0.0005, 0.0],
        }
    }

    #[test]
    fn ray_and_projection_are_inverse_over_the_image() {
        let c = cam();
        for (u, v) in [(0.0, 0.0), (639.0, 479.0), (320.0, 10.0), (100.5, 400.25)] {
            let r = c.ray(u, v).expect("converges inside the image");
            let px = c.project(&Point3::from(r * 3.0)).expect("in front");
            assert!((px - Vector2::new(u, v)).norm() < 1e-7, "{u},{v} -> {px}");
        }
        assert!(c.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn image_size_is_checked_and_pixels_read_back() {
        assert!(Image::new(Stamp(0), "camera", 2, 2, ImageEncoding::Rgb8, vec![0; 11]).is_err());
        let img = Image::new(Stamp(0), "camera", 2, 1, ImageEncoding::Rgb8, vec![1, 2, 3, 4, 5, 6]).expect("size");
        assert_eq!(img.rgb(1, 0), Some([4, 5, 6]));
        assert_eq!(img.rgb(2, 0), None);
        let d = Image::from_depth_m(Stamp(0), "camera", 2, 1, &[1.5, f32::NAN]);
        assert_eq!(d.depth_m(0, 0), Some(1.5));
        assert_eq!(d.depth_m(1, 0), None);
    }
}
