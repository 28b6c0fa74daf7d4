//! Files in and out: point clouds (PCD ascii / binary / binary_compressed through `pcd-rs`, PLY ascii / binary
//! little- and big-endian through `ply-rs-bw`) with x, y, z and intensity; the ROS camera_info YAML; the extrinsic YAML
//! (`T_camera_lidar: {translation, rotation: [qx, qy, qz, qw]}`); images; LiDAR and camera frames from an MCAP
//! recording. Every reader names the file and what is wrong; writers go through a temporary file and a rename, so a
//! failed run never leaves a half-written file behind.

use std::io::Write;
use std::path::{Path, PathBuf};

use msgs::ros::sensor_msgs;
use msgs::{CameraIntrinsics, Image, LidarFrame};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::CalibError;
use crate::cloud::Cloud;

pub(crate) fn fmt_err(path: &Path, reason: impl Into<String>) -> CalibError {
    CalibError::Format { path: path.to_path_buf(), reason: reason.into() }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, CalibError> {
    std::fs::read(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })
}

/// Reads a cloud by extension: `.pcd`, `.ply` or KITTI's Velodyne `.bin`.
pub fn read_cloud(path: &Path) -> Result<Cloud, CalibError> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "pcd" => parse_pcd(&read_bytes(path)?, path),
        "ply" => parse_ply(&read_bytes(path)?, path),
        "bin" => crate::kitti::read_velodyne_bin(path),
        other => Err(fmt_err(path, format!("unknown cloud extension {other:?} (want .pcd, .ply or KITTI's .bin)"))),
    }
}

// ------------------------------------------------------------------------------------------------ PCD

const INTENSITY_NAMES: [&str; 5] = ["intensity", "reflectivity", "reflectance", "scalar_intensity", "i"];
/// The laser index: `ring` (velodyne_pointcloud, Ouster, Hesai), `line` (livox_ros_driver2), `laser_id`.
const RING_NAMES: [&str; 3] = ["ring", "line", "laser_id"];

/// A ring value as the cloud keeps it (out of range or non-integer: unknown).
fn ring_of(v: f64) -> u16 {
    if v.is_finite() && v >= 0.0 && v < f64::from(crate::NO_RING) && v.fract() == 0.0 {
        v as u16
    } else {
        crate::NO_RING
    }
}

/// The first element of a PCD field as f64 (any of its types).
fn pcd_value(f: &pcd_rs::Field) -> f64 {
    use pcd_rs::Field as F;
    match f {
        F::I8(v) => v.first().map_or(f64::NAN, |x| f64::from(*x)),
        F::I16(v) => v.first().map_or(f64::NAN, |x| f64::from(*x)),
        F::I32(v) => v.first().map_or(f64::NAN, |x| f64::from(*x)),
        F::I64(v) => v.first().map_or(f64::NAN, |x| *x as f64),
        F::U8(v) => v.first().map_or(f64::NAN, |x| f64::from(*x)),
        F::U16(v) => v.first().map_or(f64::NAN, |x| f64::from(*x)),
        F::U32(v) => v.first().map_or(f64::NAN, |x| f64::from(*x)),
        F::U64(v) => v.first().map_or(f64::NAN, |x| *x as f64),
        F::F32(v) => v.first().map_or(f64::NAN, |x| f64::from(*x)),
        F::F64(v) => v.first().copied().unwrap_or(f64::NAN),
    }
}

