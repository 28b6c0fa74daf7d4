//! `humanoid slam map --rgbd` on real RGB-D frames: Microsoft's 7-Scenes "redkitchen" (../shared/data/
//! sevenscenes_redkitchen: a Kinect v1, 640×480, 16-bit depth in mm, KinectFusion camera-to-world poses, colour and
//! depth not registered), mapped at 320×240 from the camera's own depth. Checked: with the data set's poses moved
//! 2 cm / 0.6° per frame as priors the held-out frames (never mapped) render above a floor and tracking pulls the poses
//! back; with no prior at all (the map's own tracking from a constant-velocity guess, SplaTAM's setting) the ATE
//! against the data set's poses stays within 2 cm; the same frames laid out as a TUM RGB-D folder (depth at 5000 per
//! metre, rgb.txt/depth.txt/groundtruth.txt) read and map alike; bad input is refused by name.
//!
//! The colour and depth intrinsics are the third-party estimate the data's README quotes (colour fx 532.57, fy
//! 531.54; depth 598.84, 587.62): with the data set's documented 585 for both, the same run renders its held-out
//! frames 1.5 dB worse and tracking pulls the exact poses 0.57° away (0.24° with these), see docs/gaussian-map.md.

use std::path::{Path, PathBuf};
use std::process::Command;

const K: [&str; 4] = ["--colour-intrinsics", "532.57,531.54,320,240", "--depth-intrinsics", "598.84,587.62,320,240"];

fn data() -> PathBuf {
    humanoid_tests::shared_dir().join("data/sevenscenes_redkitchen")
}

fn map(args: &[&str], out: &Path) -> Result<serde_json::Value, String> {
    let res = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .current_dir(humanoid_tests::workspace_root())
        .args(["slam", "map", "--json", "--scale", "0.5"])
        .args(args)
        .arg("--out-dir")
        .arg(out)
        .output()
        .expect("runs");
    if !res.status.success() {
        return Err(String::from_utf8_lossy(&res.stderr).into_owned());
    }
    serde_json::from_slice(&res.stdout).map_err(|e| format!("{e}: {}", String::from_utf8_lossy(&res.stdout)))
}

fn f(j: &serde_json::Value, path: &[&str]) -> f64 {
    path.iter().fold(j, |v, k| &v[*k]).as_f64().unwrap_or_else(|| panic!("{path:?} in {j}"))
}

#[test]
fn real_rgbd_frames_map_from_perturbed_priors() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("out");
    let d = data();
    let mut args = vec!["--rgbd", d.to_str().expect("utf-8"), "--max-frames", "48", "--prior-noise", "0.02,0.6"];
    args.extend(K);
    let j = map(&args, &out).expect("maps");
    eprintln!("{j:#}");
    assert_eq!((j["frames"].as_u64(), j["heldout_frames"].as_u64()), (Some(48), Some(6)), "{j}");
    assert_eq!(j["depth_source"], "depth camera (reprojected into the colour camera)");
    // Measured 24.1 dB (SplaTAM's TUM figures are 22–24.5 dB on training views).
    assert!(f(&j, &["psnr_db"]) >= 23.0, "held-out PSNR {}", j["psnr_db"]);
    // Training views render better than held-out ones, and are reported apart.
    assert!(f(&j, &["training_views", "psnr_db"]) > f(&j, &["psnr_db"]), "{j}");
    assert_eq!(j["training_views"]["frames"], 9, "every 5th of 42 mapped frames");
    // Measured 2.0 cm / 0.60° -> 1.09 cm / 0.43° (against the data set's own KinectFusion poses, not a truth).
    let err = |which: &str, unit: &str| f(&j, &["pose_error_vs_truth", which, unit]);
    assert!(err("tracked", "rot_deg") < 0.8 * err("prior", "rot_deg"), "{}", j["pose_error_vs_truth"]);
    assert!(err("tracked", "trans_cm") < 0.7 * err("prior", "trans_cm"), "{}", j["pose_error_vs_truth"]);
    assert!(f(&j, &["ate", "rmse_cm"]) < 1.5, "{}", j["ate"]);
    // Every depth pixel came from the camera; none from a LiDAR.
    assert_eq!(j["depth_pixels"]["lidar_only"], 0);
    for e in std::fs::read_dir(out.join("heldout")).expect("heldout") {
        let p = e.expect("entry").path();
        let img = image::open(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(img.width() >= 320, "{}", p.display());
    }
    assert_eq!(std::fs::read_dir(out.join("heldout")).expect("heldout").count(), 12, "render + comparison each");
    let traj = slam::eval::traj::read_tum(&out.join("trajectory.tum")).expect("trajectory.tum reads");
    assert_eq!(traj.len(), 48);
}

