//! `humanoid slam odom` on a short simulated recording (LiDAR + IMU + truth, no camera): writes a TUM trajectory
//! with one pose per LiDAR frame after the initialization, a JSON summary with timing, ATE/RPE and the skipped
//! frames with their reasons, and an MCAP log with `/odom` and `/tf` that reads back; `--plot` draws the trajectory
//! against the truth, and alone (with a note) from a recording without one.

use std::process::Command;

use hil_sim::sensors::{ScriptedMotion, SensorsConfig, World, generate_lidar_imu, write_lidar_imu_mcap};
use kinematics::RobotModel;
use msgs::ros::{nav_msgs, tf2_msgs};
use msgs::{Recording, frames, topics};

mod plots;

#[test]
fn odom_writes_tum_json_and_log() {
    let root = humanoid_tests::workspace_root();
    let dir = tempfile::tempdir().expect("tempdir");
    let world = World::load(&root.join("config/worlds/room.toml")).expect("world");
    let cfg = SensorsConfig::load(&root.join("config/sensors.toml")).expect("sensors");
    let model = RobotModel::load(&root.join("config/robot.toml")).expect("robot");
    let motion = ScriptedMotion::new(&cfg.motion, &world, &model, 3).expect("motion");
    let mut run = generate_lidar_imu(&world, &cfg, &model, &motion, 8.0, 3).expect("generate");
    // One bad frame: emptied.
    run.lidar[40].points.clear();
    let bag = dir.path().join("run.mcap");
    let file = std::io::BufWriter::new(std::fs::File::create(&bag).expect("create"));
    write_lidar_imu_mcap(&run, 100_000_000, Some(&motion), file).expect("write bag");

    let (out, log, plot) = (dir.path().join("traj.tum"), dir.path().join("odom.mcap"), dir.path().join("traj.png"));
    let res = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .current_dir(&root)
        .args(["slam", "odom", "--json", "--bag"])
        .arg(&bag)
        .arg("--out")
        .arg(&out)
        .arg("--mcap")
        .arg(&log)
        .arg("--plot")
        .arg(&plot)
        .output()
        .expect("runs");
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let j: serde_json::Value = serde_json::from_slice(&res.stdout).expect("one JSON object");
    let frames = j["frames"].as_u64().expect("frames");
    // 80 frames: about 1 s of initialization, one skipped.
    assert!((65..=79).contains(&frames), "{j}");
    assert_eq!(j["frames_skipped"], 1, "{j}");
    assert!(j["skipped"][0]["reason"].as_str().expect("reason").contains("empty"), "{j}");
    for key in ["ms_per_frame_median", "ms_per_frame_p95", "rpe_trans_per_m", "rpe_rot_deg_per_m", "degenerate_frames"]
    {
        assert!(j[key].as_f64().is_some_and(|v| v >= 0.0), "{key}: {j}");
    }
    let ate = j["ate_rmse_m"].as_f64().expect("ate with ground truth");
    assert!(ate < 0.02, "ATE {ate}");

    let tum = std::fs::read_to_string(&out).expect("tum");
    assert_eq!(tum.lines().count() as u64, frames);
    let (mut odom, mut tf) = (0, 0);
    let written = Recording::open(&log).expect("log opens");
    assert!(written.is_complete());
    for m in written.messages().expect("reads") {
        match m.topic.as_str() {
            t if t == topics::ODOM.name => {
                let o: nav_msgs::Odometry = m.decode().expect("odometry");
                assert_eq!(o.child_frame_id.to_string(), frames::BASE);
                assert!(o.pose.covariance[0] > 0.0 && o.pose.covariance[35] > 0.0);
                odom += 1;
            }
            t if t == topics::TF.name => {
                let t: tf2_msgs::TFMessage = m.decode().expect("tf");
                assert_eq!(t.transforms.len(), 1);
                tf += 1;
            }
            other => panic!("unexpected topic {other}"),
        }
    }
    assert_eq!((odom, tf), (frames, frames));
    // No temporary files left beside the outputs.
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .expect("dir")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    plots::check_png(&plot, (1700, 760));

    // The same frames without the truth: the trajectory alone.
    let bare = dir.path().join("no_truth.mcap");
    let file = std::io::BufWriter::new(std::fs::File::create(&bare).expect("create"));
    run.truth = msgs::Trajectory::new(frames::WORLD, frames::BASE);
    write_lidar_imu_mcap(&run, 100_000_000, None, file).expect("write bag");
    let alone = dir.path().join("traj_no_truth.png");
    let res = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .current_dir(&root)
        .args(["slam", "odom", "--json", "--bag"])
        .arg(&bare)
        .arg("--out")
        .arg(dir.path().join("bare.tum"))
        .arg("--plot")
        .arg(&alone)
        .output()
        .expect("runs");
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let j: serde_json::Value = serde_json::from_slice(&res.stdout).expect("one JSON object");
    assert!(j.get("ate_rmse_m").is_none(), "{j}");
    plots::check_png(&alone, (1100, 760));
}
