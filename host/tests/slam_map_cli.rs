//! `humanoid slam map` on a short simulated recording at 320×240, with the ground-truth base trajectory given as
//! the prior (`--poses`, a TUM file): writes map.ply in the 3DGS layout, one PNG per held-out frame named by its
//! stamp, summary.json, and prints the JSON with the keys and Table 4's per-module times.

use std::process::Command;

use hil_sim::sensors::{RecordOptions, ScriptedMotion, SensorsConfig, World, record};
use kinematics::RobotModel;
use msgs::convert::{pose_from_ros, stamp_of};
use msgs::ros::nav_msgs;
use msgs::{Recording, topics};

mod plots;

/// The shipped camera at 1/`factor` of its resolution (pixel centres kept at integers).
fn shrink_camera(cfg: &mut SensorsConfig, factor: f64) {
    let c = &mut cfg.camera;
    c.width = (f64::from(c.width) / factor).round() as _;
    c.height = (f64::from(c.height) / factor).round() as _;
    c.fx /= factor;
    c.fy /= factor;
    c.cx = (c.cx + 0.5) / factor - 0.5;
    c.cy = (c.cy + 0.5) / factor - 0.5;
}

#[test]
fn map_writes_ply_heldout_pngs_and_json() {
    let root = humanoid_tests::workspace_root();
    let dir = tempfile::tempdir().expect("tempdir");
    let world = World::load(&root.join("config/worlds/lab.toml")).expect("world");
    let model = RobotModel::load(&root.join("config/robot.toml")).expect("robot");
    let mut cfg = SensorsConfig::load(&root.join("config/sensors.toml")).expect("sensors");
    shrink_camera(&mut cfg, 2.0);
    cfg.camera.rate_hz = 10.0;
    cfg.motion.still_s = 0.3;
    let motion = ScriptedMotion::new(&cfg.motion, &world, &model, 2).expect("motion");
    let opts =
        RecordOptions { duration_s: 1.0, seed: 2, depth: false, world_label: "lab".into(), motion_label: "s".into() };
    let bag = dir.path().join("run.mcap");
    let file = std::io::BufWriter::new(std::fs::File::create(&bag).expect("create"));
    record(&world, &cfg, &model, &motion, &opts, file, &mut |_| {}).expect("records");

    // The truth as a TUM trajectory (what `humanoid slam odom` writes).
    let mut tum = String::from("# t x y z qx qy qz qw\n");
    let rec = Recording::open(&bag).expect("opens");
    assert_eq!(rec.full_lidar_topic().map(|t| t.name), Some(topics::LIDAR.name), "full frames on /livox/lidar");
    for m in rec.messages_on(&[topics::GROUND_TRUTH.name]).expect("reads") {
        let o: nav_msgs::Odometry = m.decode().expect("odometry");
        let p = pose_from_ros(&o.pose.pose);
        let (t, q) = (p.translation.vector, p.rotation.coords);
        tum.push_str(&format!(
            "{:.9} {} {} {} {} {} {} {}\n",
            stamp_of(&o.header).as_secs_f64(),
            t.x,
            t.y,
            t.z,
            q.x,
            q.y,
            q.z,
            q.w
        ));
    }
    let poses = dir.path().join("truth.tum");
    std::fs::write(&poses, tum).expect("tum");
    let out = dir.path().join("out");
    let res = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .current_dir(&root)
        .args(["slam", "map", "--json", "--holdout-every", "4", "--max-frames", "8", "--bag"])
        .arg(&bag)
        .arg("--out-dir")
        .arg(&out)
        .arg("--poses")
        .arg(&poses)
        .output()
        .expect("runs");
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let j: serde_json::Value = serde_json::from_slice(&res.stdout).expect("one JSON object");
    assert_eq!(j["frames"], 8, "{j}");
    assert_eq!(j["heldout_frames"], 2, "{j}");
    for key in ["psnr_db", "ssim", "ms_tracking_per_frame", "ms_mapping_per_frame"] {
        assert!(j[key].as_f64().is_some_and(|v| v > 0.0), "{key}: {j}");
    }
    assert!(j["gaussians"].as_u64().is_some_and(|g| g > 1000), "{j}");
    assert!(j["table4_s_per_frame"]["total"].as_f64().is_some_and(|t| t > 0.0), "{j}");
    assert!(j["psnr_db"].as_f64().is_some_and(|p| p > 15.0), "{j}");
    // The final refinement over the keyframes ran (config/gs.toml's default `map.final_iterations`).
    assert!(j["final_refine_iterations"].as_u64().is_some_and(|n| n > 0), "{j}");
    assert!(j["ms_final_refine"].as_f64().is_some_and(|v| v > 0.0), "{j}");
    // config/gs.toml's `densify_stride = 0` picks the stride by resolution: 1 below 640 wide.
    assert_eq!(j["densify_stride"], 1, "{j}");

    // Per held-out frame: its render `<stamp>.png` and the comparison `compare_<stamp>.png` beside it.
    let names: Vec<String> = std::fs::read_dir(out.join("heldout"))
        .expect("heldout dir")
        .flatten()
        .map(|p| p.file_name().into_string().expect("utf8"))
        .collect();
    assert_eq!(names.len(), 4, "{names:?}");
    let stamps: Vec<&str> =
        names.iter().filter_map(|n| n.strip_suffix(".png")).filter(|s| s.parse::<i64>().is_ok()).collect();
    assert_eq!(stamps.len(), 2, "{names:?}");
    for s in stamps {
        // Three 320×240 images drawn 560 px wide with their axes, and the colour bar.
        plots::check_png(&out.join("heldout").join(format!("compare_{s}.png")), (2070, 565));
    }
    let ply = std::fs::read(out.join("map.ply")).expect("map.ply");
    let header = String::from_utf8_lossy(&ply[..ply.len().min(600)]).to_string();
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"), "{header}");
    for p in ["f_dc_0", "opacity", "scale_2", "rot_3"] {
        assert!(header.contains(&format!("property float {p}\n")), "{p}: {header}");
    }
    let n = j["gaussians"].as_u64().expect("count") as usize;
    let body = ply.len() - (header.find("end_header\n").expect("end") + "end_header\n".len());
    assert_eq!(body, n * 17 * 4);
    assert!(out.join("summary.json").exists());
}

