//! `humanoid walk` as a user runs it: a short walk of the simulated robot with the JSON summary and an MCAP log, and
//! walks refused with a clear error before anything moves.

use std::process::Command;

mod plots;

/// The walk picture: 1600 px wide, its height following the top view's aspect.
fn check_walk_png(path: &std::path::Path) {
    let img = plots::check_png(path, (1600, 0));
    assert!((1100..=1700).contains(&img.height()), "{}: height {}", path.display(), img.height());
}

fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_humanoid")).args(args).output().expect("humanoid runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn walks_the_simulated_robot_and_prints_a_summary() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (mcap, plot) = (dir.path().join("run.mcap"), dir.path().join("walk_kinematic.png"));
    let (mcap_s, plot_s) = (mcap.to_string_lossy().into_owned(), plot.to_string_lossy().into_owned());
    let args = ["walk", "--sim", "--steps", "2", "--crouch-time", "1", "--json", "--mcap", &mcap_s, "--plot", &plot_s];
    let (ok, out, err) = run(&args);
    assert!(ok, "stdout {out}\nstderr {err}");
    check_walk_png(&plot);
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("one JSON object");
    for key in ["steps", "duration_s", "zmp_rms_mm", "min_zmp_margin_mm", "max_joint_speed_ratio", "tracking_rms_rad"] {
        assert!(v[key].is_number(), "{key} in {v}");
    }
    assert_eq!(v["steps"], 2);
    assert!(v["ticks_late"].is_u64());
    assert!(v["min_zmp_margin_mm"].as_f64().unwrap() >= 10.0, "{v}");
    assert!(v["max_joint_speed_ratio"].as_f64().unwrap() <= 1.0, "{v}");
    let summary = msgs::McapSummary::read(&mcap).expect("an MCAP file");
    for topic in ["/joint_states", "/joint_targets", "/gait/com", "/gait/zmp", "/gait/zmp_ref", "/tf"] {
        assert!(summary.topic(topic).is_some(), "{topic} missing");
    }
}

/// `walk` is the runtime with a fixed plan: the same safety checks as `run` stop it, and it exits 1 after its
/// summary. A silent servo (its second missed reply), an overload, a loop that overruns its ticks (the factory
/// 500 µs return delay makes an 18-servo cycle ≈ 12 ms, over the 10 ms tick).
#[test]
fn walk_has_the_runtime_safety_checks() {
    for (extra, kind) in [
        (vec!["--fault", "5:no-reply@3"], "no_reply"),
        (vec!["--fault", "3:overload@3"], "servo_error"),
        (vec!["--return-delay-us", "500"], "watchdog"),
    ] {
        let dir = tempfile::tempdir().expect("tempdir");
        let mcap = dir.path().join("walk.mcap");
        let mut args = vec!["walk", "--sim", "--steps", "10", "--crouch-time", "1", "--json"];
        args.extend(["--mcap", mcap.to_str().unwrap()]);
        args.extend(extra.iter().copied());
        let (ok, out, err) = run(&args);
        assert!(!ok, "{extra:?}: a trip exits 1: {out}");
        let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}\n{err}"));
        assert_eq!(v["safety_trip"]["kind"], kind, "{extra:?}: {v}");
        assert_eq!(v["stopped_early"], true, "{v}");
        assert!(v["steps"].as_u64().unwrap() < 10, "stopped before the plan's end: {v}");
        if kind == "no_reply" {
            assert_eq!(v["safety_trip"]["id"], 5, "{v}");
        }
        // The log closed cleanly, with the trip in it.
        let rec = msgs::Recording::open(&mcap).expect("the walk's log");
        assert!(rec.is_complete());
        let events: Vec<String> =
            rec.decoded(msgs::topics::RUNTIME_EVENTS).unwrap().map(|m| m.unwrap().1.data).collect();
        assert!(events.iter().any(|e| e.contains("safety_trip")), "{extra:?}: {events:?}");
    }
}

