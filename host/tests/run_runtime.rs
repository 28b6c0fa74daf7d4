//! `humanoid run` as a process against the simulated robot on simulated time: steering, safety stops on injected
//! bus faults, the watchdog, signals (SIGTERM/SIGINT safe stop, SIGKILL leaving a readable log) and the
//! deterministic replay of the odometry from the log.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use msgs::ros::{geometry_msgs, sensor_msgs, std_msgs};
use msgs::{McapExtras, McapMessage, McapReader, McapSummary};
use serde_json::Value;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_humanoid")
}

/// A host.toml in `dir` pointing at the workspace's configs, with `extra` appended to its tables.
fn config(dir: &Path, lidar: bool, odometry: bool, extra: &str) -> PathBuf {
    humanoid_tests::host_toml(
        dir,
        &format!("lidar = {lidar}\n[odometry]\nenabled = {odometry}\n[ros]\nenabled = false\n{extra}"),
    )
}

fn run(args: &[&str]) -> (Output, Value) {
    let out = Command::new(bin()).arg("run").args(args).output().expect("humanoid runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let json = stdout.lines().rev().find_map(|l| serde_json::from_str::<Value>(l).ok()).unwrap_or_else(|| {
        panic!("no JSON summary; stderr:\n{}\nstdout:\n{stdout}", String::from_utf8_lossy(&out.stderr))
    });
    (out, json)
}

fn messages(path: &Path) -> Vec<McapMessage> {
    // A log being written may not exist yet.
    McapReader::open(path).map(|r| r.map_while(Result::ok).collect()).unwrap_or_default()
}

fn on<'a>(msgs: &'a [McapMessage], topic: &str) -> impl Iterator<Item = &'a McapMessage> {
    let topic = topic.to_string();
    msgs.iter().filter(move |m| m.topic == topic)
}

#[test]
fn commands_steer_the_walk_forward_and_sideways() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), false, false, "");
    let cfg = cfg.to_str().unwrap();
    let (o, fwd) = run(&["--config", cfg, "--sim", "--no-ros", "--duration", "9", "--cmd", "0:0.06,0", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (o, side) = run(&["--config", cfg, "--sim", "--no-ros", "--duration", "9", "--cmd", "0:0,0.012", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (o, still) = run(&["--config", cfg, "--sim", "--no-ros", "--duration", "5", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap();
    // 7 s of walking at 0.06 m/s, less the preview latency before the first step.
    assert!(f(&fwd, "distance_x_m") > 0.2, "{fwd}");
    assert!(f(&fwd, "distance_y_m").abs() < 0.02, "{fwd}");
    assert!(f(&side, "distance_y_m") > 0.05, "{side}");
    assert!(f(&side, "distance_x_m").abs() < 0.02, "{side}");
    assert_eq!(still["steps"], 0, "{still}");
    assert!(f(&still, "distance_x_m").abs() < 1e-3);
    for v in [&fwd, &side, &still] {
        assert_eq!(v["deadline_misses"], 0, "{v}");
        assert!(v["safety_trip"].is_null(), "{v}");
        assert_eq!(v["stopped_by"], "duration");
    }
}

#[test]
fn limits_outside_the_gait_are_refused_before_any_motion() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), false, false, "[command]\nmax_forward_speed = 0.45\n");
    let out =
        Command::new(bin()).args(["run", "--config", cfg.to_str().unwrap(), "--sim", "--no-ros"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("max_forward_speed"), "{err}");
    let cfg = config(dir.path(), false, false, "");
    let out = Command::new(bin())
        .args(["run", "--config", cfg.to_str().unwrap(), "--sim", "--no-ros", "--cmd", "1:0.3,0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("forward_speed = 0.3"), "{err}");
}

/// Runs a forward walk with `fault` injected at 4 s and checks the gait stopped at once and the robot settled.
fn faulted_walk(fault: &str, kind: &str, extra_args: &[&str]) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), false, false, "");
    let log = dir.path().join("run.mcap");
    let mut args = vec![
        "--config",
        cfg.to_str().unwrap(),
        "--sim",
        "--no-ros",
        "--duration",
        "7",
        "--cmd",
        "0:0.06,0",
        "--mcap",
        log.to_str().unwrap(),
        "--json",
    ];
    if !fault.is_empty() {
        args.extend(["--fault", fault]);
    }
    args.extend(extra_args);
    let (o, v) = run(&args);
    assert!(!o.status.success(), "a safety trip ends the run with an error: {v}");
    assert_eq!(v["safety_trip"]["kind"], kind, "{v}");
    let trip_t =
        v["events"].as_array().unwrap().iter().find(|e| e["kind"] == "safety_trip").unwrap()["t"].as_f64().unwrap();
    let msgs = messages(&log);
    // The gait stops at once: no gait tick after the trip's tick.
    let last_gait = on(&msgs, "/gait/com").map(|m| m.log_time.as_secs_f64()).fold(0.0, f64::max);
    assert!(last_gait < trip_t + 1e-6, "gait went on to {last_gait} after the trip at {trip_t}");
    // The settle after it is slow (≤ settle_speed 0.5 rad/s on every joint) and ends still.
    let targets: Vec<(f64, Vec<f64>)> = on(&msgs, "/joint_targets")
        .map(|m| (m.log_time.as_secs_f64(), m.decode::<sensor_msgs::JointState>().unwrap().position))
        .filter(|(t, _)| *t >= trip_t)
        .collect();
    assert!(targets.len() > 50, "the robot is held after the trip");
    for w in targets.windows(2) {
        let dt = w[1].0 - w[0].0;
        for (a, b) in w[0].1.iter().zip(&w[1].1) {
            assert!(
                (b - a).abs() / dt <= 0.5 * 1.5 + 1e-6,
                "joint moved at {} rad/s after the trip",
                (b - a).abs() / dt
            );
        }
    }
    let (a, b) = (&targets[targets.len() - 2].1, &targets[targets.len() - 1].1);
    assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9), "the robot ends still");
    let events: Vec<String> =
        on(&msgs, "/runtime/events").map(|m| m.decode::<std_msgs::String>().unwrap().data).collect();
    assert!(events.iter().any(|e| e.contains("safety_trip")), "{events:?}");
    v
}