/// The default prior: `slam::lio` run over the same recording (IMU initialisation on the still start, then the
/// walk), each image placed by the odometry through the head chain. The tracked camera must stay close to the truth
/// (the summary compares both the prior and the tracked pose with `/ground_truth/odom`).
#[test]
fn map_places_images_by_the_odometry() {
    let root = humanoid_tests::workspace_root();
    let dir = tempfile::tempdir().expect("tempdir");
    let world = World::load(&root.join("config/worlds/lab.toml")).expect("world");
    let model = RobotModel::load(&root.join("config/robot.toml")).expect("robot");
    let mut cfg = SensorsConfig::load(&root.join("config/sensors.toml")).expect("sensors");
    // 160×120 at 3 Hz: enough images for the map after the odometry's still start, cheap to map.
    shrink_camera(&mut cfg, 4.0);
    cfg.camera.rate_hz = 3.0;
    cfg.motion.still_s = 1.5;
    cfg.motion.ramp_s = 0.5;
    let motion = ScriptedMotion::new(&cfg.motion, &world, &model, 4).expect("motion");
    let opts =
        RecordOptions { duration_s: 4.0, seed: 4, depth: false, world_label: "lab".into(), motion_label: "s".into() };
    let bag = dir.path().join("run.mcap");
    let file = std::io::BufWriter::new(std::fs::File::create(&bag).expect("create"));
    record(&world, &cfg, &model, &motion, &opts, file, &mut |_| {}).expect("records");
    let out = dir.path().join("out");
    let res = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .current_dir(&root)
        .args(["slam", "map", "--json", "--holdout-every", "4", "--scale", "1", "--bag"])
        .arg(&bag)
        .arg("--out-dir")
        .arg(&out)
        .output()
        .expect("runs");
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let j: serde_json::Value = serde_json::from_slice(&res.stdout).expect("one JSON object");
    println!("{j}");
    assert_eq!(j["prior"], "odometry", "{j}");
    assert!(j["frames"].as_u64().is_some_and(|f| f >= 6), "images after the odometry's initialisation: {j}");
    assert!(j["ms_odometry_per_frame"].as_f64().is_some_and(|v| v > 0.0), "{j}");
    let err = &j["pose_error_vs_truth"];
    for which in ["prior", "tracked"] {
        let t = err[which]["trans_cm"].as_f64().expect("trans_cm");
        let r = err[which]["rot_deg"].as_f64().expect("rot_deg");
        assert!(t < 5.0 && r < 2.0, "{which} camera vs truth: {t:.2} cm {r:.2}°: {j}");
    }
    // A sanity floor at this size (the 28 dB at 320×240 is tests/tests/gs_map.rs's business).
    assert!(j["psnr_db"].as_f64().is_some_and(|p| p > 12.0), "{j}");
}

