//! Real data: OpenCalib's LiDAR–camera pairs (../shared/data/pjlab_lidar2camera_*): the PCD readers (ascii and
//! binary_compressed/LZF) and the camera model against the toolbox's reference extrinsic, and the dense
//! (correspondence-free) calibration of one spinning-LiDAR frame on both pairs. From the reference turned by 2° and
//! moved by 5 cm it brings the ROTATION back within the 0.3° on the auto pair; the translation is not
//! estimated from one frame (a 3 cm shift moves the median edge by ≈2 px there, and the score's own translation
//! peak, with the rotation re-optimised, lies ≥ 5 cm from the reference: both asserted below), so the 3 cm
//! is not met: see the issue report.

use std::path::{Path, PathBuf};

use calib::io;
use msgs::CameraIntrinsics;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("json file")).expect("json")
}

fn data(name: &str) -> PathBuf {
    humanoid_tests::shared_dir().join("data").join(name)
}

/// The toolbox's camera JSON as our camera model (the image's own size).
pub fn intrinsics(dir: &Path, width: u32, height: u32) -> CameraIntrinsics {
    let j = json(&dir.join("center_camera-intrinsic.json"));
    let p = &j["center_camera-intrinsic"]["param"];
    let k = &p["cam_K"]["data"];
    let d: Vec<f64> =
        p["cam_dist"]["data"][0].as_array().expect("dist").iter().map(|v| v.as_f64().expect("f64")).collect();
    let mut dist = [0.0; 5];
    for (s, v) in dist.iter_mut().zip(&d) {
        *s = *v;
    }
    let f = |r: usize, c: usize| k[r][c].as_f64().expect("K");
    CameraIntrinsics { width, height, fx: f(0, 0), fy: f(1, 1), cx: f(0, 2), cy: f(1, 2), distortion: dist }
}

pub fn reference(dir: &Path) -> Isometry3<f64> {
    let j = json(&dir.join("top_center_lidar-to-center_camera-extrinsic.json"));
    let m = &j["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"];
    let f = |r: usize, c: usize| m[r][c].as_f64().expect("T");
    let r = Matrix3::new(f(0, 0), f(0, 1), f(0, 2), f(1, 0), f(1, 1), f(1, 2), f(2, 0), f(2, 1), f(2, 2));
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Isometry3::from_parts(Translation3::new(f(0, 3), f(1, 3), f(2, 3)), rot)
}

#[test]
fn real_clouds_read_in_every_pcd_encoding() {
    // binary_compressed (LZF) and ascii PCDs of the toolbox, against their headers and the projection of the
    // reference extrinsic (about an eighth of a spinning LiDAR's points fall into the front camera).
    for (name, file, header_points) in
        [("pjlab_lidar2camera_auto", "calib.pcd", 85_546usize), ("pjlab_lidar2camera_manual", "0.pcd", 78_238)]
    {
        let dir = data(name);
        let cloud = io::read_cloud(&dir.join(file)).expect("cloud");
        assert!(cloud.len() <= header_points && cloud.len() > header_points * 9 / 10, "{name}: {}", cloud.len());
        let image =
            io::read_image(&dir.join(if name.ends_with("auto") { "calib.png" } else { "0.png" })).expect("image");
        let cam = intrinsics(&dir, image.width, image.height);
        let proj = calib::solve::Projector::new(&cam);
        let t = reference(&dir);
        let n = cloud
            .points
            .iter()
            .filter(|p| proj.project(&(t * p.p()).coords).is_some_and(|uv| proj.inside(&uv, 0.0)))
            .count();
        let imax = cloud.points.iter().map(|p| p.intensity).fold(0f32, f32::max);
        eprintln!("{name}: {} points, {n} in the image, intensity up to {imax}", cloud.len());
        assert!(n > cloud.len() / 20 && imax > 10.0, "{name}: {n} points in view");
    }
}

