//! A recording cut mid-file, as a SIGKILLed run leaves its `run.mcap.part`: `humanoid slam odom` reads it up to
//! the damage with a warning; `humanoid log info` says it is incomplete; `humanoid log recover` rewrites it as a
//! complete MCAP that Python's `mcap.reader.make_reader` reads in full (summary, footer, every message our reader
//! read before the damage). A complete file recovers with every message; a file that is not MCAP is refused.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use msgs::{Recording, topics};
use serde_json::Value;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_humanoid")
}

fn humanoid(args: &[&str]) -> Output {
    Command::new(bin()).current_dir(humanoid_tests::workspace_root()).args(args).output().expect("humanoid runs")
}

fn json_of(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("{e}: stdout {}\nstderr {}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
    })
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// A 4 s `humanoid sim record` of the room with a tiny camera (64×48 at 2 Hz), made once for the tests here.
fn recording() -> &'static Path {
    static BAG: OnceLock<PathBuf> = OnceLock::new();
    BAG.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("log_cli");
        std::fs::create_dir_all(&dir).expect("dir");
        let sensors = std::fs::read_to_string(humanoid_tests::workspace_root().join("config/sensors.toml"))
            .expect("sensors.toml");
        let small = sensors
            .lines()
            .map(|l| match l.split('=').next().map(str::trim) {
                Some("width") => "width = 64".to_string(),
                Some("height") => "height = 48".to_string(),
                Some(k @ ("fx" | "fy")) => format!("{k} = 61.5"),
                Some("cx") => "cx = 32.0".to_string(),
                Some("cy") => "cy = 24.0".to_string(),
                _ if l.starts_with("rate_hz = 30.0") => "rate_hz = 2.0".to_string(),
                _ => l.to_string(),
            })
            .collect::<Vec<_>>()
            .join("\n");
        let sp = dir.join("sensors_small.toml");
        std::fs::write(&sp, small).expect("write sensors");
        let bag = dir.join("room.mcap");
        let out = humanoid(&[
            "sim",
            "record",
            "--world",
            "room",
            "--duration",
            "4",
            "--seed",
            "3",
            "--sensors",
            s(&sp),
            "--out",
            s(&bag),
        ]);
        assert!(out.status.success(), "sim record: {}", String::from_utf8_lossy(&out.stderr));
        bag
    })
}

/// The first `fraction` of `bag`'s bytes, as a killed writer leaves them.
fn cut(bag: &Path, fraction: f64, to: &Path) {
    let bytes = std::fs::read(bag).expect("read");
    let n = (bytes.len() as f64 * fraction) as usize;
    std::fs::write(to, &bytes[..n]).expect("write");
}

/// What Python's `mcap` reader (the one that needs a summary) finds: messages per topic, summary, profile.
fn python_reads(py: &Path, file: &Path) -> Value {
    let script = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], 'rb') as f:
    reader = make_reader(f, validate_crcs=True)
    summary = reader.get_summary()
    counts = {}
    for schema, channel, message in reader.iter_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    print(json.dumps({
        'profile': reader.get_header().profile,
        'has_summary': summary is not None,
        'summary_messages': summary.statistics.message_count if summary and summary.statistics else None,
        'attachments': len(summary.attachment_indexes) if summary else None,
        'counts': counts,
        'messages': sum(counts.values()),
    }))
"#;
    serde_json::from_str(humanoid_tests::run_python(py, script, &[s(file)]).trim()).expect("json from python")
}

