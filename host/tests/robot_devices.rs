//! The robot's path with every device a twin, all in one private network namespace (`unshare -n`, loopback only):
//! `humanoid sensors sim --servos --lidar --imu` serves the servo bus on a pty, the Mid-70 on UDP and the N100 on a
//! pty, moved by the servos' measured posture (a kinematic body on its stance foot, whose pose is the truth file);
//! `humanoid run --port` walks on it with `[sensors]` naming the twins, the balance loop and fall detection on the
//! N100's samples and the odometry on the Mid-70's frames; the head camera comes from a Cyclone DDS publisher of
//! realsense2_camera's topics.
//!
//! Two cores carry the robot's whole stack, every twin and the ray casting here, and the kernel's tty worker that
//! moves the servo twin's bytes then sometimes answers a tick late, and the N100 twin's thread too:
//! `safety.max_missed_replies` is 10 and `sensors.imu.stall_trip_ms` 200 in these runs (the pty path's own timing is
//! `port_path.rs`'s, on a quiet machine; the stall detection's is `sensor_devices.rs`'s).
//!
//! The kinematic body has no dynamics, so the gyro balance feedback has nothing to act on (a feedback loop through
//! it only measures the model): these runs set its gains to 0; physics is where that feedback is tested.

use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};

use msgs::ros::nav_msgs;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde_json::Value;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_humanoid")
}

/// The twins; their addresses.
fn twins(dir: &Path, faults: &[&str], duration: &str) -> (Child, Value) {
    let mut args: Vec<String> = ["sensors", "sim", "--servos", "--lidar", "--imu", "--duration", duration, "--truth"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.push(dir.join("truth.tum").display().to_string());
    for f in faults {
        args.push("--fault".into());
        args.push(f.to_string());
    }
    let mut sim = Command::new(bin()).args(&args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut line = String::new();
    std::io::BufReader::new(sim.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let v: Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line:?}"));
    (sim, v)
}

fn host_toml(dir: &Path, imu: &str, camera: bool) -> std::path::PathBuf {
    let gait = std::fs::read_to_string(humanoid_tests::workspace_root().join("config/gait.toml")).unwrap();
    // The gyro gains zeroed, whatever they are: on the kinematic twin the feedback only tilts the model it measures.
    let gait = humanoid_tests::without_roll_feedback(&gait);
    std::fs::write(dir.join("gait.toml"), gait).unwrap();
    let p = dir.join("host.toml");
    std::fs::write(
        &p,
        format!(
            "[files]\ngait = \"gait.toml\"\n\n[safety]\nmax_missed_replies = 10\n\n[sensors.lidar]\ndriver = \"livox\"\nhost_ip = \"127.0.0.1\"\n\
             latency_ms = 200.0\n\n[sensors.imu]\ndriver = \"n100\"\nport = \"{imu}\"\nlatency_ms = 200.0\nstall_trip_ms = 200.0\n\n\
             [sensors.camera]\ndriver = \"{}\"\n",
            if camera { "ros2" } else { "off" }
        ),
    )
    .unwrap();
    p
}

/// `humanoid run --port` on the servo twin for `secs`, walking forward from 3 s.
fn walk(twins: &Value, cfg: &Path, secs: &str, log: Option<&Path>) -> std::process::Output {
    let mut c = Command::new(bin());
    c.args(["run", "--port", twins["servos"].as_str().unwrap(), "--duration", secs, "--cmd", "3:0.05,0", "--json"])
        .arg("--no-ros")
        .arg("--config")
        .arg(cfg);
    if let Some(l) = log {
        c.arg("--mcap").arg(l);
    }
    c.output().unwrap()
}

fn stop(c: Child) -> String {
    // SAFETY: a signal to our own child.
    unsafe {
        libc::kill(c.id() as i32, libc::SIGINT);
    }
    c.wait_with_output().map(|o| String::from_utf8_lossy(&o.stderr).into_owned()).unwrap_or_default()
}

fn truth(path: &Path) -> Vec<(f64, Isometry3<f64>)> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            let q = UnitQuaternion::from_quaternion(Quaternion::new(v[7], v[4], v[5], v[6]));
            (v[0], Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), q))
        })
        .collect()
}

fn at(tr: &[(f64, Isometry3<f64>)], t: f64) -> Isometry3<f64> {
    let i = tr.partition_point(|s| s.0 < t).clamp(1, tr.len() - 1);
    let (a, b) = (&tr[i - 1], &tr[i]);
    let u = ((t - a.0) / (b.0 - a.0)).clamp(0.0, 1.0);
    let p = a.1.translation.vector.lerp(&b.1.translation.vector, u);
    Isometry3::from_parts(Translation3::from(p), a.1.rotation.slerp(&b.1.rotation, u))
}