/// The manual pair's reference: the toolbox README's tuned value (see ../shared/data/README.md).
fn manual_tuned() -> Isometry3<f64> {
    let r =
        Matrix3::new(0.0121008, -0.999863, -0.0112902, 0.0133341, 0.0114512, -0.999846, 0.999838, 0.0119484, 0.0134707);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Isometry3::from_parts(Translation3::new(0.0134153, -0.352602, -0.575013), rot)
}

struct Pair {
    features: calib::LidarFeatures,
    edges: calib::ImageEdges,
    cam: CameraIntrinsics,
    reference: Isometry3<f64>,
}

fn pair(auto: bool, cfg: &calib::CalibConfig) -> Pair {
    let dir = data(if auto { "pjlab_lidar2camera_auto" } else { "pjlab_lidar2camera_manual" });
    let cloud = io::read_cloud(&dir.join(if auto { "calib.pcd" } else { "0.pcd" })).expect("cloud");
    let image = io::read_image(&dir.join(if auto { "calib.png" } else { "0.png" })).expect("image");
    let gray = io::Gray::from_image(&image).expect("rgb");
    let cam = intrinsics(&dir, image.width, image.height);
    let reference = if auto { reference(&dir) } else { manual_tuned() };
    let features = calib::extract_features(&cloud, cfg, true).expect("features");
    let edges = calib::detect_image_edges(&gray, &cfg.image).expect("image edges");
    Pair { features, edges, cam, reference }
}

fn err(t: &Isometry3<f64>, reference: &Isometry3<f64>) -> (f64, f64) {
    (
        t.rotation.angle_to(&reference.rotation).to_degrees(),
        (t.translation.vector - reference.translation.vector).norm(),
    )
}

/// The reference turned by 2° about `axis` and moved by 5 cm along `shift` (fixed directions, no randomness).
fn perturbed(reference: &Isometry3<f64>, axis: Vector3<f64>, shift: Vector3<f64>) -> Isometry3<f64> {
    let dr = UnitQuaternion::from_scaled_axis(axis.normalize() * 2f64.to_radians());
    Isometry3::from_parts((reference.translation.vector + shift.normalize() * 0.05).into(), dr * reference.rotation)
}

fn trials() -> [(Vector3<f64>, Vector3<f64>); 4] {
    [
        (Vector3::new(1.0, -1.0, 0.5), Vector3::new(0.03, -0.03, 0.025)),
        (Vector3::new(-0.3, 0.2, 1.0), Vector3::new(-0.04, 0.0, 0.03)),
        (Vector3::new(0.1, 1.0, -0.4), Vector3::new(0.0, 0.045, -0.02)),
        (Vector3::new(-1.0, -0.2, -0.3), Vector3::new(-0.02, -0.04, -0.03)),
    ]
}

/// Pixel motion (median over the weighted ring steps in view at the reference) of a turn and of a shift along each
/// camera axis.
fn median_motion(p: &Pair, turn_deg: f64, shift_m: f64) -> ([f64; 3], [f64; 3]) {
    let proj = calib::solve::Projector::new(&p.cam);
    let pts: Vec<(Vector3<f64>, nalgebra::Vector2<f64>)> = p
        .features
        .dense
        .iter()
        .filter_map(|d| {
            let pc = (p.reference * d.p).coords;
            proj.project(&pc).filter(|uv| proj.inside(uv, 0.0)).map(|uv| (pc, uv))
        })
        .collect();
    let median = |f: &dyn Fn(&Vector3<f64>) -> Vector3<f64>| {
        let mut m: Vec<f64> = pts.iter().filter_map(|(pc, uv)| proj.project(&f(pc)).map(|q| (q - uv).norm())).collect();
        m.sort_by(f64::total_cmp);
        m.get(m.len() / 2).copied().unwrap_or(0.0)
    };
    let mut rot = [0.0; 3];
    let mut tr = [0.0; 3];
    for ax in 0..3 {
        let mut w = Vector3::zeros();
        w[ax] = turn_deg.to_radians();
        let q = UnitQuaternion::from_scaled_axis(w);
        rot[ax] = median(&|pc| q * pc);
        tr[ax] = median(&|pc| pc + w.normalize() * shift_m);
    }
    (rot, tr)
}