#[test]
fn a_cut_recording_is_read_to_its_damage_and_recovered_whole() {
    let dir = tempfile::tempdir().expect("tempdir");
    let part = dir.path().join("run.mcap.part");
    cut(recording(), 0.6, &part);

    // Our reader: up to the damage.
    let rec = Recording::open(&part).expect("a cut file opens");
    assert!(!rec.is_complete() && rec.damage().is_some());
    let mut it = rec.messages().expect("messages");
    let read = it.by_ref().count() as u64;
    assert!(it.ended_early());
    assert_eq!(read, rec.message_count(), "the scan counts what the iterator yields");
    assert!(rec.count(topics::LIDAR.name) > 10 && rec.count(topics::IMU.name) > 400, "{:?}", rec.topics());

    let info = humanoid(&["log", "info", s(&part), "--json"]);
    assert!(info.status.success(), "{}", String::from_utf8_lossy(&info.stderr));
    let v = json_of(&info);
    assert_eq!(v["complete"], false, "{v}");
    assert_eq!(v["messages"].as_u64(), Some(read), "{v}");
    assert!(v["damage"]["reason"].as_str().is_some_and(|r| r.contains("cut off")), "{v}");
    let text = humanoid(&["log", "info", s(&part)]);
    let stdout = String::from_utf8_lossy(&text.stdout);
    assert!(stdout.contains("INCOMPLETE") && stdout.contains("humanoid log recover"), "{stdout}");

    // The odometry reads it as far as it goes, and says so once.
    let tum = dir.path().join("traj.tum");
    let odom = humanoid(&["slam", "odom", "--json", "--bag", s(&part), "--out", s(&tum)]);
    let stderr = String::from_utf8_lossy(&odom.stderr);
    assert!(odom.status.success(), "slam odom on a cut file: {stderr}");
    assert_eq!(stderr.matches("the recording ends early").count(), 1, "one warning: {stderr}");
    assert!(stderr.contains("run.mcap.part") && stderr.contains("humanoid log recover"), "{stderr}");
    let v = json_of(&odom);
    assert_eq!(v["bag_complete"], false, "{v}");
    assert_eq!(v["lidar_topic"], topics::LIDAR.name, "{v}");
    assert!(v["frames"].as_u64().is_some_and(|n| n > 5), "{v}");

    // Recovered: a complete file with every message read before the damage.
    let rec_out = humanoid(&["log", "recover", s(&part), "--json"]);
    assert!(rec_out.status.success(), "{}", String::from_utf8_lossy(&rec_out.stderr));
    let v = json_of(&rec_out);
    let whole = dir.path().join("run.mcap");
    assert_eq!(v["output"], s(&whole), "the default output drops .part: {v}");
    assert_eq!(v["messages"].as_u64(), Some(read), "{v}");
    assert_eq!(v["input_complete"], false, "{v}");
    assert_eq!(v["attachments"].as_u64(), Some(0), "{v}");
    assert!(v["damage"]["offset"].as_u64().is_some(), "{v}");
    let back = Recording::open(&whole).expect("opens");
    assert!(back.is_complete(), "summary and footer");
    assert_eq!(back.message_count(), read);
    for t in rec.topics() {
        assert_eq!(back.count(&t.topic), rec.count(&t.topic), "{}", t.topic);
        assert_eq!(back.topic(&t.topic).map(|b| &b.metadata), Some(&t.metadata), "QoS kept on {}", t.topic);
    }
    assert_eq!(back.extras().expect("extras"), rec.extras().expect("extras"), "the metadata record kept");
    let text = humanoid(&["log", "info", s(&whole)]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("complete (summary and footer)"));

    // It is there now: not replaced without --force.
    let again = humanoid(&["log", "recover", s(&part)]);
    assert!(!again.status.success());
    let e = String::from_utf8_lossy(&again.stderr);
    assert!(e.contains("run.mcap exists") && e.contains("--force"), "{e}");
    let forced = humanoid(&["log", "recover", s(&part), "--force"]);
    assert!(forced.status.success(), "{}", String::from_utf8_lossy(&forced.stderr));
    let out = String::from_utf8_lossy(&forced.stdout);
    assert!(out.contains("ends early") && out.contains(&format!("{read} messages")), "{out}");

    if let Some(py) = humanoid_tests::python_with(&["mcap"]) {
        let p = python_reads(&py, &whole);
        assert_eq!(p["profile"], "ros2", "{p}");
        assert_eq!(p["has_summary"], true, "{p}");
        assert_eq!(p["summary_messages"].as_u64(), Some(read), "{p}");
        assert_eq!(p["messages"].as_u64(), Some(read), "make_reader reads every message: {p}");
        for t in rec.topics() {
            assert_eq!(p["counts"][&t.topic].as_u64().unwrap_or(0), t.message_count, "{}: {p}", t.topic);
        }
    }
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .expect("dir")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(left.is_empty(), "no temporary file left: {left:?}");
}

#[test]
fn recovering_a_complete_file_keeps_every_message() {
    let dir = tempfile::tempdir().expect("tempdir");
    let bag = recording();
    let out = dir.path().join("copy.mcap");
    // Without --out the output would be the input itself: refused.
    let refused = humanoid(&["log", "recover", s(bag)]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("it is the input"));

    let r = humanoid(&["log", "recover", s(bag), "--out", s(&out), "--json"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v = json_of(&r);
    assert_eq!(v["input_complete"], true, "{v}");
    assert!(v["damage"].is_null(), "{v}");
    let (a, b) = (Recording::open(bag).expect("a"), Recording::open(&out).expect("b"));
    assert!(a.is_complete() && b.is_complete());
    assert_eq!(v["messages"].as_u64(), Some(a.message_count()), "{v}");
    assert_eq!(a.summary(), b.summary(), "same topics, types, QoS, counts and span");
    assert_eq!(a.extras().expect("a"), b.extras().expect("b"));
    let key = |m: msgs::McapMessage| (m.topic, m.log_time, m.sequence, m.data);
    assert!(a.messages().expect("a").map(key).eq(b.messages().expect("b").map(key)), "the same messages");
    if let Some(py) = humanoid_tests::python_with(&["mcap"]) {
        let p = python_reads(&py, &out);
        assert_eq!(p["messages"].as_u64(), Some(a.message_count()), "{p}");
    }
}

#[test]
fn a_file_that_is_not_mcap_is_refused_with_no_output() {
    let dir = tempfile::tempdir().expect("tempdir");
    let notes = dir.path().join("notes.txt.part");
    std::fs::write(&notes, "this is not a recording\n").expect("write");
    for args in [
        vec!["log", "recover", s(&notes)],
        vec!["log", "info", s(&notes)],
        vec!["slam", "odom", "--bag", s(&notes), "--out", "/dev/null"],
    ] {
        let out = humanoid(&args);
        assert!(!out.status.success(), "{args:?}");
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(e.contains("notes.txt.part") && e.contains("not an MCAP file"), "{args:?}: {e}");
    }
    let files: Vec<_> = std::fs::read_dir(dir.path()).expect("dir").filter_map(|e| e.ok()).map(|e| e.path()).collect();
    assert_eq!(files, [notes], "no output, no temporary file");
}
