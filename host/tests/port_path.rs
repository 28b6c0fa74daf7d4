//! The real-robot path — the serial driver on the wall clock against the twin served on a pseudo-terminal
//! (`humanoid servo sim --pty`) — through `walk --port` and `run --port`, with the default safety settings: the twin
//! and the control loop run under SCHED_FIFO (see `servo_ctl::rt`), and this binary runs its two tests one after the
//! other so that nothing of its own loads the machine meanwhile. (What no priority reaches here — a kernel that does
//! not preempt itself, the tty worker thread — is what `servo bench` and the twin's own accounting measure; the
//! README says it.)

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;

use msgs::ros::sensor_msgs;
use serde_json::Value;

/// The two tests share the machine's two cores with nothing else of this binary.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_humanoid")
}

/// The twin on a pty; its device path.
fn twin() -> (Child, String) {
    let mut sim = Command::new(bin())
        .args(["servo", "sim", "--pty", "--return-delay-us", "0", "--duration", "120"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the simulator starts");
    let mut path = String::new();
    std::io::BufReader::new(sim.stdout.take().unwrap()).read_line(&mut path).unwrap();
    let path = path.trim().to_string();
    assert!(path.starts_with("/dev/"), "the simulator prints its pty first: {path:?}");
    (sim, path)
}

/// Stops the twin; what it said about its own timing.
fn stop(mut sim: Child) -> String {
    // SAFETY: a signal to our own child.
    unsafe {
        libc::kill(sim.id() as i32, libc::SIGINT);
    }
    let t0 = std::time::Instant::now();
    while sim.try_wait().ok().flatten().is_none() && t0.elapsed() < std::time::Duration::from_secs(3) {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let _ = sim.kill();
    sim.wait_with_output().map(|o| String::from_utf8_lossy(&o.stderr).into_owned()).unwrap_or_default()
}

/// `walk --port` is the runtime's loop with every check `run` has: against the twin that freezes for 0.3 s in the
/// middle of a 20-step walk (SIGSTOP, then SIGCONT), the walk notices the silent servos at the second missed tick,
/// stops the gait, settles, and exits 1 with the trip in its summary — it does not walk on to its end.
#[test]
fn walk_on_a_port_stops_when_the_servos_fall_silent() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (sim, path) = twin();
    let walk = Command::new(bin())
        .args(["walk", "--port", path.as_str(), "--steps", "20", "--crouch-time", "1", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the walk starts");
    // Into the walk: start-up, 1 s crouch, the start phase, a few steps (20 steps take ≈ 10 s more).
    std::thread::sleep(std::time::Duration::from_secs(6));
    let pid = sim.id() as i32;
    // SAFETY: signals to our own child process.
    unsafe {
        libc::kill(pid, libc::SIGSTOP);
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    unsafe {
        libc::kill(pid, libc::SIGCONT);
    }
    let out = walk.wait_with_output().expect("the walk ends");
    let twin_said = stop(sim);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a walk whose servos fell silent fails: {stdout}\n{stderr}");
    let v: Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|_| panic!("{stdout}\n{stderr}"));
    eprintln!("walk: {v}\ntwin: {twin_said}");
    assert_eq!(v["safety_trip"]["kind"], "no_reply", "{v}\ntwin: {twin_said}");
    assert_eq!(v["stopped_early"], true, "{v}");
    let steps = v["steps"].as_u64().unwrap();
    assert!((1..20).contains(&steps) && v["walk_s"].as_f64().unwrap() > 1.0, "it walked, then stopped: {v}");
    assert!(stderr.contains("safety trip") && stderr.contains("missed"), "{stderr}");
    assert_eq!(v["fall_detection"], "none", "the robot path has no IMU in the loop yet: {v}");
}

/// A host.toml in `dir` pointing at the workspace's configs, the LiDAR and odometry on, ROS off; the safety and bus
/// settings are the shipped defaults.
fn config(dir: &Path) -> PathBuf {
    humanoid_tests::host_toml(dir, "[ros]\nenabled = false\n")
}

/// `--port` with the sensors played from a recording: every servo answers on the wall clock with the default
/// timeouts and checks, the walk is commanded and made, the recorded sensors reach the odometry and the log.
#[test]
fn the_real_robot_path_walks_the_servos_on_a_pty() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("dataset.mcap");
    let out = Command::new(bin())
        .args(["sim", "record", "--world", "room", "--duration", "6", "--seed", "3", "--out"])
        .arg(&bag)
        .output()
        .unwrap();
    assert!(out.status.success(), "sim record: {}", String::from_utf8_lossy(&out.stderr));
    let cfg = config(dir.path());
    let (sim, path) = twin();
    let log = dir.path().join("robot.mcap");
    let out = Command::new(bin())
        .arg("run")
        .args(["--config", cfg.to_str().unwrap(), "--port", &path, "--no-ros", "--duration", "6"])
        .args(["--cmd", "0:0.06,0", "--sensors-from", bag.to_str().unwrap(), "--mcap", log.to_str().unwrap()])
        .arg("--json")
        .output()
        .unwrap();
    let twin_said = stop(sim);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let v: Value = stdout.lines().rev().find_map(|l| serde_json::from_str(l).ok()).unwrap_or_else(|| {
        panic!("no JSON summary; stderr:\n{}\nstdout:\n{stdout}", String::from_utf8_lossy(&out.stderr))
    });
    eprintln!("run: {v}\ntwin: {twin_said}");
    assert!(out.status.success(), "{}\ntwin: {twin_said}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(v["simulated"], false, "{v}");
    assert_eq!(v["plant"], "robot", "{v}");
    assert_eq!(v["safety_trip"], Value::Null, "{v}");
    assert!(v["steps"].as_u64().unwrap() >= 4, "the walk ran over the serial bus: {v}");
    assert!(v["distance_x_m"].as_f64().unwrap() > 0.05, "{v}");
    assert_eq!(v["sensor_source"], "replay", "{v}");
    assert!(v["lidar_frames"].as_u64().unwrap() >= 20, "{v}");
    assert!(v["odom_poses"].as_u64().unwrap() >= 5, "{v}");
    // The servos really moved: the measured knees differ between the first and the last joint state.
    let msgs: Vec<msgs::McapMessage> = msgs::McapReader::open(&log).unwrap().map_while(Result::ok).collect();
    let js: Vec<sensor_msgs::JointState> =
        msgs.iter().filter(|m| m.topic == msgs::topics::JOINT_STATES.name).map(|x| x.decode().unwrap()).collect();
    assert!(js.len() > 300, "{} joint states", js.len());
    let knee = js[0].name.iter().position(|n| n.contains("knee")).expect("a knee joint");
    let moved = js.iter().map(|j| (j.position[knee] - js[0].position[knee]).abs()).fold(0.0, f64::max);
    assert!(moved > 0.2, "the knee measured through the pty moved {moved:.3} rad");
    let x = msgs::McapExtras::read(&log).unwrap();
    assert_eq!(x.metadata("run").unwrap()["source"], "robot");
}
