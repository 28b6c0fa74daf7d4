//! `humanoid calib lidar-camera` end to end on a synthetic scene (the simulator's LiDAR and camera with the true
//! extrinsic), and its refusals: bad inputs give a clear error and never touch the output file.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use calib::Cloud;
use calib::io;
use hil_sim::sensors::{HeadCamera, Mid70, MotionSource, Scene, SensorsConfig, World};
use kinematics::JointVector;
use msgs::Stamp;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

mod plots;

struct Standing(Isometry3<f64>);
impl MotionSource for Standing {
    fn t_world_base(&self, _t: f64) -> Isometry3<f64> {
        self.0
    }
    fn joints(&self, _t: f64) -> JointVector {
        JointVector::ZERO
    }
}

struct Files {
    _dir: tempfile::TempDir,
    root: PathBuf,
    truth: Isometry3<f64>,
}

/// The calibration corner seen for 5 s by the standing robot: cloud.pcd, image.png, cam.yaml, init.yaml (the truth
/// turned by 2° and moved by 5 cm), truth.yaml.
fn files() -> &'static Files {
    static F: OnceLock<Files> = OnceLock::new();
    F.get_or_init(|| {
        let ws = humanoid_tests::workspace_root();
        let world = World::load(&ws.join("config/worlds/calib_corner.toml")).expect("world");
        let scene = Scene::new(&world);
        let model = kinematics::default_model().expect("model");
        let mut cfg = SensorsConfig::default();
        cfg.camera.supersample = 2;
        let foot = model.t_base_foot(kinematics::Side::Left, &JointVector::ZERO);
        let base =
            Isometry3::from_parts(Translation3::new(0.0, 0.0, -foot.translation.vector.z), UnitQuaternion::identity());
        let lidar = Mid70::new(&cfg.lidar).expect("lidar");
        let frames: Vec<msgs::LidarFrame> = (0..50)
            .map(|k| lidar.scan(k, Stamp(0), &scene, &world, &Standing(base), &model.t_base_lidar(), 7))
            .collect();
        let cloud = Cloud::from_static_frames(&frames);
        let cam = HeadCamera::new(&cfg.camera, &cfg.depth).expect("camera");
        let f = cam.render(&scene, &world, &(base * model.t_base_camera(0.0, 0.0)), 0, 11, false);
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().to_path_buf();
        io::write_pcd_binary(&root.join("cloud.pcd"), &cloud).expect("pcd");
        let c = cam.intrinsics();
        image::RgbImage::from_raw(c.width, c.height, f.rgb).expect("size").save(root.join("image.png")).expect("png");
        std::fs::write(root.join("cam.yaml"), io::camera_yaml(c, "head_camera")).expect("yaml");
        let truth = model.t_camera_lidar(0.0, 0.0);
        let dr = UnitQuaternion::from_scaled_axis(Vector3::new(1.0, -1.0, 0.5).normalize() * 2f64.to_radians());
        let init = Isometry3::from_parts(
            (truth.translation.vector + Vector3::new(0.03, -0.03, 0.025)).into(),
            dr * truth.rotation,
        );
        std::fs::write(root.join("init.yaml"), io::extrinsic_yaml(&init, "perturbed")).expect("init");
        // A cloud with no planes: points scattered in a ball.
        let mut noise = Cloud::default();
        let mut s = 12345u64;
        for _ in 0..20_000 {
            let mut r = || {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            };
            noise.push_checked(3.0 + 4.0 * r(), 4.0 * r(), 4.0 * r(), 50.0);
        }
        io::write_pcd_binary(&root.join("noise.pcd"), &noise).expect("pcd");
        image::GrayImage::from_pixel(c.width, c.height, image::Luma([128])).save(root.join("blank.png")).expect("png");
        // An initial guess looking backwards: T_camera_lidar turned by 180° about the camera's y axis.
        let back = Isometry3::from_parts(
            truth.translation,
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI) * truth.rotation,
        );
        std::fs::write(root.join("backwards.yaml"), io::extrinsic_yaml(&back, "wrong")).expect("yaml");
        Files { _dir: dir, root, truth }
    })
}

fn humanoid(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .current_dir(humanoid_tests::workspace_root())
        .args(args)
        .output()
        .expect("humanoid runs")
}

fn p(f: &Files, name: &str) -> String {
    f.root.join(name).to_string_lossy().into_owned()
}