#[test]
fn a_silent_servo_stops_the_gait_at_once() {
    let v = faulted_walk("5:no-reply@4", "no_reply", &[]);
    assert_eq!(v["safety_trip"]["id"], 5);
    let t = v["events"].as_array().unwrap().iter().find(|e| e["kind"] == "safety_trip").unwrap()["t"].as_f64().unwrap();
    assert!((4.0..4.05).contains(&t), "tripped at {t} (2 missed replies after 4 s)");
}

#[test]
fn overload_overheat_and_voltage_errors_stop_the_gait() {
    for (fault, bits) in [("3:overload@4", "OVERLOAD"), ("7:overheat@4.5", "OVERHEAT"), ("12:voltage@5", "VOLTAGE")] {
        let v = faulted_walk(fault, "servo_error", &[]);
        let got = v["safety_trip"]["bits"].as_str().unwrap().to_uppercase();
        assert!(got.contains(bits), "{fault}: {v}");
    }
}

#[test]
fn the_watchdog_stops_a_loop_that_overruns_its_ticks() {
    // The factory 500 µs return delay makes one 18-servo cycle ≈ 12 ms: every 10 ms tick overruns.
    let v = faulted_walk("", "watchdog", &["--return-delay-us", "500"]);
    assert!(v["deadline_misses"].as_u64().unwrap() >= 5, "{v}");
}

fn spawn(args: &[&str]) -> Child {
    Command::new(bin()).arg("run").args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("spawn")
}