#[test]
fn refuses_bad_walks_with_a_clear_error() {
    for (args, needle) in [
        (vec!["walk", "--sim", "--step-length", "0.19"], "step_length"),
        (vec!["walk", "--sim", "--period", "0.12"], "walk.period"),
        (vec!["walk", "--sim", "--period=-1"], "walk.period"),
        (vec!["walk", "--sim", "--steps", "0"], "walk.steps"),
        (vec!["walk", "--sim", "--step-length-left", "0.03", "--step-length-right", "-0.03"], "walk.step_length_right"),
        (vec!["walk", "--sim", "--step-length-left", "0.03", "--step-length-right", "0"], "turns in place"),
        (vec!["walk", "--sim", "--head-pan-amplitude", "1.0", "--head-pan-period", "0.5"], "body.head_pan_period"),
        (vec!["walk", "--sim", "--head-pan", "0.8", "--head-pan-amplitude", "1.0"], "body.head_pan_amplitude"),
    ] {
        let (ok, out, err) = run(&args);
        assert!(!ok, "{args:?} should fail: {out}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    let (ok, _, err) = run(&["walk", "--steps", "2"]);
    assert!(!ok && err.contains("--sim"), "{err}");
}

#[test]
fn ctrl_c_stops_at_the_next_double_support_and_settles() {
    let child = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .args(["walk", "--sim", "--steps", "20", "--crouch-time", "1", "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("humanoid runs");
    // Into the walk: the crouch takes ≈2 s, the start phase 1 s.
    std::thread::sleep(std::time::Duration::from_secs(4));
    let pid = child.id().to_string();
    let sent = Command::new("kill").args(["-INT", pid.as_str()]).status().expect("kill runs");
    assert!(sent.success());
    let out = child.wait_with_output().expect("exits");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    assert_eq!(v["stopped_early"], true, "{v}");
    assert!(v["steps"].as_u64().unwrap() < 20, "{v}");
}

/// The `--mcap` log of a short walk, read by an independent reader: the Python `mcap` library with
/// `mcap-ros2-support` decoding every CDR message against its `ros2msg` schema.
#[test]
fn the_mcap_log_decodes_in_the_python_reader() {
    let Some(py) = humanoid_tests::python_with(&["mcap", "mcap_ros2"]) else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let mcap = dir.path().join("run.mcap");
    let mcap_s = mcap.to_string_lossy().into_owned();
    let (ok, out, err) =
        run(&["walk", "--sim", "--steps", "2", "--crouch-time", "1", "--json", "--mcap", mcap_s.as_str()]);
    assert!(ok, "stdout {out}\nstderr {err}");
    let script = r#"
import json, sys
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
counts, encodings, checks = {}, set(), {'names': set(), 'com_z_min': 1e9, 'tf_sizes': set(), 'zmp_z': set()}
with open(sys.argv[1], 'rb') as f:
    reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
    summary = reader.get_summary()
    total = sum(summary.statistics.channel_message_counts.values())
    for schema, channel, message, msg in reader.iter_decoded_messages():
        t = channel.topic
        counts[t] = counts.get(t, 0) + 1
        encodings.add((schema.encoding, channel.message_encoding))
        if t in ('/joint_states', '/joint_targets'):
            checks['names'].add(len(msg.name) * 1000 + len(msg.position))
        elif t == '/gait/com':
            checks['com_z_min'] = min(checks['com_z_min'], msg.point.z)
        elif t in ('/gait/zmp', '/gait/zmp_ref'):
            checks['zmp_z'].add(msg.point.z)
        elif t == '/tf':
            checks['tf_sizes'].add(len(msg.transforms))
print(json.dumps({'total': total, 'counts': counts, 'encodings': sorted(encodings),
                  'names': sorted(checks['names']), 'com_z_min': checks['com_z_min'],
                  'tf_sizes': sorted(checks['tf_sizes']), 'zmp_z': sorted(checks['zmp_z'])}))
"#;
    let got = humanoid_tests::run_python(&py, script, &[mcap_s.as_str()]);
    let v: serde_json::Value = serde_json::from_str(got.trim()).expect("the reader's JSON");
    let count = |t: &str| v["counts"][t].as_u64().unwrap_or(0);
    let decoded: u64 = v["counts"].as_object().unwrap().values().map(|c| c.as_u64().unwrap()).sum();
    assert_eq!(decoded, v["total"].as_u64().unwrap(), "every message decodes: {v}");
    assert_eq!(v["encodings"], serde_json::json!([["ros2msg", "cdr"]]), "{v}");
    // Two steps: 1 s start, 2 × 0.4 s, 1.5 s stop at 100 Hz ≈ 330 gait ticks, plus the crouch ramps.
    let gait = count("/gait/com");
    assert!((250..=1000).contains(&gait), "{v}");
    for t in ["/gait/zmp", "/gait/zmp_ref"] {
        assert_eq!(count(t), gait, "{t}: {v}");
    }
    // The runtime's log: every tick's joints, targets, raw status and /tf, the gait's topics on walking ticks.
    let targets = count("/joint_targets");
    assert!(targets > gait, "targets include the crouch: {v}");
    assert_eq!(count("/joint_states"), targets, "measured every tick: {v}");
    assert_eq!(count("/tf"), targets, "{v}");
    assert_eq!(count("/servo/status"), targets, "{v}");
    assert_eq!(v["names"], serde_json::json!([18018]), "18 names and positions: {v}");
    assert!(v["com_z_min"].as_f64().unwrap() > 0.1, "{v}");
    // base → head, head → camera, base → l_foot, base → r_foot.
    assert_eq!(v["tf_sizes"], serde_json::json!([4]), "{v}");
    assert_eq!(v["zmp_z"], serde_json::json!([0.0]), "{v}");
}

// ---- physics in the loop (issue 6) ----

/// `humanoid walk --sim --physics --json` with `extra` flags; the parsed summary and stderr. A walk that a safety
/// trip (a fall included) ended exits 1 after printing its summary.
fn physics_walk(extra: &[&str]) -> (serde_json::Value, String) {
    let mut args = vec!["walk", "--sim", "--physics", "--crouch-time", "1", "--json"];
    args.extend_from_slice(extra);
    let (ok, out, err) = run(&args);
    let v: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|_| panic!("{args:?}: one JSON object\nstdout {out}\nstderr {err}"));
    assert_eq!(ok, v["safety_trip"].is_null(), "{args:?}: exits 1 exactly when a trip ended it\n{v}\n{err}");
    if !ok {
        assert!(err.contains("safety trip"), "{err}");
    }
    for key in ["distance_m", "speed_mps", "heading_drift_deg", "peak_tilt_deg", "max_servo_load", "max_servo_temp_c"] {
        assert!(v[key].is_number(), "{key} in {v}");
    }
    assert!(v["fell"].is_boolean(), "{v}");
    eprintln!("{args:?}: {v}");
    (v, err)
}

fn f(v: &serde_json::Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} in {v}"))
}

/// Twenty steps of the default gait (3.5 cm at 0.5 s, gyro feedback on) walk on the physics without falling,
/// within the servos' torque (issue 25: every servo below 0.9 of stall; 0.81 measured) and cover 0.42 m (0.51 m
/// measured; the plan is 0.68 m: the feet slip and the servos lag, docs/walking.md; the 5.5 cm gait that covered
/// issue 6's 0.8 m is gait_fast.toml, which falls in the sweep's worlds); the log has the IMU and the truth beside
/// the walk's topics, and the command says where the log and the plot went.
#[test]
fn physics_walk_of_twenty_steps_covers_the_distance_without_falling() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mcap = dir.path().join("walk.mcap");
    let plot = dir.path().join("walk.png");
    let (mcap_s, plot_s) = (mcap.to_string_lossy().into_owned(), plot.to_string_lossy().into_owned());
    let (v, err) = physics_walk(&["--steps", "20", "--mcap", mcap_s.as_str(), "--plot", plot_s.as_str()]);
    assert_eq!(v["fell"], false, "{v}");
    assert!(v["fall"].is_null() && v["fall_detection"] == "imu", "no false alarm from the IMU: {v}");
    assert_eq!(v["steps"], 20, "{v}");
    assert!(f(&v, "distance_m") >= 0.42, "{v}");
    assert!(f(&v, "peak_tilt_deg") < 12.0, "{v}");
    assert_eq!(v["balance"], true, "{v}");
    assert!(f(&v, "heading_drift_deg").abs() < 20.0, "{v}");
    assert!(f(&v, "max_servo_load") > 0.05 && f(&v, "max_servo_load") < 0.9, "{v}");
    assert!(f(&v, "max_servo_temp_c") >= 25.0 && f(&v, "max_servo_temp_c") < 70.0, "{v}");
    assert!(err.contains(&format!("log: {mcap_s}")) && err.contains(&format!("plot: {plot_s}")), "{err}");
    let summary = msgs::McapSummary::read(&mcap).expect("an MCAP file");
    for topic in ["/joint_states", "/joint_targets", "/gait/com", "/tf", "/imu/data", "/ground_truth/odom"] {
        assert!(summary.topic(topic).is_some(), "{topic} missing");
    }
    check_walk_png(&plot);
}

/// The humanoid paper's own gait (sinusoidal feet, ZMP ≈ COM projection, sinusoidal sway) on the physics, reported the
/// same way: the figures are there and consistent, whichever way it ends.
#[test]
fn physics_walk_of_the_paper_baseline_is_reported() {
    let (v, _) = physics_walk(&["--config", concat!(env!("CARGO_MANIFEST_DIR"), "/../config/gait_baseline.toml")]);
    assert_eq!(v["gait"], "baseline", "{v}");
    if v["fell"] == false {
        assert!(f(&v, "distance_m") > 0.1, "{v}");
        assert!(f(&v, "peak_tilt_deg") < 30.0, "{v}");
    } else {
        assert!(v["fell_at_s"].is_number(), "{v}");
    }
}

/// A lateral shove on the torso mid-walk (0.4 N·s to the left, 3 s in): the walker stays up.
#[test]
fn physics_walk_survives_a_lateral_push() {
    let (v, _) = physics_walk(&["--steps", "10", "--push", "0.4@3"]);
    assert_eq!(v["pushed"], true, "{v}");
    assert_eq!(v["balance"], true, "{v}");
    assert_eq!(v["fell"], false, "{v}");
}

/// The gyro feedback is what keeps the fast gaits up (gait_fast.toml, the default before issue 25, ZMP reference on
/// the foot centre): 4.5 and 5 cm steps at 0.4 and 0.42 s periods walk 20 steps with it (4 of 4 when tuned; at
/// least 3 asserted) and fall without it (4 of 4; at most 1 asserted). (Near the slower default every gait tried
/// walks either way: docs/walking.md.)
#[test]
fn physics_walk_gyro_feedback_keeps_nearby_gaits_up() {
    let fast = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/gait_fast.toml");
    let mut up = [0usize; 2];
    for (i, balance) in ["on", "off"].into_iter().enumerate() {
        for (length, period) in [("0.045", "0.4"), ("0.045", "0.42"), ("0.05", "0.4"), ("0.05", "0.42")] {
            let args =
                ["--config", fast, "--steps", "20", "--step-length", length, "--period", period, "--balance", balance];
            let (v, _) = physics_walk(&args);
            assert_eq!(v["balance"], balance == "on", "{v}");
            if v["fell"] == false {
                up[i] += 1;
            }
        }
    }
    assert!(up[0] >= 3 && up[1] <= 1, "walked 20 steps: {} of 4 with the feedback, {} of 4 without", up[0], up[1]);
}

/// A gait the checks let through but the body cannot follow (long steps, short period, low feet) falls, and the
/// summary says so.
#[test]
fn physics_walk_of_a_bad_gait_falls_and_says_so() {
    let dir = tempfile::tempdir().expect("tempdir");
    let plot = dir.path().join("walk_fall.png");
    let bad = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/gait_bad.toml");
    let (v, err) = physics_walk(&["--config", bad, "--plot", &plot.to_string_lossy()]);
    // The picture is drawn for a walk that fell too (its fall marked).
    check_walk_png(&plot);
    assert_eq!(v["fell"], true, "{v}");
    assert!(v["fell_at_s"].is_number(), "{v}");
    assert!(f(&v, "peak_tilt_deg") > 30.0 || v["stopped_early"] == true, "{v}");
    assert!(err.contains("FELL"), "{err}");
}

/// Falls as the robot sees them — its IMU's attitude and its measured legs, no simulator truth — against the
/// physics' own truth (pelvis height or tilt, physics.toml `[fall]`), over the falls the other tests make (the
/// paper's baseline, the bad gait, hard shoves) and the shoves the walker survives: every fall seen within 150 ms of
/// the truth, no false alarm. (Twenty steps of the default gait without an alarm: the twenty-step test.)
#[test]
fn imu_fall_detection_agrees_with_the_physics_truth() {
    let cfg = |name: &str| format!("{}/../config/{name}", env!("CARGO_MANIFEST_DIR"));
    let mut cases: Vec<Vec<String>> = vec![
        vec!["--config".into(), cfg("gait_baseline.toml")],
        vec!["--config".into(), cfg("gait_bad.toml")],
        vec!["--steps".into(), "10".into(), "--push".into(), "1.2@3".into()],
        vec!["--steps".into(), "10".into(), "--push".into(), "-1.2@3".into()],
        // The slower default survives −1.2 N·s at 3 s (the sweep: 21 % of phases at 1.2); these fell it.
        vec!["--steps".into(), "10".into(), "--push".into(), "2.0@3".into()],
        vec!["--steps".into(), "10".into(), "--push".into(), "-2.0@3".into()],
    ];
    for impulse in ["0.25", "-0.25", "0.4", "-0.4"] {
        for at in ["2", "3", "4"] {
            cases.push(vec!["--steps".into(), "10".into(), "--push".into(), format!("{impulse}@{at}")]);
        }
    }
    let (mut falls, mut stood, mut worst_ms) = (0, 0, 0.0f64);
    for args in &cases {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let (v, _) = physics_walk(&a);
        assert_eq!(v["fall_detection"], "imu", "{v}");
        if v["fell"] == true {
            falls += 1;
            let delay =
                v["fall"]["delay_ms"].as_f64().unwrap_or_else(|| panic!("{args:?}: fell but not detected: {v}"));
            assert!(delay.abs() <= 150.0, "{args:?}: detected {delay:.0} ms from the truth: {v}");
            assert_eq!(v["safety_trip"]["kind"], "fell", "{v}");
            worst_ms = worst_ms.max(delay.abs());
        } else {
            stood += 1;
            assert!(v["fall"].is_null() && v["safety_trip"].is_null(), "{args:?}: a false alarm: {v}");
        }
    }
    eprintln!("{falls} falls (worst {worst_ms:.0} ms from the truth), {stood} walks that stood, no false alarm");
    assert!(falls >= 4 && stood >= 4, "the cases cover both: {falls} falls, {stood} stood");
}
