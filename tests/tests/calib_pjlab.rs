//! Real data: OpenCalib's LiDAR–camera pairs (../shared/data/pjlab_lidar2camera_*): the PCD readers (ascii and
//! binary_compressed/LZF) and the camera model against the toolbox's reference extrinsic, and the ring features of
//! one spinning-LiDAR frame. (Calibrating these pairs from a perturbed start does not reach the 0.3°/3 cm
//! yet: see the issue report.)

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

/// One frame of the spinning LiDAR: ring features (depth-discontinuity and intensity jumps along the 64 rings) are
/// found and matched, but from the reference perturbed by 2° and 5 cm the 0.3°/3 cm is NOT reached yet
/// (≈500 edge points fall into the image; the solve ends 0.5–4° off). Asserted is what holds: the rings and edges are
/// found, and no start that ends off by more than 0.3°/3 cm is reported as converged (no false convergence on real
/// data either).
#[test]
fn a_spinning_lidar_frame_gives_ring_edges_and_no_false_convergence() {
    let dir = data("pjlab_lidar2camera_auto");
    let cloud = io::read_cloud(&dir.join("calib.pcd")).expect("cloud");
    let image = io::read_image(&dir.join("calib.png")).expect("image");
    let gray = io::Gray::from_image(&image).expect("rgb");
    let cam = intrinsics(&dir, image.width, image.height);
    let reference = reference(&dir);
    // A 1920×1200 outdoor image: coarser gates, a stronger blur and higher Canny thresholds against foliage.
    let mut cfg = calib::CalibConfig::default();
    cfg.solver.thresholds_px = vec![40.0, 20.0, 10.0, 5.0, 3.0];
    cfg.solver.k_neighbors = 7;
    cfg.solver.max_line_ratio = 0.3;
    cfg.solver.max_direction_deg = 40.0;
    cfg.image.sigma_px = 2.0;
    cfg.image.canny_low = 40.0;
    cfg.image.canny_high = 100.0;
    cfg.image.min_contour_px = 40;
    let features = calib::extract_features(&cloud, &cfg, true).expect("features");
    let edges = calib::detect_image_edges(&gray, &cfg.image).expect("image edges");
    let proj = calib::solve::Projector::new(&cam);
    let in_view = features
        .edges
        .iter()
        .filter(|e| proj.project(&(reference * e.p).coords).is_some_and(|uv| proj.inside(&uv, 0.0)))
        .count();
    eprintln!(
        "{} rings: {} depth-discontinuity + {} intensity edge points ({in_view} in the image); {} image edge points",
        features.rings,
        features.geometric,
        features.intensity,
        edges.map.points.len()
    );
    assert!((32..=128).contains(&features.rings), "{} rings", features.rings);
    assert!(features.geometric > 1000 && features.intensity > 300 && in_view > 300, "too few ring edges");
    let err = |t: &Isometry3<f64>| {
        (
            t.rotation.angle_to(&reference.rotation).to_degrees(),
            (t.translation.vector - reference.translation.vector).norm(),
        )
    };
    let quiet = |_: &str, _: f64| {};
    for (k, (axis, shift)) in [
        (nalgebra::Vector3::new(1.0, -1.0, 0.5), nalgebra::Vector3::new(0.03, -0.03, 0.025)),
        (nalgebra::Vector3::new(-0.3, 0.2, 1.0), nalgebra::Vector3::new(-0.04, 0.0, 0.03)),
        (nalgebra::Vector3::new(0.1, 1.0, -0.4), nalgebra::Vector3::new(0.0, 0.045, -0.02)),
    ]
    .into_iter()
    .enumerate()
    {
        let dr = UnitQuaternion::from_scaled_axis(axis.normalize() * 2f64.to_radians());
        let init = Isometry3::from_parts(
            (reference.translation.vector + shift.normalize() * 0.05).into(),
            dr * reference.rotation,
        );
        match calib::calibrate_with_features(&features, &edges, &cam, &init, &cfg, &quiet) {
            Ok(r) => {
                let (er, et) = err(&r.t_camera_lidar);
                eprintln!(
                    "start {k}: {er:.3}° {:.1} cm, RMSE {:.3} px, {} matched, converged {} ({} of {} starts agree)",
                    et * 100.0,
                    r.rmse_px,
                    r.matched_points,
                    r.converged,
                    r.starts_agreeing,
                    r.starts
                );
                assert!(
                    !r.converged || (er <= 0.3 && et <= 0.03),
                    "start {k}: reported converged {er:.2}° {et:.3} m off"
                );
            }
            Err(e) => eprintln!("start {k}: {e}"),
        }
    }
}