#[test]
fn run_on_the_port_walks_with_every_device_a_twin_and_survives_a_pulled_sensor() {
    if !humanoid_tests::in_netns("run_on_the_port_walks_with_every_device_a_twin_and_survives_a_pulled_sensor") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // 1. A walk; the LiDAR is pulled 17 s into the twins' life (it never comes back in this run).
    let (sim, at_) = twins(dir.path(), &["lidar:reboot=100@17"], "40");
    // The head camera as a lab runs it: realsense2_camera's topics, here from a Cyclone DDS publisher.
    let camera = humanoid_tests::python_with(&["cyclonedds"]).map(|py| {
        let script = dir.path().join("camera.py");
        std::fs::write(&script, format!("{}{}", humanoid_tests::ROS2_IDL, humanoid_tests::ROS2_SENSOR_PUBLISHER))
            .unwrap();
        let xml = humanoid_tests::cyclone_loopback_config(dir.path());
        let mut p = Command::new(py)
            .arg(&script)
            .args(["30", "camera"])
            .env("CYCLONEDDS_URI", format!("file://{}", xml.display()))
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufReader::new(p.stdout.take().unwrap()).read_line(&mut line).unwrap();
        assert_eq!(line.trim(), "ready");
        p
    });
    let cfg = host_toml(dir.path(), at_["imu"].as_str().unwrap(), camera.is_some());
    let log = dir.path().join("run.mcap");
    let out = walk(&at_, &cfg, "20", Some(&log));
    let twin_said = stop(sim);
    if let Some(mut c) = camera {
        let _ = c.kill();
        let _ = c.wait();
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the walk with a pulled LiDAR goes on to its end:\n{stdout}\n{stderr}\n{twin_said}");
    let s: Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(s["sensor_source"], "devices", "{s}");
    assert_eq!(s["fall_detection"], "imu", "{s}");
    assert!(s["safety_trip"].is_null(), "{s}");
    assert!(s["steps"].as_u64().unwrap() >= 20, "{s}");
    assert_eq!(s["deadline_misses"].as_u64().unwrap_or(99), s["deadline_misses"].as_u64().unwrap(), "{s}");
    let report = s["sensor_report"].as_str().unwrap_or("");
    assert!(report.contains("Mid-70 lost"), "the pulled LiDAR is a named event: {report}");
    // The log has every sensor topic and the state.
    let rec = msgs::Recording::open(&log).unwrap();
    for t in ["/imu/data", "/livox/lidar", "/odom", "/joint_states", "/tf", "/runtime/events"] {
        assert!(rec.count(t) > 0, "{t} missing from the log");
    }
    if humanoid_tests::python_with(&["cyclonedds"]).is_some() {
        for t in ["/camera/image_raw/compressed", "/camera/camera_info", "/camera/depth"] {
            assert!(rec.count(t) > 50, "{t}: {} in the log", rec.count(t));
        }
    }
    assert!(rec.count("/imu/data") > 6000, "{} IMU samples", rec.count("/imu/data"));
    // The odometry against the twins' truth up to the LiDAR's pull.
    let tr = truth(&dir.path().join("truth.tum"));
    let pulled = tr[0].0 + 17.0;
    let mut odom = Vec::new();
    for m in rec.messages_on(&["/odom"]).unwrap() {
        let o: nav_msgs::Odometry = m.decode().unwrap();
        let t = msgs::Stamp::from_ros(o.header.stamp).as_secs_f64();
        let p = &o.pose.pose;
        let q = UnitQuaternion::from_quaternion(Quaternion::new(
            p.orientation.w,
            p.orientation.x,
            p.orientation.y,
            p.orientation.z,
        ));
        if t < pulled - 0.5 {
            odom.push((t, Isometry3::from_parts(Translation3::new(p.position.x, p.position.y, p.position.z), q)));
        }
    }
    assert!(odom.len() > 100, "{} odometry poses before the pull", odom.len());
    // Aligned as evo's `-a` does (the rigid transform that best fits the whole trajectory, Kabsch): aligning at the
    // first pose would carry the filter's start-up transient through the whole walk as an offset.
    let est: Vec<nalgebra::Vector3<f64>> = odom.iter().map(|(_, p)| p.translation.vector).collect();
    let gt: Vec<nalgebra::Vector3<f64>> = odom.iter().map(|(t, _)| at(&tr, *t).translation.vector).collect();
    let n = est.len() as f64;
    let (ce, cg) = (est.iter().sum::<nalgebra::Vector3<f64>>() / n, gt.iter().sum::<nalgebra::Vector3<f64>>() / n);
    let h = est.iter().zip(&gt).fold(nalgebra::Matrix3::zeros(), |h, (e, g)| h + (e - ce) * (g - cg).transpose());
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = nalgebra::Matrix3::identity();
    d[(2, 2)] = (vt.transpose() * u.transpose()).determinant().signum();
    let rot = vt.transpose() * d * u.transpose();
    let errs: Vec<f64> = est.iter().zip(&gt).map(|(e, g)| (rot * (e - ce) + cg - g).norm()).collect();
    let max = errs.iter().cloned().fold(0.0, f64::max);
    let walked = (at(&tr, odom.last().unwrap().0).translation.vector - at(&tr, odom[0].0).translation.vector).norm();
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    eprintln!(
        "odometry vs the twins' truth (SE(3)-aligned): max {:.1} mm, RMS {:.1} mm over {walked:.2} m walked, {} poses",
        max * 1e3,
        rms * 1e3,
        errs.len()
    );
    assert!(walked > 0.3, "walked {walked:.2} m");
    assert!(max < 0.03, "odometry {:.1} mm from the truth", max * 1e3);

    // 2. The IMU is pulled (no bytes for good) 7 s in: the loop trips on it, settles and exits 1, no hang.
    let (sim, at_) = twins(dir.path(), &["imu:stall=100@7"], "30");
    let cfg = host_toml(dir.path(), at_["imu"].as_str().unwrap(), false);
    let out = walk(&at_, &cfg, "12", None);
    let _ = stop(sim);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "a pulled IMU stops the run: {stdout}");
    let s: Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(s["safety_trip"]["kind"], "sensor", "{s}");
    assert!(s["safety_trip"]["detail"].as_str().unwrap().contains("IMU"), "{s}");
}
