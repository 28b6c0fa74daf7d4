//! RGB-D data sets as the field publishes them, read into `msgs` images and depth in metres:
//! - **7-Scenes** (Microsoft): `frame-XXXXXX.color.{png,jpg}`, `frame-XXXXXX.depth.png` (16-bit mm, 0 and 65535
//!   invalid), `frame-XXXXXX.pose.txt` (4×4 camera-to-world), optionally `camera-intrinsics.txt` (3×3 K; the
//!   dataset's 585/585/320/240 without it); no timestamps (the Kinect's 30 Hz is assumed). Colour and depth are not
//!   registered: the dataset gives one K for both and no extrinsic, so they are read as registered unless the
//!   caller gives the depth camera's own geometry.
//! - **TUM RGB-D** (TU Munich): `rgb.txt` and `depth.txt` (`timestamp filename`), optionally `groundtruth.txt` (TUM
//!   trajectory of the colour camera); depth 16-bit at 5000 per metre, 0 invalid, registered to the colour camera;
//!   colour and depth associated by nearest stamp within 20 ms (the dataset's `associate.py`); the intrinsics of
//!   the Freiburg sensor the folder names (`freiburg1/2/3`; the dataset's ROS default otherwise).
//!
//! Poses are `T_world_camera` (the optical frame: z forward, x right, y down), as everywhere in the project.

use std::path::{Path, PathBuf};

use msgs::{CameraIntrinsics, Image, ImageEncoding, Stamp, Trajectory};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::gs::DepthNoise;

/// Errors of a data set, naming the file and what is wrong in it.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {reason}")]
    Bad { path: PathBuf, reason: String },
}

/// Which layout a folder has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RgbdLayout {
    SevenScenes,
    Tum,
}

impl RgbdLayout {
    pub fn name(self) -> &'static str {
        match self {
            RgbdLayout::SevenScenes => "7-Scenes",
            RgbdLayout::Tum => "TUM RGB-D",
        }
    }
}

/// One frame of a sequence: its files and, where the data set has one, its pose.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdEntry {
    pub stamp: Stamp,
    pub colour: PathBuf,
    pub depth: PathBuf,
    pub t_world_camera: Option<Isometry3<f64>>,
}

/// A loaded frame: rgb8 colour and depth in metres (NaN where the file says invalid), both row-major.
#[derive(Debug, Clone)]
pub struct RgbdImages {
    pub colour: Image,
    pub depth_m: Vec<f32>,
    pub depth_width: usize,
    pub depth_height: usize,
}

/// An RGB-D sequence on disk.
#[derive(Debug, Clone)]
pub struct RgbdSequence {
    pub root: PathBuf,
    pub layout: RgbdLayout,
    /// The colour camera (with its distortion, where the data set gives one).
    pub colour: CameraIntrinsics,
    /// The depth camera as the data set documents it (7-Scenes: the same K as the colour; TUM: the colour camera,
    /// the depth being registered to it).
    pub depth: CameraIntrinsics,
    /// Depth file units per metre (7-Scenes 1000, TUM 5000).
    pub depth_units_per_m: f64,
    /// Whether the data set's depth is registered to its colour (TUM: yes; 7-Scenes: no, but with no extrinsic).
    pub registered: bool,
    /// The sensor's depth noise (both data sets: a Kinect v1).
    pub noise: DepthNoise,
    /// Whether the data set's poses are the depth camera's (7-Scenes: KinectFusion tracked the depth) rather than
    /// the colour camera's (TUM: the colour camera's optical centre). With an extrinsic between the two, a prior for
    /// the colour camera is `T_world_depth · T_depth_colour`.
    pub poses_of_depth_camera: bool,
    pub entries: Vec<RgbdEntry>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.into(), source }
}

fn bad(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Bad { path: path.into(), reason: reason.into() }
}

/// The nearest rotation to a matrix that is nearly one (7-Scenes' poses are orthonormal only to 2e-4).
fn orthonormalise(m: &Matrix3<f64>) -> Option<UnitQuaternion<f64>> {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u = u;
        u.column_mut(2).neg_mut();
        r = u * vt;
    }
    Some(UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)))
}

fn numbers(path: &Path) -> Result<Vec<f64>, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    text.split_whitespace()
        .map(|s| s.parse::<f64>().map_err(|e| bad(path, format!("`{s}`: {e}"))))
        .collect::<Result<Vec<f64>, _>>()
        .and_then(|v| if v.iter().all(|x| x.is_finite()) { Ok(v) } else { Err(bad(path, "non-finite value")) })
}