/// Parses a PCD file (v0.5–0.7): DATA ascii, binary or binary_compressed (`pcd-rs` reads them; points with a
/// non-finite coordinate are left out).
pub fn parse_pcd(bytes: &[u8], path: &Path) -> Result<Cloud, CalibError> {
    let reader = pcd_rs::DynReader::from_bytes(bytes).map_err(|e| fmt_err(path, format!("PCD header: {e}")))?;
    let names: Vec<String> = reader.meta().field_defs.fields.iter().map(|f| f.name.clone()).collect();
    let find = |want: &[&str]| names.iter().position(|n| want.iter().any(|w| n.eq_ignore_ascii_case(w)));
    let (ix, iy, iz) = match (find(&["x"]), find(&["y"]), find(&["z"])) {
        (Some(a), Some(b), Some(c)) => (a, b, c),
        _ => return Err(fmt_err(path, format!("needs fields x, y, z; has {names:?}"))),
    };
    let ii = find(&INTENSITY_NAMES);
    let ir = find(&RING_NAMES);
    let (expected, data_kind) = (reader.meta().num_points, reader.meta().data);
    let mut cloud = Cloud::default();
    let mut read = 0u64;
    for rec in reader {
        let rec = rec.map_err(|e| {
            fmt_err(path, format!("{:?} data ends or is bad at point {read} of {expected}: {e}", data_kind))
        })?;
        let v = |k: usize| rec.0.get(k).map_or(f64::NAN, pcd_value);
        let ring = ir.map_or(crate::NO_RING, |k| ring_of(v(k)));
        cloud.push_with_ring(v(ix), v(iy), v(iz), ii.map(v).unwrap_or(0.0), ring);
        read += 1;
    }
    if read < expected {
        return Err(fmt_err(path, format!("{read} points of data, the header says {expected}")));
    }
    Ok(cloud)
}

// ------------------------------------------------------------------------------------------------ PLY

/// A PLY vertex as the cloud needs it: x, y, z and the first intensity-like property, any scalar type.
#[derive(Debug, Clone, Copy)]
struct PlyVertex {
    xyz: [f64; 3],
    seen: u8,
    intensity: f64,
    ring: u16,
}

impl ply_rs_bw::ply::PropertyAccess for PlyVertex {
    fn new() -> Self {
        PlyVertex { xyz: [f64::NAN; 3], seen: 0, intensity: 0.0, ring: crate::NO_RING }
    }

    fn set_property(&mut self, name: &str, p: ply_rs_bw::ply::Property) -> ply_rs_bw::ply::PropertyAccessResult {
        use ply_rs_bw::ply::PropertyAccessResult::{Ignored, Set};
        let v = match p {
            ply_rs_bw::ply::Property::Double(d) => d,
            other => match other.to_f32_lossy() {
                Some(v) => f64::from(v),
                None => return Ignored,
            },
        };
        let axis = ["x", "y", "z"].iter().position(|a| name.eq_ignore_ascii_case(a));
        match axis {
            Some(k) => {
                self.xyz[k] = v;
                self.seen |= 1 << k;
                Set
            }
            None if INTENSITY_NAMES.iter().any(|n| name.eq_ignore_ascii_case(n)) => {
                self.intensity = v;
                Set
            }
            None if RING_NAMES.iter().any(|n| name.eq_ignore_ascii_case(n)) => {
                self.ring = ring_of(v);
                Set
            }
            None => Ignored,
        }
    }
}

/// Parses a PLY file's `vertex` element (ascii, binary little- or big-endian; `ply-rs-bw` reads them).
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<Cloud, CalibError> {
    let parser = ply_rs_bw::parser::Parser::<PlyVertex>::new();
    let mut reader = std::io::BufReader::new(bytes);
    let ply = parser.read_ply(&mut reader).map_err(|e| fmt_err(path, format!("not a readable PLY: {e}")))?;
    let vertices = ply.payload.get("vertex").ok_or_else(|| fmt_err(path, "no `vertex` element"))?;
    if let Some(n) = vertices.iter().position(|v| v.seen != 0b111) {
        return Err(fmt_err(path, format!("vertex {n}: needs x, y, z")));
    }
    let mut cloud = Cloud::default();
    for v in vertices {
        cloud.push_with_ring(v.xyz[0], v.xyz[1], v.xyz[2], v.intensity, v.ring);
    }
    Ok(cloud)
}