#[test]
fn calibrates_a_synthetic_scene_and_writes_yaml_json_and_overlay() {
    let f = files();
    let out = f.root.join("T_new.yaml");
    let ov = f.root.join("overlay.png");
    let o = humanoid(&[
        "calib",
        "lidar-camera",
        "--cloud",
        &p(f, "cloud.pcd"),
        "--image",
        &p(f, "image.png"),
        "--intrinsics",
        &p(f, "cam.yaml"),
        "--init",
        &p(f, "init.yaml"),
        "--out",
        &out.to_string_lossy(),
        "--json",
        "--overlay",
        &ov.to_string_lossy(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}\n{stdout}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    eprintln!("{j}");
    assert_eq!(j["converged"], true);
    // A Mid-70 scene has no rings: point-to-line matching, all six DOF.
    assert_eq!(j["method"], "edges");
    assert_eq!(j["translation_estimated"], true);
    for key in ["reprojection_rmse_px", "matched_points", "rotation_change_deg", "translation_change_m", "seconds"] {
        assert!(j[key].is_number(), "{key} missing in {j}");
    }
    assert!(j["uncertainty"]["rotation_deg"][0].as_f64().is_some_and(|s| s > 0.0 && s < 0.05), "{j}");
    // The change undoes the perturbation (2°, 4.9 cm).
    let rc = j["rotation_change_deg"].as_f64().unwrap_or(0.0);
    assert!((rc - 2.0).abs() < 0.1, "{rc}");
    let t = io::read_extrinsic(&out).expect("output parses");
    let (er, et) = (
        t.rotation.angle_to(&f.truth.rotation).to_degrees(),
        (t.translation.vector - f.truth.translation.vector).norm(),
    );
    assert!(er < 0.05 && et < 0.005, "{er}° {et} m from the truth");
    // Two 640×480 halves drawn at 760 px wide with their axes, and the colour bar.
    plots::check_png(&ov, (1830, 759));
}

fn assert_refused(args: &[&str], want: &str) {
    // One file per call: the refusal tests run in parallel in the same directory.
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let f = files();
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let out = f.root.join(format!("kept_{n}.yaml"));
    std::fs::write(&out, "T_camera_lidar: {translation: [1, 2, 3], rotation: [0, 0, 0, 1]}\n").expect("old file");
    let before = std::fs::read(&out).expect("read");
    let mut all: Vec<&str> = vec!["calib", "lidar-camera"];
    all.extend_from_slice(args);
    let o_str = out.to_string_lossy().into_owned();
    all.extend_from_slice(&["--out", &o_str]);
    let o = humanoid(&all);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "should fail: {err}");
    assert!(err.contains(want), "error should mention {want:?}: {err}");
    assert_eq!(std::fs::read(&out).expect("read"), before, "the old calibration file was touched");
    let leftovers: Vec<_> = std::fs::read_dir(&f.root)
        .expect("dir")
        .flatten()
        // Only this call's own temporary file: the other tests write theirs in the same folder at the same time.
        .filter(|e| e.file_name().to_string_lossy().starts_with(&format!(".kept_{n}.yaml.tmp")))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

#[test]
fn an_image_without_edges_is_refused() {
    let f = files();
    assert_refused(
        &[
            "--cloud",
            &p(f, "cloud.pcd"),
            "--image",
            &p(f, "blank.png"),
            "--intrinsics",
            &p(f, "cam.yaml"),
            "--init",
            &p(f, "init.yaml"),
        ],
        "image:",
    );
}

#[test]
fn a_cloud_without_planes_is_refused() {
    let f = files();
    assert_refused(
        &[
            "--cloud",
            &p(f, "noise.pcd"),
            "--image",
            &p(f, "image.png"),
            "--intrinsics",
            &p(f, "cam.yaml"),
            "--init",
            &p(f, "init.yaml"),
        ],
        "cloud:",
    );
}

#[test]
fn an_initial_guess_that_sees_nothing_is_refused() {
    let f = files();
    assert_refused(
        &[
            "--cloud",
            &p(f, "cloud.pcd"),
            "--image",
            &p(f, "image.png"),
            "--intrinsics",
            &p(f, "cam.yaml"),
            "--init",
            &p(f, "backwards.yaml"),
        ],
        "initial extrinsic",
    );
}

/// A KITTI raw drive as the input: a frame or camera it does not have, or a folder that is not a drive, is refused
/// by name and keeps the old calibration file.
#[test]
fn kitti_inputs_that_do_not_exist_are_refused_by_name() {
    let f = files();
    let drive = humanoid_tests::shared_dir().join("data/kitti_raw_2011_09_26_drive_0009/2011_09_26");
    let d = drive.to_string_lossy().into_owned();
    let init = p(f, "init.yaml");
    assert_refused(&["--kitti", &d, "--frame", "13", "--init", &init], "frame 13, it has 13 (0..=12)");
    assert_refused(&["--kitti", &d, "--camera", "1", "--init", &init], "2 (left) and 3 (right)");
    assert_refused(&["--kitti", "/nonexistent", "--init", &init], "not a KITTI raw drive");
    assert_refused(&["--kitti", &d, "--intrinsics", &p(f, "cam.yaml"), "--init", &init], "--intrinsics");
}

#[test]
fn unreadable_inputs_name_the_file() {
    let f = files();
    let missing = Path::new("/nonexistent/cloud.pcd").to_string_lossy().into_owned();
    assert_refused(
        &[
            "--cloud",
            &missing,
            "--image",
            &p(f, "image.png"),
            "--intrinsics",
            &p(f, "cam.yaml"),
            "--init",
            &p(f, "init.yaml"),
        ],
        "/nonexistent/cloud.pcd",
    );
}

/// The real auto pair of OpenCalib (one 64-ring spinning-LiDAR frame, 1920×1200): the CLI picks the dense mode
/// for a ring cloud, brings a 2°/5 cm start's rotation back within 0.3° of the toolbox's reference and says that
/// the translation was kept (one frame does not observe it at the centimetre level).
#[test]
fn a_real_spinning_lidar_frame_calibrates_its_rotation_from_the_cli() {
    let dir = humanoid_tests::shared_dir().join("data/pjlab_lidar2camera_auto");
    let json = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join(name)).expect("json")).expect("json")
    };
    let k = json("center_camera-intrinsic.json");
    let k = &k["center_camera-intrinsic"]["param"];
    let f = |r: usize, c: usize| k["cam_K"]["data"][r][c].as_f64().expect("K");
    let mut distortion = [0.0; 5];
    for (d, v) in distortion.iter_mut().zip(k["cam_dist"]["data"][0].as_array().expect("dist")) {
        *d = v.as_f64().expect("f64");
    }
    let cam = msgs::CameraIntrinsics {
        width: 1920,
        height: 1200,
        fx: f(0, 0),
        fy: f(1, 1),
        cx: f(0, 2),
        cy: f(1, 2),
        distortion,
    };
    let e = json("top_center_lidar-to-center_camera-extrinsic.json");
    let m = &e["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"];
    let g = |r: usize, c: usize| m[r][c].as_f64().expect("T");
    let r = nalgebra::Matrix3::new(g(0, 0), g(0, 1), g(0, 2), g(1, 0), g(1, 1), g(1, 2), g(2, 0), g(2, 1), g(2, 2));
    let reference = Isometry3::from_parts(
        Translation3::new(g(0, 3), g(1, 3), g(2, 3)),
        UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix(&r)),
    );
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(1.0, -1.0, 0.5).normalize() * 2f64.to_radians());
    let shift = Vector3::new(0.03, -0.03, 0.025).normalize() * 0.05;
    let init = Isometry3::from_parts((reference.translation.vector + shift).into(), dr * reference.rotation);
    let tmp = tempfile::tempdir().expect("tmp");
    let path = |n: &str| tmp.path().join(n).to_string_lossy().into_owned();
    std::fs::write(path("cam.yaml"), io::camera_yaml(&cam, "center_camera")).expect("yaml");
    std::fs::write(path("init.yaml"), io::extrinsic_yaml(&init, "reference turned by 2°, moved by 5 cm"))
        .expect("yaml");
    let o = humanoid(&[
        "calib",
        "lidar-camera",
        "--cloud",
        &dir.join("calib.pcd").to_string_lossy(),
        "--image",
        &dir.join("calib.png").to_string_lossy(),
        "--intrinsics",
        &path("cam.yaml"),
        "--init",
        &path("init.yaml"),
        // The guess is 5 cm off and says so: one frame leaves the translation open, kept from it.
        "--init-sigma-m",
        "0.03",
        "--out",
        &path("out.yaml"),
        "--json",
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}\n{stdout}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    eprintln!("{j}");
    assert_eq!(j["method"], "dense");
    assert_eq!(j["translation_estimated"], false);
    assert_eq!(j["converged"], true);
    let t = io::read_extrinsic(Path::new(&path("out.yaml"))).expect("output parses");
    let er = t.rotation.angle_to(&reference.rotation).to_degrees();
    eprintln!("rotation {er:.3}° from the reference");
    assert!(er <= 0.3, "{er}° from the reference");
}

