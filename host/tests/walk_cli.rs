//! `humanoid walk` as a user runs it: a short walk of the simulated robot with the JSON summary and an MCAP log, and
//! walks refused with a clear error before anything moves.

use std::process::Command;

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
    let mcap = dir.path().join("run.mcap");
    let mcap_s = mcap.to_string_lossy().into_owned();
    let (ok, out, err) =
        run(&["walk", "--sim", "--steps", "2", "--crouch-time", "1", "--json", "--mcap", mcap_s.as_str()]);
    assert!(ok, "stdout {out}\nstderr {err}");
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

#[test]
fn refuses_bad_walks_with_a_clear_error() {
    for (args, needle) in [
        (vec!["walk", "--sim", "--step-length", "0.19"], "step_length"),
        (vec!["walk", "--sim", "--period", "0.12"], "walk.period"),
        (vec!["walk", "--sim", "--period=-1"], "walk.period"),
        (vec!["walk", "--sim", "--steps", "0"], "walk.steps"),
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