/// The auto pair (one frame of a 64-ring spinning LiDAR, 1920×1200): the dense score (depth and paint steps along
/// the rings against the image's inverse distance transform) stays at the reference when started there, and from
/// the reference turned by 2° and moved by 5 cm (4 fixed directions) brings the rotation back within the issue's
/// 0.3°, `converged`. The translation is held (the default, `dense.translation = false`): one frame leaves it
/// unobservable at the 3 cm level (a 3 cm shift moves the median step 2–3 px, a 0.3° turn 11 px), so the 5 cm stays
/// — the 3 cm is NOT met.
#[test]
fn a_spinning_lidar_frame_calibrates_its_rotation_densely() {
    // The trials' guesses are 5 cm off and say so: a stated 1σ of 3 cm, the most a translation the frame leaves
    // open may carry and still be written (with the default 10 cm the run cannot decide, asserted at the end).
    let mut cfg = calib::CalibConfig::default();
    cfg.dense.init_sigma_m = 0.03;
    let p = pair(true, &cfg);
    let f = &p.features;
    let in_view = median_motion(&p, 0.3, 0.03);
    eprintln!(
        "{} rings: {} depth + {} intensity ring edges, {} weighted steps; median pixel motion of 0.3° turns {:.1?}, \
         of 3 cm shifts {:.1?} (camera x, y, z)",
        f.rings,
        f.geometric,
        f.intensity,
        f.dense.len(),
        in_view.0,
        in_view.1
    );
    assert!((32..=128).contains(&f.rings), "{} rings", f.rings);
    assert!(f.geometric > 1000 && f.intensity > 300 && f.dense.len() > 5000, "too few ring features");
    // Why the translation is held: across the optical axis 3 cm moves the median step less than a third of what
    // 0.3° does, and along it (z) under a pixel.
    assert!(in_view.1.iter().all(|m| *m < 0.35 * in_view.0[0].min(in_view.0[1])) && in_view.1[2] < 1.5);
    let quiet = |_: &str, _: f64| {};
    let r = calib::calibrate_with_features(f, &p.edges, &p.cam, &p.reference, &cfg, &quiet).expect("from reference");
    let (er, et) = err(&r.t_camera_lidar, &p.reference);
    eprintln!(
        "from the reference: {er:.3}° {:.1} cm, converged {} ({} of {} starts agree), {:.2} s",
        et * 100.0,
        r.converged,
        r.starts_agreeing,
        r.starts,
        r.seconds
    );
    assert_eq!(r.method, "dense");
    assert!(!r.translation_estimated);
    assert!(er <= 0.3 && et <= 0.005 && r.converged, "the reference is left: {er:.3}° {et:.4} m");
    let mut converged = 0;
    for (k, (axis, shift)) in trials().into_iter().enumerate() {
        let init = perturbed(&p.reference, axis, shift);
        let r = calib::calibrate_with_features(f, &p.edges, &p.cam, &init, &cfg, &quiet).expect("calibrate");
        let (er, et) = err(&r.t_camera_lidar, &p.reference);
        eprintln!(
            "trial {k}: {er:.3}° {:.1} cm (start 2°, 5 cm), converged {} ({} of {} starts agree), point-to-line \
             RMSE {:.2} px over {} matches, {:.2} s",
            et * 100.0,
            r.converged,
            r.starts_agreeing,
            r.starts,
            r.rmse_px,
            r.matched_points,
            r.seconds
        );
        assert!(er <= 0.3, "trial {k}: rotation {er:.3}° off");
        // The held translation: the start's, turned with the camera about its centre (≤ 2° of a 0.7 m lever).
        assert!((et - 0.05).abs() <= 0.03, "trial {k}: translation {et:.3} m off");
        converged += usize::from(r.converged);
    }
    assert!(converged >= 3, "{converged} of 4 trials converged");
    // The same start with the default stated σ (10 cm): the translation is the guess's, up to 10 cm off, so the
    // run cannot decide and says which check and why.
    let (axis, shift) = trials()[0];
    let r = calib::calibrate_with_features(
        f,
        &p.edges,
        &p.cam,
        &perturbed(&p.reference, axis, shift),
        &calib::CalibConfig::default(),
        &quiet,
    )
    .expect("calibrate");
    assert!(!r.converged, "a translation kept from a 10 cm guess is not a calibration");
    let failed = r.failed_checks();
    assert!(failed.contains("translation observable") && failed.contains("--init-sigma-m"), "{failed}");
}