/// KITTI raw (the shared drive): several frames through the CLI. Whether or not the basin test passes, the JSON
/// carries its evidence, and a refusal keeps the old file; the stereo pair cross-validates against the rig.
#[test]
fn the_cli_keeps_the_old_calibration_when_it_cannot_decide_and_cross_validates_the_stereo_pair() {
    let d = calib::kitti::KittiDrive::open(
        &humanoid_tests::shared_dir().join("data/kitti_raw_2011_09_26_drive_0009/2011_09_26"),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, t: &Isometry3<f64>| {
        let p = dir.path().join(name);
        std::fs::write(&p, calib::io::extrinsic_yaml(t, "test")).unwrap();
        p
    };
    let init2 = write("init2.yaml", &d.camera(2).unwrap().reference_t_camera_lidar);
    let init3 = write("init3.yaml", &d.camera(3).unwrap().reference_t_camera_lidar);
    let out = dir.path().join("out.yaml");
    std::fs::write(&out, "old calibration").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .args(["calib", "lidar-camera", "--kitti"])
        .arg(&d.dir)
        .args(["--frames", "0..2", "--camera", "2", "--json", "--init"])
        .arg(&init2)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout} {stderr}"));
    assert_eq!(j["frames"], 3);
    assert_eq!(j["rings"], 65);
    assert_eq!(j["intensity_unit"], "0-1");
    assert!(j["checks"].as_array().is_some_and(|c| c.len() >= 5), "{j}");
    if j["converged"] == false {
        assert!(!o.status.success() && stderr.contains("cannot decide") && stderr.contains("old calibration stays"));
        assert_eq!(std::fs::read_to_string(&out).unwrap(), "old calibration", "the old file is untouched");
        assert_eq!(j["written"], false);
    } else {
        assert!(o.status.success() && j["written"] == true);
    }
    let bad = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .args(["calib", "lidar-camera", "--kitti"])
        .arg(&d.dir)
        .args(["--frames", "4..2", "--init"])
        .arg(&init2)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--frames \"4..2\": want `a..b`"));

    let o = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .args(["calib", "cross-validate", "--json", "--frames", "0..2", "--kitti"])
        .arg(&d.dir)
        .arg("--init-left")
        .arg(&init2)
        .arg("--init-right")
        .arg(&init3)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("cross-validate: {j}");
    assert!((j["rig_baseline_m"].as_f64().unwrap() - 0.5327).abs() < 1e-3);
    assert_eq!(j["cameras"].as_array().map(Vec::len), Some(2));
    assert!(j["against_rig"]["rotation_deg"].as_f64().is_some_and(f64::is_finite));
    assert!(j["both_converged"].is_boolean());
}

