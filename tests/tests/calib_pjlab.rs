//! Real data: OpenCalib's LiDAR–camera pairs (../shared/data/pjlab_lidar2camera_*): the PCD readers (ascii and
//! binary_compressed/LZF) and the camera model against the toolbox's reference extrinsic. (Calibrating these pairs
//! from a perturbed start does not work yet: see the issue report.)

use std::path::{Path, PathBuf};

use calib::io;
use msgs::CameraIntrinsics;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("json file")).expect("json")
}

fn data(name: &str) -> PathBuf {
    humanoid_tests::shared_dir().join("data").join(name)
}

/// The toolbox's camera JSON as our camera model (the image's own size).
pub fn intrinsics(dir: &Path, width: u32, height: u32) -> CameraIntrinsics {
    let j = json(&dir.join("center_camera-intrinsic.json"));
    let p = &j["center_camera-intrinsic"]["param"];
    let k = &p["cam_K"]["data"];
    let d: Vec<f64> =
        p["cam_dist"]["data"][0].as_array().expect("dist").iter().map(|v| v.as_f64().expect("f64")).collect();
    let mut dist = [0.0; 5];
    for (s, v) in dist.iter_mut().zip(&d) {
        *s = *v;
    }
    let f = |r: usize, c: usize| k[r][c].as_f64().expect("K");
    CameraIntrinsics { width, height, fx: f(0, 0), fy: f(1, 1), cx: f(0, 2), cy: f(1, 2), distortion: dist }
}

pub fn reference(dir: &Path) -> Isometry3<f64> {
    let j = json(&dir.join("top_center_lidar-to-center_camera-extrinsic.json"));
    let m = &j["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"];
    let f = |r: usize, c: usize| m[r][c].as_f64().expect("T");
    let r = Matrix3::new(f(0, 0), f(0, 1), f(0, 2), f(1, 0), f(1, 1), f(1, 2), f(2, 0), f(2, 1), f(2, 2));
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Isometry3::from_parts(Translation3::new(f(0, 3), f(1, 3), f(2, 3)), rot)
}

#[test]
fn real_clouds_read_in_every_pcd_encoding() {
    // binary_compressed (LZF) and ascii PCDs of the toolbox, against their headers and the projection of the
    // reference extrinsic (about an eighth of a spinning LiDAR's points fall into the front camera).
    for (name, file, header_points) in
        [("pjlab_lidar2camera_auto", "calib.pcd", 85_546usize), ("pjlab_lidar2camera_manual", "0.pcd", 78_238)]
    {
        let dir = data(name);
        let cloud = io::read_cloud(&dir.join(file)).expect("cloud");
        assert!(cloud.len() <= header_points && cloud.len() > header_points * 9 / 10, "{name}: {}", cloud.len());
        let image =
            io::read_image(&dir.join(if name.ends_with("auto") { "calib.png" } else { "0.png" })).expect("image");
        let cam = intrinsics(&dir, image.width, image.height);
        let proj = calib::solve::Projector::new(&cam);
        let t = reference(&dir);
        let n = cloud
            .points
            .iter()
            .filter(|p| proj.project(&(t * p.p()).coords).is_some_and(|uv| proj.inside(&uv, 0.0)))
            .count();
        let imax = cloud.points.iter().map(|p| p.intensity).fold(0f32, f32::max);
        eprintln!("{name}: {} points, {n} in the image, intensity up to {imax}", cloud.len());
        assert!(n > cloud.len() / 20 && imax > 10.0, "{name}: {n} points in view");
    }
}
