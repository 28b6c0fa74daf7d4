//! A picture that cannot be written (a missing folder) is refused before the command's work, with an error that
//! names the path, never a panic; the pictures themselves are checked where each command's test runs it.

use std::process::Command;

#[test]
fn unwritable_picture_paths_are_refused_up_front() {
    let dir = tempfile::tempdir().expect("tempdir");
    let bad = dir.path().join("no such folder").join("out.png");
    let bad_s = bad.to_string_lossy().into_owned();
    let missing = dir.path().join("missing").to_string_lossy().into_owned();
    let cases: Vec<Vec<&str>> = vec![
        vec!["walk", "--sim", "--steps", "2", "--plot", &bad_s],
        vec!["servo", "bench", "--sim", "--cycles", "5", "--no-pacing", "--plot", &bad_s],
        // The recording does not exist either: the picture's path is checked first.
        vec!["slam", "odom", "--bag", &missing, "--out", &missing, "--plot", &bad_s],
        vec![
            "calib",
            "lidar-camera",
            "--cloud",
            &missing,
            "--image",
            &missing,
            "--intrinsics",
            &missing,
            "--init",
            &missing,
            "--out",
            &missing,
            "--overlay",
            &bad_s,
        ],
    ];
    for args in &cases {
        let t0 = std::time::Instant::now();
        let out = Command::new(env!("CARGO_BIN_EXE_humanoid")).args(args).output().expect("humanoid runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(err.contains(&bad_s), "{args:?}: the error names the path: {err}");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        // Refused before the walk or the bench ran.
        assert!(t0.elapsed().as_secs_f64() < 5.0, "{args:?}: took {:?}", t0.elapsed());
    }
    assert!(!bad.parent().expect("parent").exists());
}