/// Writes a binary PCD (x y z intensity) atomically — for tests, tools and debugging.
pub fn write_pcd_binary(path: &Path, cloud: &Cloud) -> Result<(), CalibError> {
    let n = cloud.points.len();
    let mut out = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\n\
         HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    .into_bytes();
    for p in &cloud.points {
        for v in [p.x, p.y, p.z, p.intensity] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    write_atomic(path, &out)
}

// ------------------------------------------------------------------------------------------------ YAML files

#[derive(Debug, Deserialize)]
struct YamlMatrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

#[derive(Debug, Deserialize)]
struct CameraInfoYaml {
    image_width: u32,
    image_height: u32,
    camera_matrix: YamlMatrix,
    #[serde(default)]
    distortion_model: Option<String>,
    distortion_coefficients: YamlMatrix,
}

/// Reads a ROS camera_info YAML (`image_width`, `image_height`, `camera_matrix`, `distortion_model: plumb_bob`,
/// `distortion_coefficients`). Other keys (`camera_name`, `rectification_matrix`, `projection_matrix`) are ignored.
pub fn read_camera_yaml(path: &Path) -> Result<CameraIntrinsics, CalibError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })?;
    parse_camera_yaml(&text, path)
}

pub fn parse_camera_yaml(text: &str, path: &Path) -> Result<CameraIntrinsics, CalibError> {
    let y: CameraInfoYaml = serde_yaml::from_str(text).map_err(|e| fmt_err(path, e.to_string()))?;
    let k = &y.camera_matrix;
    if k.rows != 3 || k.cols != 3 || k.data.len() != 9 {
        return Err(fmt_err(
            path,
            format!("camera_matrix: {}×{} with {} values, want 3×3", k.rows, k.cols, k.data.len()),
        ));
    }
    let model = y.distortion_model.as_deref().unwrap_or("plumb_bob");
    if model != "plumb_bob" && model != "rational_polynomial" {
        return Err(fmt_err(path, format!("distortion_model: {model:?}, want plumb_bob")));
    }
    let d = &y.distortion_coefficients.data;
    if d.len() < 4 || d.len() > 8 || (d.len() > 5 && d[5..].iter().any(|v| *v != 0.0)) {
        return Err(fmt_err(path, format!("distortion_coefficients: {d:?}, want k1 k2 p1 p2 [k3]")));
    }
    let mut dist = [0.0; 5];
    for (s, v) in dist.iter_mut().zip(d) {
        *s = *v;
    }
    let c = CameraIntrinsics {
        width: y.image_width,
        height: y.image_height,
        fx: k.data[0],
        fy: k.data[4],
        cx: k.data[2],
        cy: k.data[5],
        distortion: dist,
    };
    if !(c.fx > 0.0 && c.fy > 0.0 && c.width > 0 && c.height > 0) || dist.iter().any(|v| !v.is_finite()) {
        return Err(fmt_err(path, format!("fx {} fy {} size {}×{}: not a camera", c.fx, c.fy, c.width, c.height)));
    }
    Ok(c)
}

/// The camera_info YAML text of `c`.
pub fn camera_yaml(c: &CameraIntrinsics, name: &str) -> String {
    let d = c.distortion;
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: {name}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [{}, 0.0, {}, 0.0, {}, {}, 0.0, 0.0, 1.0]\n\
         distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [{}, {}, {}, {}, {}]\n\
         rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\n\
         projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}, 0.0, {}, 0.0, 0.0, {}, {}, 0.0, 0.0, 0.0, 1.0, 0.0]\n",
        c.width, c.height, c.fx, c.cx, c.fy, c.cy, d[0], d[1], d[2], d[3], d[4], c.fx, c.cx, c.fy, c.cy
    )
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TransformYaml {
    translation: [f64; 3],
    /// qx, qy, qz, qw.
    rotation: [f64; 4],
}

#[derive(Debug, Deserialize)]
struct ExtrinsicFile {
    #[serde(rename = "T_camera_lidar")]
    t_camera_lidar: TransformYaml,
}