/// A 7-Scenes pose file: a 4×4 camera-to-world matrix, its rotation re-orthonormalised.
pub fn read_pose_4x4(path: &Path) -> Result<Isometry3<f64>, DatasetError> {
    let v = numbers(path)?;
    if v.len() != 16 {
        return Err(bad(path, format!("{} numbers, want the 16 of a 4×4 matrix", v.len())));
    }
    if (v[12].abs() + v[13].abs() + v[14].abs() + (v[15] - 1.0).abs()) > 1e-6 {
        return Err(bad(path, "last row is not 0 0 0 1"));
    }
    let m = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let off = (m.transpose() * m - Matrix3::identity()).abs().max();
    if off > 0.01 {
        return Err(bad(path, format!("the rotation is not orthonormal (|RᵀR − I| = {off:.3})")));
    }
    let q = orthonormalise(&m).ok_or_else(|| bad(path, "the rotation has no SVD"))?;
    Ok(Isometry3::from_parts(Translation3::new(v[3], v[7], v[11]), q))
}

/// `timestamp filename` lines (`#` comments), as TUM's `rgb.txt` and `depth.txt`.
fn read_list(path: &Path) -> Result<Vec<(f64, PathBuf)>, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let (Some(t), Some(f)) = (it.next(), it.next()) else {
            return Err(bad(path, format!("line {}: want `timestamp filename`", i + 1)));
        };
        let t: f64 = t.parse().map_err(|e| bad(path, format!("line {}: `{t}`: {e}", i + 1)))?;
        if !t.is_finite() || out.last().is_some_and(|(p, _): &(f64, PathBuf)| *p >= t) {
            return Err(bad(path, format!("line {}: time {t} is not after the previous line's", i + 1)));
        }
        out.push((t, dir.join(f)));
    }
    Ok(out)
}

/// TUM RGB-D's Freiburg intrinsics (the dataset's "Intrinsic Camera Calibration of the Kinect" page), and its ROS
/// default for a folder that names none.
fn tum_intrinsics(root: &Path) -> CameraIntrinsics {
    let name = root.to_string_lossy().to_ascii_lowercase();
    let (fx, fy, cx, cy, d) = if name.contains("freiburg1") {
        (517.3, 516.5, 318.6, 255.3, [0.2624, -0.9531, -0.0054, 0.0026, 1.1633])
    } else if name.contains("freiburg2") {
        (520.9, 521.0, 325.1, 249.7, [0.2312, -0.7849, -0.0033, -0.0001, 0.9172])
    } else if name.contains("freiburg3") {
        (535.4, 539.2, 320.1, 247.6, [0.0; 5])
    } else {
        (525.0, 525.0, 319.5, 239.5, [0.0; 5])
    };
    CameraIntrinsics { width: 640, height: 480, fx, fy, cx, cy, distortion: d }
}

impl RgbdSequence {
    /// Opens a 7-Scenes or TUM RGB-D folder (whichever it holds).
    pub fn open(root: &Path) -> Result<RgbdSequence, DatasetError> {
        if root.join("rgb.txt").is_file() && root.join("depth.txt").is_file() {
            return RgbdSequence::open_tum(root);
        }
        let rd = std::fs::read_dir(root).map_err(io(root))?;
        let mut indices: Vec<(String, PathBuf)> = Vec::new();
        for e in rd {
            let e = e.map_err(io(root))?;
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(stem) = name.strip_prefix("frame-").and_then(|n| n.strip_suffix(".depth.png")) {
                indices.push((stem.to_string(), e.path()));
            }
        }
        if indices.is_empty() {
            return Err(bad(
                root,
                "neither a TUM RGB-D folder (rgb.txt, depth.txt) nor a 7-Scenes one (frame-XXXXXX.depth.png)",
            ));
        }
        indices.sort();
        RgbdSequence::open_seven_scenes(root, indices)
    }