#[test]
fn real_rgbd_frames_track_without_any_prior() {
    let dir = tempfile::tempdir().expect("tmp");
    let d = data();
    // 44 frames: from about frame 34 on this tracking no longer corrects the constant-velocity guess at 320×240 and
    // the error grows each frame (docs/gaussian-map.md: the own-tracking floor over 300 frames is not met). The run
    // must then say so and keep its map: the lost frames are neither mapped nor scored, and without a prior every
    // frame after the first lost one is lost.
    let mut args = vec!["--rgbd", d.to_str().expect("utf-8"), "--max-frames", "44", "--no-odometry"];
    args.extend(K);
    let j = map(&args, &dir.path().join("out")).expect("maps");
    eprintln!("{j:#}");
    assert_eq!(j["prior"], "none (constant velocity)");
    let lost: Vec<bool> = j["per_frame"].as_array().expect("per_frame").iter().map(|f| f["lost"] == true).collect();
    assert_eq!(lost.len(), 44);
    let first = lost.iter().position(|&l| l).unwrap_or(lost.len());
    assert!(first >= 30, "tracking kept only {first} frames");
    assert!(lost[first..].iter().all(|&l| l), "a frame after a lost one was tracked from nothing: {lost:?}");
    assert_eq!(j["lost_frames"].as_u64(), Some((lost.len() - first) as u64));
    assert!(j["gaussians"].as_u64().is_some_and(|g| g < 150_000), "the map grew from lost frames: {}", j["gaussians"]);
    // Over the frames it kept: ATE within the 2 cm, and the map renders the held-out ones well.
    assert_eq!(j["ate"]["poses"].as_u64(), Some(first as u64));
    assert!(f(&j, &["ate", "rmse_cm"]) <= 2.0, "ATE {}", j["ate"]);
    assert!(f(&j, &["psnr_db"]) >= 24.0, "held-out PSNR {}", j["psnr_db"]);
}

/// The first frames of the kitchen written as TUM RGB-D writes a sequence.
fn as_tum(dir: &Path, frames: usize) -> PathBuf {
    let root = dir.join("rgbd_dataset_kitchen");
    std::fs::create_dir_all(root.join("rgb")).expect("mkdir");
    std::fs::create_dir_all(root.join("depth")).expect("mkdir");
    let seq = slam::eval::rgbd::RgbdSequence::open(&data()).expect("7-Scenes opens");
    let (mut rgb, mut depth, mut gt) = (String::new(), String::new(), String::new());
    for (i, e) in seq.entries.iter().take(frames).enumerate() {
        let t = 1000.0 + i as f64 / 30.0;
        std::fs::copy(&e.colour, root.join(format!("rgb/{t:.6}.jpg"))).expect("copy");
        let d = image::open(&e.depth).expect("depth").into_luma16();
        let d5 = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(d.width(), d.height(), |u, v| {
            let mm = d.get_pixel(u, v).0[0];
            image::Luma([if mm == u16::MAX { 0 } else { mm.saturating_mul(5) }])
        });
        // TUM's depth is stamped a few ms from its colour.
        let td = t + 0.004;
        d5.save(root.join(format!("depth/{td:.6}.png"))).expect("png");
        rgb.push_str(&format!("{t:.6} rgb/{t:.6}.jpg\n"));
        depth.push_str(&format!("{td:.6} depth/{td:.6}.png\n"));
        let p = e.t_world_camera.expect("pose");
        let (x, q) = (p.translation.vector, p.rotation.coords);
        gt.push_str(&format!("{t:.6} {} {} {} {} {} {} {}\n", x.x, x.y, x.z, q.x, q.y, q.z, q.w));
    }
    std::fs::write(root.join("rgb.txt"), format!("# color images\n{rgb}")).expect("rgb.txt");
    std::fs::write(root.join("depth.txt"), format!("# depth maps\n{depth}")).expect("depth.txt");
    std::fs::write(root.join("groundtruth.txt"), format!("# timestamp tx ty tz qx qy qz qw\n{gt}")).expect("gt");
    root
}