/// Reads `T_camera_lidar: {translation: [x, y, z], rotation: [qx, qy, qz, qw]}`.
pub fn read_extrinsic(path: &Path) -> Result<Isometry3<f64>, CalibError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })?;
    parse_extrinsic(&text, path)
}

pub fn parse_extrinsic(text: &str, path: &Path) -> Result<Isometry3<f64>, CalibError> {
    let f: ExtrinsicFile = serde_yaml::from_str(text).map_err(|e| fmt_err(path, e.to_string()))?;
    let t = f.t_camera_lidar.translation;
    let [qx, qy, qz, qw] = f.t_camera_lidar.rotation;
    let q = Quaternion::new(qw, qx, qy, qz);
    if t.iter().chain(&[qx, qy, qz, qw]).any(|v| !v.is_finite()) || (q.norm() - 1.0).abs() > 1e-3 {
        return Err(fmt_err(
            path,
            format!(
                "T_camera_lidar: translation {t:?}, rotation {:?} must be finite with a unit quaternion",
                [qx, qy, qz, qw]
            ),
        ));
    }
    Ok(Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_quaternion(q)))
}

/// The extrinsic YAML text; `comment` lines go first, prefixed with `#`.
pub fn extrinsic_yaml(t: &Isometry3<f64>, comment: &str) -> String {
    let q = t.rotation.quaternion();
    let v = t.translation.vector;
    let mut s = String::new();
    for l in comment.lines() {
        s.push_str("# ");
        s.push_str(l);
        s.push('\n');
    }
    s.push_str(&format!(
        "T_camera_lidar:\n  translation: [{:.9}, {:.9}, {:.9}]\n  rotation: [{:.12}, {:.12}, {:.12}, {:.12}]\n",
        v.x, v.y, v.z, q.i, q.j, q.k, q.w
    ));
    s
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CalibError> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    let tmp: PathBuf = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let io = |source| CalibError::Io { path: path.to_path_buf(), source };
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res.map_err(io)
}

// ------------------------------------------------------------------------------------------------ images

/// An 8-bit grey image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Gray {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Gray {
    /// Luma (Rec. 601) of an `rgb8` or `mono8` image.
    pub fn from_image(img: &Image) -> Result<Gray, CalibError> {
        let (w, h) = (img.width as usize, img.height as usize);
        let data = match img.encoding {
            msgs::ImageEncoding::Rgb8 => img
                .data
                .chunks_exact(3)
                .map(|c| ((299 * c[0] as u32 + 587 * c[1] as u32 + 114 * c[2] as u32 + 500) / 1000) as u8)
                .collect(),
            msgs::ImageEncoding::Mono8 => img.data.clone(),
            other => {
                return Err(CalibError::Input {
                    reason: format!("image encoding {} is not colour or grey", other.ros_name()),
                });
            }
        };
        Ok(Gray { width: w, height: h, data })
    }
}

/// Reads a PNG or JPEG as an `rgb8` [`Image`].
pub fn read_image(path: &Path) -> Result<Image, CalibError> {
    let img = image::open(path).map_err(|e| fmt_err(path, e.to_string()))?.to_rgb8();
    let (w, h) = img.dimensions();
    Image::new(msgs::Stamp::ZERO, msgs::frames::CAMERA, w, h, msgs::ImageEncoding::Rgb8, img.into_raw())
        .map_err(|e| fmt_err(path, e.to_string()))
}

// ------------------------------------------------------------------------------------------------ MCAP

/// LiDAR frames, camera images and the camera model of a recording (the simulator's and a robot's topics).
#[derive(Debug, Default)]
pub struct BagData {
    pub lidar: Vec<LidarFrame>,
    pub images: Vec<Image>,
    pub intrinsics: Option<CameraIntrinsics>,
}