/// The manual pair (no ring field: rings from the elevations; its reference is the toolbox README's hand-tuned
/// value). The dense score's own peak, searched from that value, lies ≈0.35° from it (mostly roll about the optical
/// axis), so the 0.3° is not met against it. Asserted: the search's basin — from 2°/5 cm every converged
/// trial ends within 0.15° of the search started at the tuned rotation with the trial's (held) translation (the
/// score's top is a plateau: separate searches end up to ≈0.1° apart) — and all trials end within 0.5° of the
/// tuned value.
#[test]
fn the_manual_pair_converges_to_the_scores_peak() {
    let mut cfg = calib::CalibConfig::default();
    cfg.dense.init_sigma_m = 0.03;
    let p = pair(false, &cfg);
    assert!((32..=128).contains(&p.features.rings) && !p.features.dense.is_empty(), "{} rings", p.features.rings);
    let quiet = |_: &str, _: f64| {};
    let solve = |init: &Isometry3<f64>| {
        calib::calibrate_with_features(&p.features, &p.edges, &p.cam, init, &cfg, &quiet).expect("calibrate")
    };
    let at_ref = solve(&p.reference);
    let (er, et) = err(&at_ref.t_camera_lidar, &p.reference);
    eprintln!("manual, from the tuned value: {er:.3}° {:.1} cm, converged {}", et * 100.0, at_ref.converged);
    assert!(er <= 0.5);
    let mut converged = 0;
    for (k, (axis, shift)) in trials().into_iter().enumerate() {
        let init = perturbed(&p.reference, axis, shift);
        let r = solve(&init);
        let peak = solve(&Isometry3::from_parts(init.translation, p.reference.rotation));
        let (er, et) = err(&r.t_camera_lidar, &p.reference);
        let ep = r.t_camera_lidar.rotation.angle_to(&peak.t_camera_lidar.rotation).to_degrees();
        eprintln!(
            "manual trial {k}: {er:.3}° {:.1} cm from the tuned value, {ep:.3}° from the peak at its translation, \
             converged {} ({} of {} agree)",
            et * 100.0,
            r.converged,
            r.starts_agreeing,
            r.starts
        );
        assert!(er <= 0.5, "trial {k}: {er:.3}° off");
        assert!(!r.converged || ep <= 0.15, "trial {k}: converged {ep:.3}° from the peak");
        converged += usize::from(r.converged);
    }
    assert!(converged >= 2, "{converged} of 4 trials converged");
}