#[test]
fn a_tum_rgbd_folder_maps_like_the_same_frames_from_7_scenes() {
    let dir = tempfile::tempdir().expect("tmp");
    let tum = as_tum(dir.path(), 12);
    let d = data();
    let mut seven = vec!["--rgbd", d.to_str().expect("utf-8"), "--max-frames", "12"];
    seven.extend(["--colour-intrinsics", "532.57,531.54,320,240", "--depth-intrinsics", "532.57,531.54,320,240"]);
    let a = map(&seven, &dir.path().join("a")).expect("7-Scenes maps");
    // TUM's depth is registered to its colour: the 7-Scenes run takes one K for both too.
    let t = map(
        &["--rgbd", tum.to_str().expect("utf-8"), "--colour-intrinsics", "532.57,531.54,320,240"],
        &dir.path().join("t"),
    )
    .expect("TUM maps");
    assert!(t["input"].as_str().is_some_and(|s| s.starts_with("TUM RGB-D")), "{t}");
    assert_eq!(t["frames"], 12);
    // The same frames, depth at 5000 per metre instead of 1000: the same map to within float rounding.
    assert!((f(&a, &["psnr_db"]) - f(&t, &["psnr_db"])).abs() < 0.05, "{} vs {}", a["psnr_db"], t["psnr_db"]);
    assert!((f(&a, &["ate", "rmse_cm"]) - f(&t, &["ate", "rmse_cm"])).abs() < 0.05);
}

#[test]
fn bad_rgbd_input_is_refused_by_name() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("out");
    let e = map(&["--rgbd", dir.path().to_str().expect("utf-8")], &out).unwrap_err();
    assert!(e.contains("neither a TUM RGB-D folder"), "{e}");
    let d = data();
    let d = d.to_str().expect("utf-8");
    let e = map(&["--rgbd", d, "--prior-noise", "0.02"], &out).unwrap_err();
    assert!(e.contains("--prior-noise"), "{e}");
    let e = map(&["--rgbd", d, "--depth", "lidar"], &out).unwrap_err();
    assert!(e.contains("only the camera's depth"), "{e}");
    let e = map(&["--rgbd", d, "--depth-intrinsics", "0,587,320,240"], &out).unwrap_err();
    assert!(e.contains("--depth-intrinsics") && e.contains("> 0"), "{e}");
    let e = map(&["--rgbd", d, "--bag", "x.mcap"], &out).unwrap_err();
    assert!(e.contains("cannot be used with"), "{e}");
    // A corrupt depth image names its file.
    let broken = dir.path().join("broken");
    std::fs::create_dir_all(&broken).expect("mkdir");
    for ext in ["color.jpg", "pose.txt"] {
        std::fs::copy(Path::new(d).join(format!("frame-000000.{ext}")), broken.join(format!("frame-000000.{ext}")))
            .expect("copy");
    }
    std::fs::write(broken.join("frame-000000.depth.png"), b"\x89PNG not really").expect("write");
    let e = map(&["--rgbd", broken.to_str().expect("utf-8")], &out).unwrap_err();
    assert!(e.contains("frame-000000.depth.png"), "{e}");
}