/// Waits until `path` holds at least one complete chunk of joint states.
fn wait_for_log(path: &Path, min_joint_states: usize) {
    let t0 = Instant::now();
    loop {
        let n = messages(path).iter().filter(|m| m.topic == "/joint_states").count();
        if n >= min_joint_states {
            return;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the log {} never filled", path.display());
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: sending a signal to our own child process by its pid.
    let r = unsafe { libc::kill(child.id() as i32, sig) };
    assert_eq!(r, 0);
}

#[test]
fn sigterm_and_sigint_stop_safely_and_close_the_log() {
    for sig in [libc::SIGTERM, libc::SIGINT] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = config(dir.path(), false, false, "");
        let log = dir.path().join("run.mcap");
        let part = dir.path().join("run.mcap.part");
        let child = spawn(&[
            "--config",
            cfg.to_str().unwrap(),
            "--sim",
            "--no-ros",
            "--speed",
            "2",
            "--duration",
            "120",
            "--cmd",
            "0:0.06,0",
            "--mcap",
            log.to_str().unwrap(),
            "--json",
        ]);
        // Into the walk: the crouch takes 2 s of simulated time, 1 s here.
        wait_for_log(&part, 500);
        signal(&child, sig);
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
        assert_eq!(v["stopped_by"], "signal", "{v}");
        assert_eq!(v["final_phase"], "double", "stopped on both feet: {v}");
        assert!(v["duration_s"].as_f64().unwrap() < 60.0);
        // The log is complete: summary, renamed, the run's config attached.
        assert!(!part.exists() && log.exists());
        let s = McapSummary::read(&log).unwrap();
        assert!(s.topic("/joint_states").unwrap().message_count > 400);
        let x = McapExtras::read(&log).unwrap();
        assert!(x.attachment("config/host.toml").is_some() && x.attachment("config/robot.toml").is_some());
        assert!(x.metadata("calibration").unwrap().contains_key("t_base_lidar"));
        assert!(x.metadata("run_summary").is_some());
        // The last targets are the crouch, held still.
        let msgs = messages(&log);
        let t: Vec<Vec<f64>> =
            on(&msgs, "/joint_targets").map(|m| m.decode::<sensor_msgs::JointState>().unwrap().position).collect();
        let (a, b) = (&t[t.len() - 2], &t[t.len() - 1]);
        assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 2e-3), "the settle has ended");
    }
}

#[test]
fn a_killed_run_leaves_a_log_readable_up_to_its_last_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), false, false, "[log]\nchunk_kib = 64\nflush_interval_s = 0.2\n");
    let log = dir.path().join("run.mcap");
    let part = dir.path().join("run.mcap.part");
    let mut child = spawn(&[
        "--config",
        cfg.to_str().unwrap(),
        "--sim",
        "--no-ros",
        "--speed",
        "2",
        "--duration",
        "120",
        "--cmd",
        "0:0.06,0",
        "--mcap",
        log.to_str().unwrap(),
    ]);
    // Past the crouch (3.4 s of simulated time) into the walk.
    wait_for_log(&part, 500);
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(!log.exists(), "a killed run never finished its log");
    let msgs = messages(&part);
    let js: Vec<&McapMessage> = on(&msgs, "/joint_states").collect();
    assert!(js.len() >= 500);
    // Everything read decodes, in time order per topic.
    for w in js.windows(2) {
        assert!(w[0].log_time < w[1].log_time);
    }
    let _: sensor_msgs::JointState = js[js.len() - 1].decode().unwrap();
    assert!(McapExtras::read(&part).unwrap().attachment("config/robot.toml").is_some());
    assert!(on(&msgs, "/gait/com").next().is_some_and(|m| m.decode::<geometry_msgs::PointStamped>().is_ok()));
    // The Python reader (streaming, no summary needed) reads the same messages.
    if let Some(py) = humanoid_tests::python_with(&["mcap"]) {
        let script = r#"
import sys
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
topics, n = {}, 0
try:
    for r in StreamReader(open(sys.argv[1], "rb"), skip_magic=False).records:
        if isinstance(r, Channel):
            topics[r.id] = r.topic
        elif isinstance(r, Message) and topics.get(r.channel_id) == "/joint_states":
            n += 1
except Exception:
    pass  # the cut-off end of the file
print(n)
"#;
        let n: usize = humanoid_tests::run_python(&py, script, &[part.to_str().unwrap()]).trim().parse().unwrap();
        assert_eq!(n, js.len(), "python reads as many joint states as msgs' reader");
    }
}