/// `calib bench`: perturbed starts on the KITTI drive, each calibrated and counted against the dataset's
/// calibration; every start's outcome in --out as a JSON line; a bad flag is refused before any work.
#[test]
fn the_bench_counts_written_wrong_and_refused_starts() {
    let drive = humanoid_tests::shared_dir().join("data/kitti_raw_2011_09_26_drive_0009/2011_09_26");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("starts.jsonl");
    let o = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .args(["calib", "bench", "--kitti"])
        .arg(&drive)
        .args(["--frames", "0..2", "--starts", "2", "--seed", "3", "--json", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("{j}");
    assert_eq!(j["starts"], 2);
    assert_eq!(j["stereo_depth"], true);
    let (written, refused, errors) =
        (j["written"].as_u64().unwrap(), j["refused"].as_u64().unwrap(), j["errors"].as_u64().unwrap());
    assert_eq!(written + refused + errors, 2);
    assert_eq!(j["written_wrong"], 0, "a wrong result written: {j}");
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(&out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2);
    for l in &lines {
        let e = &l["start_error"];
        assert!(e["rotation_deg"].as_f64().unwrap() <= 5.0 && e["translation_m"].as_f64().unwrap() <= 0.2, "{l}");
        assert!(
            l["written"].is_boolean() && (l["written"] == true || !l["failed_checks"].as_array().unwrap().is_empty())
        );
    }
    let bad = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .args(["calib", "bench", "--kitti"])
        .arg(&drive)
        .args(["--starts", "0"])
        .output()
        .unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--starts"));
}