    fn open_seven_scenes(root: &Path, frames: Vec<(String, PathBuf)>) -> Result<RgbdSequence, DatasetError> {
        let k_path = root.join("camera-intrinsics.txt");
        let (fx, fy, cx, cy) = if k_path.is_file() {
            let k = numbers(&k_path)?;
            if k.len() != 9 || k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
                return Err(bad(&k_path, "not a 3×3 camera matrix [fx 0 cx; 0 fy cy; 0 0 1]"));
            }
            (k[0], k[4], k[2], k[5])
        } else {
            (585.0, 585.0, 320.0, 240.0)
        };
        if !(fx > 0.0 && fy > 0.0) {
            return Err(bad(&k_path, format!("focal lengths {fx}, {fy} must be > 0")));
        }
        let mut entries = Vec::with_capacity(frames.len());
        for (stem, depth) in frames {
            let colour = ["png", "jpg"]
                .iter()
                .map(|ext| root.join(format!("frame-{stem}.color.{ext}")))
                .find(|p| p.is_file())
                .ok_or_else(|| bad(&depth, format!("no frame-{stem}.color.png or .jpg beside it")))?;
            let pose_path = root.join(format!("frame-{stem}.pose.txt"));
            let t_world_camera = if pose_path.is_file() { Some(read_pose_4x4(&pose_path)?) } else { None };
            let index: i64 = stem.parse().map_err(|_| bad(&depth, format!("frame number `{stem}`")))?;
            // No timestamps in 7-Scenes: the Kinect's 30 Hz from the frame number.
            entries.push(RgbdEntry { stamp: Stamp(index * 1_000_000_000 / 30), colour, depth, t_world_camera });
        }
        let k = CameraIntrinsics { width: 640, height: 480, fx, fy, cx, cy, distortion: [0.0; 5] };
        Ok(RgbdSequence {
            root: root.into(),
            layout: RgbdLayout::SevenScenes,
            colour: k,
            depth: k,
            depth_units_per_m: 1000.0,
            registered: false,
            noise: DepthNoise::KINECT_V1,
            poses_of_depth_camera: true,
            entries,
        })
    }

    fn open_tum(root: &Path) -> Result<RgbdSequence, DatasetError> {
        let rgb = read_list(&root.join("rgb.txt"))?;
        let depth = read_list(&root.join("depth.txt"))?;
        let gt_path = root.join("groundtruth.txt");
        let truth = if gt_path.is_file() {
            let poses = super::traj::read_tum(&gt_path).map_err(|e| bad(&gt_path, e.to_string()))?;
            let mut tr = Trajectory::new("world", "camera");
            for (t, p) in poses {
                tr.push(t, p);
            }
            Some(tr)
        } else {
            None
        };
        let mut entries = Vec::new();
        for (t, colour) in rgb {
            let j = depth.partition_point(|d| d.0 < t);
            let best = [j.checked_sub(1), Some(j)]
                .into_iter()
                .flatten()
                .filter_map(|k| depth.get(k))
                .min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()));
            let Some((_, d)) = best.filter(|d| (d.0 - t).abs() <= 0.02) else { continue };
            let stamp = Stamp::from_secs_f64(t);
            let t_world_camera = truth.as_ref().and_then(|tr| tr.at(stamp));
            entries.push(RgbdEntry { stamp, colour, depth: d.clone(), t_world_camera });
        }
        if entries.is_empty() {
            return Err(bad(root, "no colour image has a depth image within 20 ms"));
        }
        Ok(RgbdSequence {
            root: root.into(),
            layout: RgbdLayout::Tum,
            colour: tum_intrinsics(root),
            depth: tum_intrinsics(root),
            depth_units_per_m: 5000.0,
            registered: true,
            noise: DepthNoise::KINECT_V1,
            poses_of_depth_camera: false,
            entries,
        })
    }

    /// The data set's camera trajectory (frames with a pose), `T_world_camera` (see [`Self::poses_of_depth_camera`]).
    pub fn trajectory(&self) -> Trajectory {
        let mut tr = Trajectory::new("world", "camera");
        for e in &self.entries {
            if let Some(p) = e.t_world_camera {
                tr.push(e.stamp, p);
            }
        }
        tr
    }

    /// Reads frame `i`: colour as rgb8, depth in metres (0 and the 16-bit maximum NaN).
    pub fn load(&self, i: usize) -> Result<RgbdImages, DatasetError> {
        let e = self.entries.get(i).ok_or_else(|| bad(&self.root, format!("no frame {i}")))?;
        let colour = image::open(&e.colour).map_err(|err| bad(&e.colour, err.to_string()))?.into_rgb8();
        let (w, h) = colour.dimensions();
        if (w, h) != (self.colour.width, self.colour.height) {
            return Err(bad(
                &e.colour,
                format!("{w}×{h}, but the camera is {}×{}", self.colour.width, self.colour.height),
            ));
        }
        let colour = Image::new(e.stamp, "camera", w, h, ImageEncoding::Rgb8, colour.into_raw())
            .map_err(|err| bad(&e.colour, err.to_string()))?;
        let depth = image::open(&e.depth).map_err(|err| bad(&e.depth, err.to_string()))?;
        if !matches!(depth.color(), image::ColorType::L16) {
            return Err(bad(&e.depth, format!("{:?}, want a 16-bit greyscale depth image", depth.color())));
        }
        let depth = depth.into_luma16();
        let (dw, dh) = depth.dimensions();
        let scale = 1.0 / self.depth_units_per_m;
        let depth_m = depth
            .into_raw()
            .into_iter()
            .map(|d| if d == 0 || d == u16::MAX { f32::NAN } else { (f64::from(d) * scale) as f32 })
            .collect();
        Ok(RgbdImages { colour, depth_m, depth_width: dw as usize, depth_height: dh as usize })
    }
}