#[test]
fn replay_of_the_log_reproduces_the_odometry() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), true, true, "");
    let log = dir.path().join("run.mcap");
    let (o, v) = run(&[
        "--config",
        cfg.to_str().unwrap(),
        "--sim",
        "--no-ros",
        "--duration",
        "8",
        "--cmd",
        "0:0.06,0",
        "--mcap",
        log.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(v["lidar_frames"].as_u64().unwrap() >= 80, "{v}");
    assert!(v["imu_samples"].as_u64().unwrap() >= 3200, "{v}");
    let out = Command::new(bin()).args(["replay", log.to_str().unwrap(), "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
    assert_eq!(r["identical"], true, "{r}");
    assert_eq!(r["lidar_frames"], v["lidar_frames"], "{r} vs {v}");
    assert_eq!(r["imu_samples"], v["imu_samples"], "{r} vs {v}");
    assert_eq!(r["logged_poses"], v["odom_poses"], "{r} vs {v}");
    assert!(r["poses"].as_u64().unwrap() > 0, "the odometry produced poses: {r}");

    // `humanoid slam odom` reads a run's log too: its full frames (/livox/lidar, not the downsampled /lidar/points)
    // and mounts (/tf_static) give the same filter the same input, so the same poses.
    let tum = dir.path().join("odom.tum");
    let out = Command::new(bin())
        .args(["slam", "odom", "--json", "--bag", log.to_str().unwrap(), "--out", tum.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let logged = odometry_poses(&messages(&log), "/odom");
    let text = std::fs::read_to_string(&tum).unwrap();
    let offline: Vec<Vec<f64>> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(offline.len(), logged.len(), "one offline pose per logged pose");
    let worst = offline
        .iter()
        .zip(&logged)
        .map(|(o, (_, p))| (nalgebra::Vector3::new(o[1], o[2], o[3]) - p.translation.vector).norm())
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "slam odom on the log = the runtime's odometry: worst {worst:e} m");
}

/// `--physics`: the servos drive the rapier3d multibody. Standing stays up and reads the IMU; walking, the gyro
/// feedback of gait_fast.toml's `[balance]` keeps the multibody up and it really travels; the same walk open loop (the
/// gains zeroed) falls, and the fall trips safety instead of going unnoticed.
#[test]
fn physics_twin_walks_with_balance_feedback_and_a_fall_trips_safety() {
    let dir = tempfile::tempdir().unwrap();
    // The fast gait (5.5 cm at 0.4 s, the default before issue 25): it falls open loop, which the slower default
    // does not (docs/walking.md), so the fall is there to be tripped on.
    let g = humanoid_tests::workspace_root().join("config/gait.toml");
    let fast = humanoid_tests::workspace_root().join("config/gait_fast.toml");
    let cfg = config(dir.path(), false, false, "");
    let text = std::fs::read_to_string(&cfg).unwrap();
    assert!(text.contains(&format!("gait = {g:?}")), "{text}");
    std::fs::write(&cfg, text.replace(&format!("gait = {g:?}"), &format!("gait = {fast:?}"))).unwrap();
    let cfg = cfg.to_str().unwrap();
    let (o, stand) = run(&["--config", cfg, "--sim", "--physics", "--no-ros", "--duration", "4", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stand["safety_trip"].is_null(), "{stand}");
    assert_eq!(stand["steps"], 0, "{stand}");
    // 400 Hz IMU from the multibody over the whole run.
    assert!(stand["imu_samples"].as_u64().unwrap() > 1500, "{stand}");

    let walk = ["--sim", "--physics", "--no-ros", "--duration", "8", "--cmd", "0:0.08,0", "--json"];
    let (o, closed) = run(&[&["--config", cfg][..], &walk].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(closed["safety_trip"].is_null(), "the balanced walk stays up: {closed}");
    let travelled = closed["measured_distance_m"][0].as_f64().unwrap();
    assert!(travelled > 0.3, "the multibody walked forward {travelled:.3} m: {closed}");

    // Open loop: the same gait with the [balance] gains zeroed.
    let gait = std::fs::read_to_string(&fast).unwrap();
    let open_loop = humanoid_tests::without_roll_feedback(&gait);
    assert_ne!(open_loop, gait, "the shipped gait has roll feedback");
    let gait_path = dir.path().join("gait_open_loop.toml");
    std::fs::write(&gait_path, open_loop).unwrap();
    let text = std::fs::read_to_string(cfg).unwrap();
    let text = text.replace(&format!("gait = {fast:?}"), &format!("gait = {gait_path:?}"));
    let cfg_open = dir.path().join("host_open_loop.toml");
    std::fs::write(&cfg_open, text).unwrap();
    let (o, open) = run(&[&["--config", cfg_open.to_str().unwrap()][..], &walk].concat());
    assert_eq!(open["safety_trip"]["kind"], "fell", "open loop this walk falls: {open}");
    assert_eq!(o.status.code(), Some(1), "a trip exits 1");
}

/// Poses of a nav_msgs/Odometry topic: (stamp ns, pose).
fn odometry_poses(msgs: &[McapMessage], topic: &str) -> Vec<(i64, nalgebra::Isometry3<f64>)> {
    on(msgs, topic)
        .map(|m| {
            let o = m.decode::<msgs::ros::nav_msgs::Odometry>().unwrap();
            let (p, q) = (o.pose.pose.position, o.pose.pose.orientation);
            let iso = nalgebra::Isometry3::from_parts(
                nalgebra::Translation3::new(p.x, p.y, p.z),
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)),
            );
            (msgs::Stamp::from_ros(o.header.stamp).nanos(), iso)
        })
        .collect()
}

/// A small dataset of the simulator (room, scripted walk, tiny camera): the recorded sensors a replay plays.
fn recorded_dataset(dir: &Path, seconds: &str) -> PathBuf {
    let sensors = std::fs::read_to_string(humanoid_tests::workspace_root().join("config/sensors.toml")).unwrap();
    let small = sensors
        .lines()
        .map(|l| match l.split('=').next().map(str::trim) {
            Some("width") => "width = 64".to_string(),
            Some("height") => "height = 48".to_string(),
            Some("fx") | Some("fy") => format!("{} = 61.5", l.split('=').next().unwrap().trim()),
            Some("cx") => "cx = 32.0".to_string(),
            Some("cy") => "cy = 24.0".to_string(),
            _ if l.starts_with("rate_hz = 30.0") => "rate_hz = 2.0".to_string(),
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    let sp = dir.join("sensors_small.toml");
    std::fs::write(&sp, small).unwrap();
    let bag = dir.join("dataset.mcap");
    let out = Command::new(bin())
        .args(["sim", "record", "--world", "room", "--duration", seconds, "--seed", "3", "--sensors"])
        .arg(&sp)
        .arg("--out")
        .arg(&bag)
        .arg("--json")
        .output()
        .unwrap();
    assert!(out.status.success(), "sim record: {}", String::from_utf8_lossy(&out.stderr));
    bag
}

/// `humanoid run --sim` on `cfg` for `secs`, its sensors played from `bag`, logged to `log`.
fn run_replaying(cfg: &Path, bag: &Path, log: &Path, secs: &str) -> (Output, Value) {
    let (cfg, bag, log) = (cfg.to_str().unwrap(), bag.to_str().unwrap(), log.to_str().unwrap());
    run(&["--config", cfg, "--sim", "--no-ros", "--duration", secs, "--sensors-from", bag, "--mcap", log, "--json"])
}

/// Run time minus recording time: the first IMU sample of the run's log against the recording's.
fn replay_offset(run_msgs: &[McapMessage], bag_msgs: &[McapMessage]) -> i64 {
    let first_imu = |m: &[McapMessage]| {
        let s = on(m, "/imu/data").next().unwrap().decode::<sensor_msgs::Imu>().unwrap();
        msgs::Stamp::from_ros(s.header.stamp).nanos()
    };
    first_imu(run_msgs) - first_imu(bag_msgs)
}

/// `--sensors-from`: a recording's IMU and LiDAR drive the odometry on the run's clock. The simulated robot stands
/// still, so every metre the odometry reports comes from the recording — and it must follow the recording's own
/// ground truth. The run's log is then a recording like any other: `humanoid replay` reproduces it.
#[test]
fn recorded_sensors_drive_the_odometry_of_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let bag = recorded_dataset(dir.path(), "9");
    let cfg = config(dir.path(), true, true, "");
    let log = dir.path().join("run.mcap");
    let (o, v) = run_replaying(&cfg, &bag, &log, "9");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(v["sensor_source"], "replay", "{v}");
    assert_eq!(v["steps"], 0, "the robot itself stands: {v}");
    let bag_msgs = messages(&bag);
    let run_msgs = messages(&log);
    let n_imu = on(&bag_msgs, "/imu/data").count() as u64;
    let n_lidar = on(&bag_msgs, msgs::topics::LIDAR.name).count() as u64;
    assert_eq!(v["imu_samples"].as_u64(), Some(n_imu), "every recorded IMU sample played: {v}");
    assert_eq!(v["lidar_frames"].as_u64(), Some(n_lidar), "every recorded frame played: {v}");
    assert!(v["sensor_report"].as_str().unwrap().contains("played to its end"), "{v}");

    // The recording's time line mapped onto the run's: the first IMU sample of each.
    let offset = replay_offset(&run_msgs, &bag_msgs);
    let truth = odometry_poses(&bag_msgs, "/ground_truth/odom");
    let odom = odometry_poses(&run_msgs, "/odom");
    assert!(odom.len() as u64 + 15 >= n_lidar, "a pose for (nearly) every frame: {} of {n_lidar}", odom.len());
    let truth_at = |t: i64| truth.iter().min_by_key(|(s, _)| (s - t).abs()).map(|(s, p)| ((s - t).abs(), *p)).unwrap();
    let (d0, g0) = truth_at(odom[0].0 - offset);
    assert!(d0 < 5_000_000, "ground truth near the first pose ({d0} ns)");
    let (mut worst, mut travelled) = (0.0f64, 0.0f64);
    for (t, p) in &odom {
        let (d, g) = truth_at(t - offset);
        assert!(d < 5_000_000, "ground truth near {t} ({d} ns)");
        let rel_truth = g0.inverse() * g;
        let rel_odom = odom[0].1.inverse() * p;
        worst = worst.max((rel_truth.translation.vector - rel_odom.translation.vector).norm());
        travelled = travelled.max(rel_truth.translation.vector.norm());
    }
    println!(
        "replayed odometry: {} poses, truth travelled {travelled:.3} m, worst relative error {worst:.4} m",
        odom.len()
    );
    assert!(travelled > 0.3, "the recording walks: {travelled:.3} m");
    assert!(worst < 0.05, "the odometry follows the recording's truth: worst {worst:.4} m over {travelled:.3} m");

    let out = Command::new(bin()).args(["replay", log.to_str().unwrap(), "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
    assert_eq!(r["identical"], true, "{r}");
}

/// A recording that cannot feed the sensors is refused before anything moves, and no log is started.
#[test]
fn an_unusable_sensor_recording_is_refused_before_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), false, false, "");
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    // A real recording without LiDAR: a run's log with the LiDAR off.
    let no_lidar = dir.path().join("no_lidar.mcap");
    let (o, _) = run(&["--config", cfg.to_str().unwrap(), "--sim", "--no-ros", "--duration", "1", "--mcap"]
        .into_iter()
        .chain([no_lidar.to_str().unwrap(), "--json"])
        .collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (bag, why) in [(&junk, "not a readable MCAP"), (&no_lidar, "no LiDAR frames")] {
        let log = dir.path().join("refused.mcap");
        let o = Command::new(bin())
            .args(["run", "--config", cfg.to_str().unwrap(), "--sim", "--no-ros", "--duration", "2", "--sensors-from"])
            .arg(bag)
            .arg("--mcap")
            .arg(&log)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{} must be refused", bag.display());
        assert!(err.contains("--sensors-from") && err.contains(why), "the error names the flag and the reason: {err}");
        assert!(!log.exists() && !log.with_extension("mcap.part").exists(), "no log for a refused run");
    }
}

/// `gs.enabled`: the Gaussian map runs on its own thread beside the odometry. Each recorded image is placed by the
/// odometry and the recorded head joints (the head-compensated extrinsic), tracked against the map and mapped; the
/// tracked camera poses go to `/gs/camera_pose` and must follow the recording's true camera.
#[test]
fn gaussian_tracking_runs_beside_the_odometry() {
    let dir = tempfile::tempdir().unwrap();
    let bag = recorded_dataset(dir.path(), "9");
    let map = dir.path().join("map.ply");
    let gs = humanoid_tests::workspace_root().join("config/gs.toml");
    let cfg = config(dir.path(), true, true, &format!("[gs]\nenabled = true\nscale = 1.0\nmap_out = {map:?}\n"));
    // The map's parameters: one more key in the generated [files] table.
    let text = std::fs::read_to_string(&cfg).unwrap().replacen("[files]\n", &format!("[files]\ngs = {gs:?}\n"), 1);
    std::fs::write(&cfg, text).unwrap();
    let log = dir.path().join("run.mcap");
    let (o, v) = run_replaying(&cfg, &bag, &log, "9");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let g = &v["gaussian_map"];
    println!("gaussian map: {g}");
    let frames = g["frames"].as_u64().unwrap();
    assert!(frames >= 12, "most of the 18 images mapped: {g}");
    assert_eq!(g["dropped"], 0, "simulation waits for the map: {g}");
    assert!(g["gaussians"].as_u64().unwrap() > 500, "{g}");
    assert!(g["ms_final_refine"].as_f64().unwrap() > 0.0, "the written map is refined over its keyframes: {g}");
    let ply = std::fs::read(&map).expect("the map is written");
    assert!(ply.starts_with(b"ply\n"), "a PLY file");

    let run_msgs = messages(&log);
    let bag_msgs = messages(&bag);
    // Both keep their images as JPEG (the default of sim record and of the log).
    let jpeg = msgs::topics::CAMERA_IMAGE_COMPRESSED.name;
    assert!(on(&bag_msgs, jpeg).count() > 0, "the recording's images are compressed");
    assert_eq!(on(&run_msgs, jpeg).count(), on(&bag_msgs, jpeg).count());
    let tracked: Vec<geometry_msgs::PoseStamped> =
        on(&run_msgs, "/gs/camera_pose").map(|m| m.decode().unwrap()).collect();
    assert_eq!(tracked.len() as u64, frames, "one pose per mapped image");
    // What a viewer shows: the map's coloured centres about once a second, and the robot model.
    let previews: Vec<sensor_msgs::PointCloud2> =
        on(&run_msgs, msgs::topics::GS_PREVIEW.name).map(|m| m.decode().unwrap()).collect();
    assert!(!previews.is_empty() && previews.len() as u64 <= frames, "{} previews", previews.len());
    let last = previews.last().unwrap();
    let fields: Vec<&str> = last.fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(fields, ["x", "y", "z", "rgb"]);
    assert!(last.width > 500 && last.data.len() == 16 * last.width as usize, "{} points", last.width);
    let urdf: Vec<msgs::ros::std_msgs::String> =
        on(&run_msgs, msgs::topics::ROBOT_DESCRIPTION.name).map(|m| m.decode().unwrap()).collect();
    assert_eq!(urdf.len(), 1);
    assert!(urdf[0].data.contains("<robot") && urdf[0].data.contains("l_knee_pitch"), "the URDF");

    // The true camera: the recording's base pose times the head chain at the recorded head joints.
    let model = kinematics::RobotModel::load(&humanoid_tests::workspace_root().join("config/robot.toml")).unwrap();
    let offset = replay_offset(&run_msgs, &bag_msgs);
    let truth = odometry_poses(&bag_msgs, "/ground_truth/odom");
    let head: Vec<(i64, f64, f64)> = on(&bag_msgs, "/joint_states")
        .map(|m| {
            let js: sensor_msgs::JointState = m.decode().unwrap();
            let at = |n: &str| js.position[js.name.iter().position(|x| x == n).unwrap()];
            (msgs::Stamp::from_ros(js.header.stamp).nanos(), at("head_pan"), at("head_tilt"))
        })
        .collect();
    let nearest = |t: i64| truth.iter().min_by_key(|(s, _)| (s - t).abs()).unwrap().1;
    let head_at = |t: i64| *head.iter().min_by_key(|(s, _, _)| (s - t).abs()).unwrap();
    let true_camera = |t: i64| {
        let (_, pan, tilt) = head_at(t);
        nearest(t) * model.t_base_camera(pan, tilt)
    };
    let pose = |p: &geometry_msgs::PoseStamped| msgs::convert::pose_from_ros(&p.pose);
    let t0 = msgs::Stamp::from_ros(tracked[0].header.stamp).nanos() - offset;
    let (c0, e0) = (true_camera(t0), pose(&tracked[0]));
    let mut worst = (0.0f64, 0.0f64);
    for p in &tracked {
        let t = msgs::Stamp::from_ros(p.header.stamp).nanos() - offset;
        let d = (c0.inverse() * true_camera(t)).inverse() * (e0.inverse() * pose(p));
        worst = (worst.0.max(d.translation.vector.norm()), worst.1.max(d.rotation.angle().to_degrees()));
    }
    println!("tracked camera vs truth (relative to the first image): worst {:.4} m, {:.3} deg", worst.0, worst.1);
    assert!(worst.0 < 0.06 && worst.1 < 3.0, "the tracked camera follows the true one: {worst:?}");
}