/// Reads the first `max_lidar_frames` full LiDAR frames — on `/livox/lidar`, else an older recording's
/// `/lidar/points` ([`msgs::topics::LIDAR_FULL_FRAMES`]) — the colour images (`/camera/image_raw/compressed`, else
/// `/camera/image_raw`) and `/camera/camera_info`. A cut recording (a killed run's `.part`) is read up to its damage.
pub fn read_bag(path: &Path, max_lidar_frames: usize, max_images: usize) -> Result<BagData, CalibError> {
    let rec = msgs::Recording::open(path).map_err(|e| fmt_err(path, e.to_string()))?;
    let mut out = BagData::default();
    let lidar = rec.full_lidar_topic().map(|t| t.name);
    let image = rec.colour_topic();
    let info = msgs::topics::CAMERA_INFO.name;
    let wanted: Vec<&str> = lidar.into_iter().chain(image).chain([info]).collect();
    for m in rec.messages_on(&wanted).map_err(|e| fmt_err(path, e.to_string()))? {
        let t = m.topic.as_str();
        if Some(t) == lidar && out.lidar.len() < max_lidar_frames {
            let pc: sensor_msgs::PointCloud2 = m.decode().map_err(|e| fmt_err(path, e.to_string()))?;
            out.lidar.push(LidarFrame::from_pointcloud2(&pc).map_err(|e| fmt_err(path, e.to_string()))?);
        } else if Some(t) == image && out.images.len() < max_images {
            out.images.push(m.decode_image().map_err(|e| fmt_err(path, e.to_string()))?);
        } else if t == info && out.intrinsics.is_none() {
            let ci: sensor_msgs::CameraInfo = m.decode().map_err(|e| fmt_err(path, e.to_string()))?;
            out.intrinsics = Some(CameraIntrinsics::from_camera_info(&ci).map_err(|e| fmt_err(path, e.to_string()))?);
        }
        let lidar_done = lidar.is_none() || out.lidar.len() >= max_lidar_frames;
        if lidar_done && out.images.len() >= max_images && out.intrinsics.is_some() {
            break;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tiny LZF compressor (literals and greedy back references) to write a binary_compressed PCD.
    fn lzf_compress(input: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut lit: Vec<u8> = Vec::new();
        let flush = |lit: &mut Vec<u8>, out: &mut Vec<u8>| {
            for chunk in lit.chunks(32) {
                out.push((chunk.len() - 1) as u8);
                out.extend_from_slice(chunk);
            }
            lit.clear();
        };
        let mut i = 0;
        while i < input.len() {
            let mut best = (0usize, 0usize);
            for back in 1..=i.min(8191) {
                let mut l = 0;
                while i + l < input.len() && l < 264 && input[i + l - back] == input[i + l] {
                    l += 1;
                }
                if l > best.1 {
                    best = (back, l);
                }
            }
            if best.1 >= 3 {
                flush(&mut lit, &mut out);
                let (back, len) = (best.0 - 1, best.1 - 2);
                if len < 7 {
                    out.push(((len << 5) | (back >> 8)) as u8);
                } else {
                    out.push(((7 << 5) | (back >> 8)) as u8);
                    out.push((len - 7) as u8);
                }
                out.push((back & 0xff) as u8);
                i += best.1;
            } else {
                lit.push(input[i]);
                i += 1;
            }
        }
        flush(&mut lit, &mut out);
        out
    }

    #[test]
    fn pcd_binary_compressed_matches_ascii() {
        let pts = [[1.0f32, 2.0, 3.0, 10.0], [-1.5, 0.25, 4.0, 200.0], [f32::NAN, 0.0, 0.0, 1.0]];
        let header = |data: &str| {
            format!(
                "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n\
                 WIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA {data}\n"
            )
        };
        let mut ascii = header("ascii");
        for p in &pts {
            ascii.push_str(&format!("{} {} {} {} 7\n", p[0], p[1], p[2], p[3]));
        }
        let a = parse_pcd(ascii.as_bytes(), Path::new("a.pcd")).unwrap();
        let mut soa = Vec::new();
        for k in 0..4 {
            for p in &pts {
                soa.extend_from_slice(&p[k].to_le_bytes());
            }
        }
        for _ in &pts {
            soa.extend_from_slice(&7u16.to_le_bytes());
        }
        let comp = lzf_compress(&soa);
        let mut bin = header("binary_compressed").into_bytes();
        bin.extend_from_slice(&(comp.len() as u32).to_le_bytes());
        bin.extend_from_slice(&(soa.len() as u32).to_le_bytes());
        bin.extend_from_slice(&comp);
        let b = parse_pcd(&bin, Path::new("b.pcd")).unwrap();
        assert_eq!(a.points.len(), 2, "the NaN point is dropped");
        assert_eq!(a.points, b.points);
        assert_eq!(b.points[1].intensity, 200.0);
        assert!(b.has_rings() && b.points[1].ring == 7, "the `ring` field is kept");
        let e = parse_pcd(header("binary").as_bytes(), Path::new("c.pcd")).unwrap_err().to_string();
        assert!(e.contains("c.pcd") && e.contains("Binary data ends or is bad at point 0 of 3"), "{e}");
    }

    #[test]
    fn ply_ascii_and_binary() {
        let hdr = |f: &str| {
            format!(
                "ply\nformat {f} 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar intensity\nend_header\n"
            )
        };
        let a = format!("{}1 2 3 40\n4 5 6 50\n", hdr("ascii"));
        let ca = parse_ply(a.as_bytes(), Path::new("a.ply")).unwrap();
        let mut b = hdr("binary_little_endian").into_bytes();
        for (p, i) in [([1f32, 2., 3.], 40u8), ([4., 5., 6.], 50)] {
            for v in p {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.push(i);
        }
        let cb = parse_ply(&b, Path::new("b.ply")).unwrap();
        assert_eq!(ca.points, cb.points);
        let mut be = hdr("binary_big_endian").into_bytes();
        for (p, i) in [([1f32, 2., 3.], 40u8), ([4., 5., 6.], 50)] {
            for v in p {
                be.extend_from_slice(&v.to_be_bytes());
            }
            be.push(i);
        }
        assert_eq!(parse_ply(&be, Path::new("be.ply")).unwrap().points, ca.points);
        let e = parse_ply(
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
            Path::new("x.ply"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("x.ply") && e.contains("needs x, y, z"), "{e}");
        assert_eq!(cb.points[1].intensity, 50.0);
    }

    #[test]
    fn yaml_files_round_trip() {
        let c = CameraIntrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 601.0,
            cx: 320.0,
            cy: 240.0,
            distortion: [-0.1, 0.02, 0.001, -0.002, 0.0],
        };
        assert_eq!(parse_camera_yaml(&camera_yaml(&c, "cam"), Path::new("c.yaml")).unwrap(), c);
        let t = Isometry3::new(nalgebra::Vector3::new(0.1, -0.2, 0.3), nalgebra::Vector3::new(0.3, -0.1, 1.2));
        let back = parse_extrinsic(&extrinsic_yaml(&t, "test"), Path::new("t.yaml")).unwrap();
        assert!((back.to_homogeneous() - t.to_homogeneous()).norm() < 1e-8);
        let e =
            parse_extrinsic("T_camera_lidar: {translation: [0, 0, 0], rotation: [0, 0, 0, 2]}", Path::new("t.yaml"))
                .unwrap_err()
                .to_string();
        assert!(e.contains("unit quaternion"), "{e}");
    }

    /// A recording with full frames on `lidar` (and, like an older run log, a downsampled copy on `/lidar/points`
    /// when `with_preview`), one frame of `n` points every 0.1 s.
    fn bag(path: &Path, lidar: &str, with_preview: bool) {
        use msgs::{McapWriter, Stamp, topics};
        let mut w = McapWriter::create(path).expect("create");
        let full = w.add_topic::<sensor_msgs::PointCloud2>(lidar, topics::LIDAR.qos).expect("topic");
        let preview = w.add(topics::LIDAR_LEGACY).expect("topic");
        for k in 0..5i64 {
            let t = Stamp(1_000_000_000 + k * 100_000_000);
            let point = |i: usize| msgs::LidarPoint { x: 1.0 + i as f32, offset_ns: i as u32, ..Default::default() };
            let f = LidarFrame { stamp: t, frame_id: msgs::frames::LIDAR.into(), points: (0..10).map(point).collect() };
            w.write(full, t, &f.to_pointcloud2()).expect("write");
            if with_preview {
                let down = LidarFrame { points: f.points.iter().step_by(5).copied().collect(), ..f.clone() };
                w.write(preview, t, &down.to_pointcloud2()).expect("write");
            }
        }
        w.finish().expect("finish");
    }

    #[test]
    fn read_bag_takes_the_full_frames_and_reads_a_cut_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let run_log = dir.path().join("run.mcap");
        bag(&run_log, msgs::topics::LIDAR.name, true);
        let d = read_bag(&run_log, 3, 0).expect("reads");
        assert_eq!(d.lidar.len(), 3);
        assert!(d.lidar.iter().all(|f| f.points.len() == 10), "the full frames, not the downsampled copy");
        let old = dir.path().join("old.mcap");
        bag(&old, msgs::topics::LIDAR_LEGACY.name, false);
        assert_eq!(read_bag(&old, 10, 0).expect("reads").lidar.len(), 5, "an older recording's /lidar/points");
        let bytes = std::fs::read(&run_log).expect("read");
        let cut = dir.path().join("run.mcap.part");
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).expect("write");
        assert!(read_bag(&cut, 10, 0).is_ok(), "a cut file reads up to its damage");
        std::fs::write(&cut, b"no mcap here").expect("write");
        let e = read_bag(&cut, 10, 0).expect_err("not MCAP").to_string();
        assert!(e.contains("run.mcap.part") && e.contains("not an MCAP file"), "{e}");
    }

    /// The colour images of a recording in either form: raw `/camera/image_raw` (older recordings) or
    /// `/camera/image_raw/compressed`; a corrupt one is an error naming the file and the topic.
    #[test]
    fn read_bag_reads_raw_and_compressed_images() {
        use msgs::{Codec, ImageEncoding, McapWriter, Stamp, topics};
        let dir = tempfile::tempdir().expect("tempdir");
        let img = Image::new(Stamp(5), "camera", 8, 4, ImageEncoding::Rgb8, (0..96).collect()).expect("size");
        let write = |name: &str, codec: Option<Codec>, corrupt: bool| {
            let path = dir.path().join(name);
            let mut w = McapWriter::create(&path).expect("create");
            let (raw, comp) =
                (w.add(topics::CAMERA_IMAGE).expect("t"), w.add(topics::CAMERA_IMAGE_COMPRESSED).expect("t"));
            for _ in 0..2 {
                match codec {
                    None => w.write(raw, img.stamp, &img.to_ros()).expect("write"),
                    Some(c) => {
                        let mut m = img.to_ros_compressed(c).expect("encodes");
                        if corrupt {
                            m.data.truncate(10);
                        }
                        w.write(comp, img.stamp, &m).expect("write")
                    }
                }
            }
            w.finish().expect("finish");
            path
        };
        let raw = read_bag(&write("raw.mcap", None, false), 0, 10).expect("reads").images;
        let png = read_bag(&write("png.mcap", Some(Codec::Png), false), 0, 10).expect("reads").images;
        assert_eq!(raw.len(), 2);
        assert_eq!(raw, png);
        let e = read_bag(&write("bad.mcap", Some(Codec::Jpeg { quality: 90 }), true), 0, 10).expect_err("corrupt");
        let e = e.to_string();
        assert!(e.contains("bad.mcap") && e.contains(topics::CAMERA_IMAGE_COMPRESSED.name), "{e}");
    }
}