/// A rigid transform from `x, y, z` (m) and roll, pitch, yaw (rad): a depth-to-colour extrinsic on the command line.
pub fn transform_from_xyz_rpy(v: [f64; 6]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(Vector3::new(v[0], v[1], v[2])),
        UnitQuaternion::from_euler_angles(v[3], v[4], v[5]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).expect("write");
        p
    }

    fn depth_png(path: &Path, w: u32, h: u32, v: u16) {
        let mut img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(w, h, image::Luma([v]));
        img.put_pixel(0, 0, image::Luma([0]));
        img.put_pixel(1, 0, image::Luma([u16::MAX]));
        img.save(path).expect("png");
    }

    #[test]
    fn seven_scenes_pose_files_read_as_camera_to_world() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = write(dir.path(), "a.pose.txt", "0 -1 0 0.5\n1 0 0 1.0\n0 0 1.0001 2\n0 0 0 1\n");
        let t = read_pose_4x4(&p).expect("pose");
        assert!((t.translation.vector - Vector3::new(0.5, 1.0, 2.0)).norm() < 1e-12);
        assert!((t.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-4);
        let p = write(dir.path(), "b.pose.txt", "1 0 0 0\n0 1 0 0\n0 0 1 0\n");
        assert!(read_pose_4x4(&p).unwrap_err().to_string().contains("12 numbers"));
        let p = write(dir.path(), "c.pose.txt", "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n");
        assert!(read_pose_4x4(&p).unwrap_err().to_string().contains("not orthonormal"));
        let p = write(dir.path(), "d.pose.txt", "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n");
        assert!(read_pose_4x4(&p).unwrap_err().to_string().contains("0 0 0 1"));
    }

    #[test]
    fn a_tum_folder_associates_colour_and_depth_and_reads_depth_at_5000_per_metre() {
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().join("rgbd_dataset_freiburg3_test");
        std::fs::create_dir_all(root.join("rgb")).expect("mkdir");
        std::fs::create_dir_all(root.join("depth")).expect("mkdir");
        for name in ["1.0", "1.1", "1.2"] {
            let c = image::RgbImage::from_pixel(640, 480, image::Rgb([10, 20, 30]));
            c.save(root.join(format!("rgb/{name}.png"))).expect("rgb");
        }
        depth_png(&root.join("depth/1.005.png"), 640, 480, 10_000);
        depth_png(&root.join("depth/1.15.png"), 640, 480, 10_000);
        write(&root, "rgb.txt", "# colour\n1.0 rgb/1.0.png\n1.1 rgb/1.1.png\n1.2 rgb/1.2.png\n");
        write(&root, "depth.txt", "1.005 depth/1.005.png\n1.15 depth/1.15.png\n");
        write(&root, "groundtruth.txt", "0.9 0 0 0 0 0 0 1\n1.3 0.4 0 0 0 0 0 1\n");
        let seq = RgbdSequence::open(&root).expect("opens");
        assert_eq!(seq.layout, RgbdLayout::Tum);
        // 1.1 is 50 ms from either depth: not associated.
        assert_eq!(seq.entries.len(), 1, "{:?}", seq.entries);
        assert_eq!(seq.colour.fx, 535.4, "freiburg3");
        let p = seq.entries[0].t_world_camera.expect("pose interpolated");
        assert!((p.translation.x - 0.1).abs() < 1e-9);
        let f = seq.load(0).expect("loads");
        assert_eq!((f.depth_width, f.depth_height), (640, 480));
        assert!(f.depth_m[0].is_nan() && f.depth_m[1].is_nan());
        assert_eq!(f.depth_m[2], 2.0);
        assert_eq!(f.colour.rgb(5, 5), Some([10, 20, 30]));
        write(&root, "depth.txt", "1.2 depth/1.005.png\n1.1 depth/1.15.png\n");
        let e = RgbdSequence::open(&root).unwrap_err().to_string();
        assert!(e.contains("depth.txt") && e.contains("line 2"), "{e}");
    }

    #[test]
    fn a_folder_of_neither_kind_is_refused_by_name() {
        let dir = tempfile::tempdir().expect("tmp");
        let e = RgbdSequence::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("neither a TUM RGB-D folder"), "{e}");
        // A 7-Scenes depth image without its colour image.
        depth_png(&dir.path().join("frame-000000.depth.png"), 4, 4, 1000);
        let e = RgbdSequence::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("no frame-000000.color.png or .jpg"), "{e}");
    }
}