/// A 1 s recording at 160×120 with the depth camera on (`/camera/depth`, registered to the colour image) and the
/// truth as a TUM prior: the map from the camera's depth alone (the robot with its LiDAR off), from both fused, and a
/// clear refusal of `--depth camera` where the recording has no depth.
#[test]
fn map_takes_depth_from_the_camera_alone_or_fused_with_the_lidar() {
    let root = humanoid_tests::workspace_root();
    let dir = tempfile::tempdir().expect("tempdir");
    let world = World::load(&root.join("config/worlds/lab.toml")).expect("world");
    let model = RobotModel::load(&root.join("config/robot.toml")).expect("robot");
    let mut cfg = SensorsConfig::load(&root.join("config/sensors.toml")).expect("sensors");
    shrink_camera(&mut cfg, 4.0);
    cfg.camera.rate_hz = 10.0;
    cfg.motion.still_s = 0.3;
    let motion = ScriptedMotion::new(&cfg.motion, &world, &model, 3).expect("motion");
    let record_to = |name: &str, depth: bool| {
        let opts =
            RecordOptions { duration_s: 1.0, seed: 3, depth, world_label: "lab".into(), motion_label: "s".into() };
        let bag = dir.path().join(name);
        let file = std::io::BufWriter::new(std::fs::File::create(&bag).expect("create"));
        record(&world, &cfg, &model, &motion, &opts, file, &mut |_| {}).expect("records");
        bag
    };
    let bag = record_to("depth.mcap", true);
    let mut tum = String::new();
    let rec = Recording::open(&bag).expect("opens");
    assert!(rec.count(topics::CAMERA_DEPTH.name) > 0, "the recording has depth");
    for m in rec.messages_on(&[topics::GROUND_TRUTH.name]).expect("reads") {
        let o: nav_msgs::Odometry = m.decode().expect("odometry");
        let p = pose_from_ros(&o.pose.pose);
        let (t, q) = (p.translation.vector, p.rotation.coords);
        let s = stamp_of(&o.header).as_secs_f64();
        tum.push_str(&format!("{s:.9} {} {} {} {} {} {} {}\n", t.x, t.y, t.z, q.x, q.y, q.z, q.w));
    }
    let poses = dir.path().join("truth.tum");
    std::fs::write(&poses, tum).expect("tum");
    let map = |bag: &std::path::Path, depth: &str, out: &str| {
        let res = Command::new(env!("CARGO_BIN_EXE_humanoid"))
            .current_dir(&root)
            .args(["slam", "map", "--json", "--holdout-every", "4", "--max-frames", "8", "--depth", depth, "--bag"])
            .arg(bag)
            .arg("--out-dir")
            .arg(dir.path().join(out))
            .arg("--poses")
            .arg(&poses)
            .output()
            .expect("runs");
        if res.status.success() {
            Ok(serde_json::from_slice::<serde_json::Value>(&res.stdout).expect("one JSON object"))
        } else {
            Err(String::from_utf8_lossy(&res.stderr).into_owned())
        }
    };
    let cam = map(&bag, "camera", "cam").expect("maps from the camera's depth");
    println!("{cam}");
    assert_eq!(cam["depth_source"], "depth camera");
    assert!(cam["psnr_db"].as_f64().is_some_and(|p| p > 15.0), "{cam}");
    let fused = map(&bag, "auto", "fused").expect("maps from both");
    println!("{fused}");
    assert_eq!(fused["depth_source"], "LiDAR + depth camera (fused by noise model)");
    let px = &fused["depth_pixels"];
    let n = |k: &str| px[k].as_u64().unwrap_or(0);
    // The camera sees what the LiDAR's cone misses, and both agree where both see (near the robot the camera's
    // σ of a few mm outweighs the LiDAR's 2 cm).
    assert!(n("camera_only") > 0 && n("fused") > 0, "{px}");
    assert!(n("conflicting") < n("fused") / 5, "{px}");
    assert!(fused["psnr_db"].as_f64().is_some_and(|p| p > 15.0), "{fused}");
    let plain = record_to("plain.mcap", false);
    let e = map(&plain, "camera", "none").expect_err("no depth in the recording");
    assert!(e.contains("--depth camera") && e.contains("/camera/depth"), "{e}");
}
