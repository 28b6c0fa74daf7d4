//! KITTI raw (synced + rectified) as calibration input: a drive's Velodyne scans (`.bin`, float32 x y z reflectance),
//! its rectified colour images (`image_02` left, `image_03` right) and the day's calibration files, read by KITTI's
//! own convention (`[u v 1]ᵀ ~ P_rect_0x · R_rect_00 · Tr_velo_to_cam · X`): the rectified cameras are pinholes
//! without distortion, and the rigid `T_camera_lidar` of camera x is `[I | K⁻¹·P_rect_0x[:,3]] · R_rect_00 ·
//! Tr_velo_to_cam`. The dataset's LiDAR–camera calibration is a reference to compare a result with (a per-day
//! estimate, not a survey), never an input to the solver; the cameras' own (intrinsics, the stereo pair's
//! rectification and baseline) is an input, as a camera model is.

use std::path::{Path, PathBuf};

use msgs::{CameraIntrinsics, Image};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::CalibError;
use crate::cloud::Cloud;
use crate::depth::{DepthFrame, DepthSource};
use crate::io::{fmt_err, read_image};

/// Reads a KITTI Velodyne scan: little-endian float32 `x y z reflectance` per point (reflectance 0–1 as KITTI
/// gives it); points with a non-finite coordinate are left out. The file has no ring field, but its points are in
/// the order the lasers were read out: laser by laser, each one revolution from behind the car (azimuth −π) round
/// to behind it again (+π). So the laser index is the count of azimuth wraps (+π → −π) before the point — the way
/// KITTI's LOAM ports find their scan lines — and HDL-64E's lasers, whose elevations at a given range are spread by
/// their offsets from the rotation axis (0.4–1.2° within one laser on the shared drive), still come apart. (A scan
/// starts mid-revolution at the camera's cut, so the first and the last laser's pieces are separate rings.)
pub fn read_velodyne_bin(path: &Path) -> Result<Cloud, CalibError> {
    let bytes = std::fs::read(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })?;
    if bytes.is_empty() || !bytes.len().is_multiple_of(16) {
        return Err(fmt_err(
            path,
            format!("{} bytes: a KITTI scan is 16 bytes a point (x y z reflectance)", bytes.len()),
        ));
    }
    let mut cloud = Cloud::default();
    let mut ring = 0u16;
    let mut last_azimuth: Option<f64> = None;
    for p in bytes.chunks_exact(16) {
        let f = |k: usize| f64::from(f32::from_le_bytes([p[4 * k], p[4 * k + 1], p[4 * k + 2], p[4 * k + 3]]));
        let (x, y) = (f(0), f(1));
        if x.is_finite() && y.is_finite() {
            let az = y.atan2(x);
            if last_azimuth.is_some_and(|a| a - az > std::f64::consts::PI) {
                ring = ring.saturating_add(1).min(crate::NO_RING - 1);
            }
            last_azimuth = Some(az);
        }
        cloud.push_with_ring(x, y, f(2), f(3), ring);
    }
    Ok(cloud)
}

/// The keys of a KITTI calibration text file (`key: v v v ...`).
fn read_keys(path: &Path) -> Result<Vec<(String, Vec<f64>)>, CalibError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })?;
    let mut out = Vec::new();
    for line in text.lines() {
        let Some((k, v)) = line.split_once(':') else { continue };
        // `calib_time: 15-Mar-2012 11:37:16` is not numbers; every matrix key is.
        if let Ok(vals) = v.split_whitespace().map(str::parse::<f64>).collect::<Result<Vec<_>, _>>() {
            out.push((k.trim().to_string(), vals));
        }
    }
    Ok(out)
}

fn key<const N: usize>(keys: &[(String, Vec<f64>)], name: &str, path: &Path) -> Result<[f64; N], CalibError> {
    let v = keys
        .iter()
        .find(|(k, _)| k == name)
        .map(|(_, v)| v)
        .ok_or_else(|| fmt_err(path, format!("no key `{name}`")))?;
    <[f64; N]>::try_from(v.as_slice()).map_err(|_| fmt_err(path, format!("`{name}` has {} values, want {N}", v.len())))
}

/// A 3×3 row-major matrix as the nearest rotation (KITTI writes them to 7 digits).
fn rotation(m: [f64; 9], name: &str, path: &Path) -> Result<UnitQuaternion<f64>, CalibError> {
    let m = Matrix3::from_row_slice(&m);
    let off = (m.transpose() * m - Matrix3::identity()).abs().max();
    if off > 1e-4 || m.determinant() < 0.0 {
        return Err(fmt_err(path, format!("`{name}` is not a rotation (‖RᵀR − I‖∞ = {off:.1e})")));
    }
    Ok(UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&m)))
}