/// Why the translation is held (the measured observability fact behind `dense.translation = false`): on the auto
/// pair, the score with the rotation re-optimised per candidate translation (the rotation hill-climb on the finest
/// three levels, started at the reference rotation) is profiled over camera-frame shifts. A 0.3° turn costs the
/// score many times what a 2 cm shift does (the rotation absorbs most of a shift: far points see it as a turn),
/// only the vertical axis (camera y) peaks within 2 cm of the reference, and over the x–z plane (across and along
/// the optical axis) the score's own peak lies ≥ 5 cm from the reference, by a gain well above the noise between
/// restarts from nearby rotations — so searching the translation would move it away, not towards the 3 cm floor.
#[test]
fn one_frame_does_not_peak_the_translation_at_the_reference() {
    let mut cfg = calib::CalibConfig::default();
    let p = pair(true, &cfg);
    cfg.dense.translation = false;
    let n = cfg.dense.levels.len();
    cfg.dense.levels = cfg.dense.levels[n.saturating_sub(3)..].to_vec();
    let image = calib::dense::DenseImage::new(&p.edges.gray, &cfg.dense);
    let prob = calib::dense::DenseProblem::new(&p.features.dense, &image, &p.cam, &p.reference, &cfg.dense);
    let at = |off: Vector3<f64>, rot: UnitQuaternion<f64>| {
        prob.search(&Isometry3::from_parts((p.reference.translation.vector + off).into(), rot))
    };
    let peak = at(Vector3::zeros(), p.reference.rotation);
    let s0 = peak.score;
    let turn = |ax: usize, deg: f64| {
        let mut w = Vector3::zeros();
        w[ax] = deg.to_radians();
        UnitQuaternion::from_scaled_axis(w)
    };
    // Noise: the same translation, the search started 0.1° about each axis from the reference rotation.
    let restarts: Vec<f64> =
        (0..6).map(|k| at(Vector3::zeros(), turn(k / 2, [-0.1, 0.1][k % 2]) * p.reference.rotation).score).collect();
    let mean = restarts.iter().sum::<f64>() / 6.0;
    let noise = (restarts.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / 6.0).sqrt();
    // The rotation's contrast: the mean drop 0.3° either way about each axis from the peak (not re-optimised).
    let turn_drop = (0..6)
        .map(|k| {
            let t = Isometry3::from_parts(peak.t.translation, turn(k / 2, [-0.3, 0.3][k % 2]) * peak.t.rotation);
            s0 - prob.score_at(&t, usize::MAX)
        })
        .sum::<f64>()
        / 6.0;
    let mut profiles = [[0.0; 5]; 3];
    for (ax, prof) in profiles.iter_mut().enumerate() {
        for (k, s) in prof.iter_mut().enumerate() {
            let mut off = Vector3::zeros();
            off[ax] = (k as f64 - 2.0) * 0.02;
            *s = if k == 2 { s0 } else { at(off, p.reference.rotation).score } - s0;
        }
    }
    let shift_change = profiles.iter().map(|pr| pr[1].abs().max(pr[3].abs())).fold(0.0, f64::max);
    let argmax =
        |pr: &[f64; 5]| (0..5).max_by(|&a, &b| pr[a].total_cmp(&pr[b])).map_or(0.0, |k| (k as f64 - 2.0) * 0.02);
    let mut best = (f64::MIN, Vector3::zeros());
    for i in -2..=5 {
        for j in -3..=2 {
            let off = Vector3::new(f64::from(i) * 0.02, 0.0, f64::from(j) * 0.02);
            let s = if i == 0 && j == 0 { s0 } else { at(off, p.reference.rotation).score };
            if s > best.0 {
                best = (s, off);
            }
        }
    }
    eprintln!(
        "{} weighted steps in reach; score {s0:.0} at the reference, restart noise sd {noise:.1}; a 0.3° turn costs \
         {turn_drop:.0}, a 2 cm shift changes it by ≤ {shift_change:.0}; profiles at −4, −2, 0, +2, +4 cm along \
         camera x {:.0?}, y {:.0?}, z {:.0?}; the x–z peak at ({:+.0}, {:+.0}) cm, +{:.0} over the reference",
        prob.points_len(),
        profiles[0],
        profiles[1],
        profiles[2],
        best.1.x * 100.0,
        best.1.z * 100.0,
        best.0 - s0
    );
    assert!(turn_drop > 5.0 * shift_change, "a turn {turn_drop:.0} vs a shift {shift_change:.0}");
    assert!(argmax(&profiles[1]).abs() <= 0.02, "camera y peaks at {:.2} m", argmax(&profiles[1]));
    assert!(best.1.norm() >= 0.05, "the x–z peak {:.3?} m is near the reference", best.1);
    assert!(best.0 - s0 > 5.0 * noise.max(1.0), "the x–z peak's gain {:.0} is within noise {noise:.1}", best.0 - s0);
}
