//! `humanoid servo ...` as a user runs it: against the in-process simulator, against a simulator served on a
//! pseudo-terminal by another `humanoid` process, and with bad input (clear errors, nothing moved).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

mod plots;

fn humanoid() -> Command {
    Command::new(env!("CARGO_BIN_EXE_humanoid"))
}

fn run(args: &[&str]) -> (bool, String, String) {
    let out = humanoid().args(args).output().expect("humanoid runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `humanoid servo sim --pty` in the background; returns the child and the pty path it printed first.
fn serve(extra: &[&str]) -> (Child, String) {
    let mut child = humanoid()
        .args(["servo", "sim", "--pty", "--duration", "60"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("sim starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let path = line.trim().to_string();
    assert!(path.starts_with("/dev/pts/"), "first line is the pty path, got '{path}'");
    (child, path)
}

#[test]
fn scan_and_monitor_the_simulated_robot() {
    let (ok, out, err) = run(&["servo", "scan", "--sim", "--ids", "0-30", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let ids: Vec<u64> = v["servos"].as_array().unwrap().iter().map(|s| s["id"].as_u64().unwrap()).collect();
    assert_eq!(ids, (1..=18).collect::<Vec<u64>>());

    let (ok, out, err) = run(&["servo", "monitor", "--sim", "--once", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let servos = v["servos"].as_array().unwrap();
    assert_eq!(servos.len(), 18);
    for s in servos {
        assert_eq!(s["position"], 2048);
        assert_eq!(s["errors"], "ok");
        assert!((s["voltage_v"].as_f64().unwrap() - 7.4).abs() < 1e-9);
    }
}

#[test]
fn a_simulator_on_a_pty_serves_other_processes() {
    let (mut child, path) = serve(&["--servos", "6", "--fault", "4:no-reply"]);
    let (ok, out, err) = run(&["servo", "scan", "--port", &path, "--ids", "0-10"]);
    assert!(ok, "{err}");
    assert!(out.starts_with("5 servo(s)"), "{out}");
    assert!(!out.contains("id   4"), "servo 4 does not answer: {out}");

    let (ok, out, err) =
        run(&["servo", "write", "--port", &path, "--id", "2", "--reg", "goal_position", "--value", "2300"]);
    assert!(ok, "{err}");
    assert!(out.contains("goal_position = 2300"), "{out}");
    std::thread::sleep(std::time::Duration::from_millis(600));
    let (ok, out, err) = run(&["servo", "read", "--port", &path, "--id", "2", "--reg", "present_position", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let p = v["present_position"]["raw"].as_i64().unwrap();
    assert!((p - 2300).abs() <= 8, "moved to {p}");

    let (ok, out, err) = run(&["servo", "set-id", "--port", &path, "--id", "6", "--new-id", "20"]);
    assert!(ok, "{err}");
    assert!(out.contains("now id 20"), "{out}");
    let (ok, _, err) = run(&["servo", "set-id", "--port", &path, "--id", "20", "--new-id", "1"]);
    assert!(!ok && err.contains("already used"), "{err}");

    let (ok, out, err) = run(&["servo", "monitor", "--port", &path, "--ids", "1-20", "--once"]);
    assert!(ok, "{err}");
    assert!(out.contains("5 servos on"), "{out}");

    let (ok, _, err) = run(&["servo", "ping", "--port", &path, "--id", "4"]);
    assert!(!ok && err.contains("servo 4: no reply to PING"), "{err}");
    child.kill().ok();
    child.wait().ok();
}

#[test]
fn bad_input_gets_a_clear_error_and_moves_nothing() {
    let cases: &[(&[&str], &str)] = &[
        (&["servo", "write", "--sim", "--id", "1", "--reg", "goal_position", "--value", "5000"], "outside 0..=4095"),
        (&["servo", "write", "--sim", "--id", "1", "--reg", "goal_position", "--value", "1.5"], "must be an integer"),
        (&["servo", "write", "--sim", "--id", "1", "--reg", "present_position", "--value", "1"], "read-only"),
        (&["servo", "write", "--sim", "--id", "1", "--reg", "no_such_reg", "--value", "1"], "unknown register"),
        (&["servo", "write", "--sim", "--id", "1", "--reg", "max_temperature", "--value", "60"], "locked"),
        (&["servo", "ping", "--sim", "--id", "253"], "out of range"),
        (&["servo", "ping", "--port", "/dev/no-such-adapter", "--id", "1"], "no such serial device"),
        (&["servo", "ping", "--id", "1"], "--port"),
        (&["servo", "scan", "--sim", "--ids", "9-3"], "reversed"),
        (&["servo", "scan", "--sim", "--baud", "12345"], "not one the STS3215 supports"),
        (&["servo", "set-baud", "--sim", "--id", "1", "--to", "9600"], "not one the STS3215 supports"),
        (&["servo", "monitor", "--sim", "--rate", "0"], "--rate"),
        (&["servo", "scan", "--sim", "--ids", "40-50"], "no servo answered"),
    ];
    for (args, needle) in cases {
        let (ok, _, err) = run(args);
        assert!(!ok, "{args:?} should fail");
        assert!(err.contains(needle), "{args:?}: error '{err}' should mention '{needle}'");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    }
}

#[test]
fn bench_prints_the_cycle_figures() {
    let dir = tempfile::tempdir().expect("tempdir");
    let plot = dir.path().join("bench.png");
    let plot_s = plot.to_string_lossy().into_owned();
    let (ok, out, err) = run(&[
        "servo",
        "bench",
        "--sim",
        "--servos",
        "18",
        "--return-delay-us",
        "0",
        "--cycles",
        "60",
        "--no-pacing",
        "--json",
        "--plot",
        &plot_s,
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    for key in ["cycle_ms_median", "cycle_ms_p99", "wire_ms", "ratio", "hz"] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key} missing in {out}");
    }
    // 62 + 26 + 18 * 12 bytes at 1 Mbaud, no return delay.
    assert!((v["wire_ms"].as_f64().unwrap() - 3.04).abs() < 1e-9);
    assert_eq!(v["errors"], 0);
    // The cycle-time histogram with the wire time.
    plots::check_png(&plot, (1200, 720));
}