/// One rectified colour camera of the rig.
#[derive(Debug, Clone)]
pub struct KittiCamera {
    /// 2 (left) or 3 (right).
    pub index: u8,
    /// The pinhole of `P_rect_0x` at `S_rect_0x`, no distortion (the images are rectified).
    pub intrinsics: CameraIntrinsics,
    /// The dataset's `T_camera_lidar` (Velodyne → this rectified camera).
    pub reference_t_camera_lidar: Isometry3<f64>,
}

/// A drive: its folder, its frames' names, and the day's cameras 2 and 3.
#[derive(Debug, Clone)]
pub struct KittiDrive {
    pub dir: PathBuf,
    /// Frame names (`0000000000`, ...) that have a scan, in order.
    pub frames: Vec<String>,
    pub cameras: [KittiCamera; 2],
}

impl KittiDrive {
    /// Opens a drive folder (`<date>/<date>_drive_NNNN_sync`; the calibration files are in `<date>/`) or a date
    /// folder holding exactly one drive.
    pub fn open(dir: &Path) -> Result<KittiDrive, CalibError> {
        let has_calib = |d: &Path| d.join("calib_cam_to_cam.txt").is_file();
        let drive = if has_calib(dir) {
            let drives: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(|source| CalibError::Io { path: dir.to_path_buf(), source })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("velodyne_points").is_dir())
                .collect();
            match drives.as_slice() {
                [d] => d.clone(),
                [] => return Err(fmt_err(dir, "no drive folder (with velodyne_points/) in it")),
                _ => return Err(fmt_err(dir, format!("{} drives: name one of them", drives.len()))),
            }
        } else {
            dir.to_path_buf()
        };
        let date = drive.parent().filter(|d| has_calib(d)).ok_or_else(|| {
            fmt_err(dir, "not a KITTI raw drive: calib_cam_to_cam.txt is neither in it nor in its parent")
        })?;
        let scans = drive.join("velodyne_points/data");
        let mut frames: Vec<String> = std::fs::read_dir(&scans)
            .map_err(|source| CalibError::Io { path: scans.clone(), source })?
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().to_str().and_then(|n| n.strip_suffix(".bin")).map(str::to_string))
            .collect();
        frames.sort();
        if frames.is_empty() {
            return Err(fmt_err(&scans, "no .bin scans"));
        }
        let (c2c, v2c) = (date.join("calib_cam_to_cam.txt"), date.join("calib_velo_to_cam.txt"));
        let (cam, velo) = (read_keys(&c2c)?, read_keys(&v2c)?);
        let t_cam0_velo = Isometry3::from_parts(
            Translation3::from(Vector3::from(key::<3>(&velo, "T", &v2c)?)),
            rotation(key::<9>(&velo, "R", &v2c)?, "R", &v2c)?,
        );
        let r_rect = rotation(key::<9>(&cam, "R_rect_00", &c2c)?, "R_rect_00", &c2c)?;
        let camera = |index: u8| -> Result<KittiCamera, CalibError> {
            let p = key::<12>(&cam, &format!("P_rect_0{index}"), &c2c)?;
            let s = key::<2>(&cam, &format!("S_rect_0{index}"), &c2c)?;
            let k = Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
            let k_inv = k.try_inverse().ok_or_else(|| fmt_err(&c2c, format!("P_rect_0{index}: singular K")))?;
            let t = k_inv * Vector3::new(p[3], p[7], p[11]);
            let intrinsics = CameraIntrinsics {
                width: s[0].round() as u32,
                height: s[1].round() as u32,
                fx: p[0],
                fy: p[5],
                cx: p[2],
                cy: p[6],
                distortion: [0.0; 5],
            };
            let reference =
                Translation3::from(t) * Isometry3::from_parts(Translation3::identity(), r_rect) * t_cam0_velo;
            Ok(KittiCamera { index, intrinsics, reference_t_camera_lidar: reference })
        };
        Ok(KittiDrive { dir: drive.clone(), frames, cameras: [camera(2)?, camera(3)?] })
    }

    /// Camera 2 or 3.
    pub fn camera(&self, index: u8) -> Result<&KittiCamera, CalibError> {
        self.cameras.iter().find(|c| c.index == index).ok_or_else(|| CalibError::Input {
            reason: format!("KITTI camera {index}: the colour cameras are 2 (left) and 3 (right)"),
        })
    }

    /// Frame `n` (its position in [`KittiDrive::frames`]): the scan and camera `index`'s image.
    pub fn frame(&self, n: usize, index: u8) -> Result<(Cloud, Image), CalibError> {
        self.camera(index)?;
        Ok((self.scan(n)?, self.image(n, index)?))
    }

    /// Frame `n`'s Velodyne scan.
    pub fn scan(&self, n: usize) -> Result<Cloud, CalibError> {
        read_velodyne_bin(&self.dir.join(format!("velodyne_points/data/{}.bin", self.name(n)?)))
    }

    /// Frame `n`'s rectified image from camera `index` (2 or 3).
    pub fn image(&self, n: usize, index: u8) -> Result<Image, CalibError> {
        self.camera(index)?;
        read_image(&self.dir.join(format!("image_0{index}/data/{}.png", self.name(n)?)))
    }

    /// Frame `n`'s camera depth for camera `index`: the scan's points and the rectified pair, this camera's image
    /// and the other's, with the other camera's offset along this one's x from the day's rectification
    /// (`P_rect_02`, `P_rect_03`: a stereo rig's own calibration, not the LiDAR–camera extrinsic being
    /// estimated). Refused unless the two rectified cameras share their intrinsics and rotation.
    pub fn depth_frame(&self, n: usize, index: u8) -> Result<DepthFrame, CalibError> {
        let this = self.camera(index)?;
        let other = self.camera(if index == 2 { 3 } else { 2 })?;
        let rel = other.reference_t_camera_lidar * this.reference_t_camera_lidar.inverse();
        let (a, b) = (&this.intrinsics, &other.intrinsics);
        let v = rel.translation.vector;
        // KITTI's P_rect_03 puts camera 3 2.8 mm below camera 2's row line (at 5 m a 0.4 px row shift, which the
        // 9×9 patches absorb): a few millimetres across the baseline are a rectified pair still.
        if rel.rotation.angle() > 1e-6
            || v.y.abs() > 5e-3
            || v.z.abs() > 5e-3
            || (a.fx, a.fy, a.cx, a.cy, a.width, a.height) != (b.fx, b.fy, b.cx, b.cy, b.width, b.height)
        {
            return Err(CalibError::Input {
                reason: format!(
                    "{}: cameras {} and {} are not a rectified pair (other camera at {:.4} {:.4} {:.4} m, turned \
                     {:.2e} rad; or their intrinsics differ)",
                    self.dir.display(),
                    this.index,
                    other.index,
                    v.x,
                    v.y,
                    v.z,
                    rel.rotation.angle()
                ),
            });
        }
        let left = crate::io::Gray::from_image(&self.image(n, this.index)?)?;
        let right = crate::io::Gray::from_image(&self.image(n, other.index)?)?;
        let points = self.scan(n)?.points.iter().map(|p| p.p()).collect();
        // A point at x in this camera is at x + v.x in the other: the other camera sits at −v.x along this x.
        Ok(DepthFrame::new(points, DepthSource::Stereo { left, right, baseline_m: -v.x }))
    }

    fn name(&self, n: usize) -> Result<&str, CalibError> {
        self.frames.get(n).map(String::as_str).ok_or_else(|| CalibError::Input {
            reason: format!(
                "{}: frame {n}, it has {} (0..={})",
                self.dir.display(),
                self.frames.len(),
                self.frames.len() - 1
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scan_that_is_not_whole_points_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("0.bin");
        std::fs::write(&p, [0u8; 20]).unwrap();
        let e = read_velodyne_bin(&p).unwrap_err().to_string();
        assert!(e.contains("0.bin") && e.contains("20 bytes"), "{e}");
        let mut bytes = Vec::new();
        for v in [1.0f32, 2.0, 3.0, 0.5, f32::NAN, 0.0, 0.0, 0.1] {
            bytes.extend(v.to_le_bytes());
        }
        std::fs::write(&p, bytes).unwrap();
        let c = read_velodyne_bin(&p).unwrap();
        assert_eq!(c.points.len(), 1, "the NaN point is left out");
        assert_eq!((c.points[0].z, c.points[0].intensity), (3.0, 0.5));
    }

    #[test]
    fn a_folder_that_is_not_a_drive_says_so() {
        let dir = tempfile::tempdir().unwrap();
        let e = KittiDrive::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("not a KITTI raw drive"), "{e}");
    }
}
