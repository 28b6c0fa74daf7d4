//! Targetless calibration on synthetic scenes with the true extrinsic.

#[path = "calib_scene.rs"]
mod calib_scene;

use std::sync::OnceLock;
use std::time::Instant;

use calib::edges2d::{ImageEdges, detect_image_edges};
use calib::{CalibConfig, LidarFeatures, extract_features};
use calib_scene::{SynthScene, build, errors, perturb};

struct Prepared {
    s: SynthScene,
    cfg: CalibConfig,
    features: LidarFeatures,
    edges: ImageEdges,
}

fn room() -> &'static Prepared {
    static P: OnceLock<Prepared> = OnceLock::new();
    P.get_or_init(|| {
        let t = Instant::now();
        let s = build("config/worlds/calib_corner.toml", 0.0, 0.0, 0.0, 50, 2);
        eprintln!("scene: {} points, {:.1} s", s.cloud.len(), t.elapsed().as_secs_f64());
        let cfg = CalibConfig::default();
        let t = Instant::now();
        let features = extract_features(&s.cloud, &cfg, true).expect("features");
        eprintln!(
            "features: {} geometric, {} intensity ({} large planes), {:.2} s",
            features.geometric,
            features.intensity,
            features.large_planes,
            t.elapsed().as_secs_f64()
        );
        let edges = detect_image_edges(&s.gray, &cfg.image).expect("edges");
        eprintln!("image edges: {}", edges.map.points.len());
        Prepared { s, cfg, features, edges }
    })
}

#[test]
fn twenty_perturbed_trials_converge() {
    let p = room();
    let quiet = |_: &str, _: f64| {};
    let r0 = calib::calibrate_with_features(&p.features, &p.edges, &p.s.intrinsics, &p.s.truth, &p.cfg, &quiet)
        .expect("from truth");
    let (er, et) = errors(&r0.t_camera_lidar, &p.s.truth);
    eprintln!(
        "from the truth: {er:.4}° {:.2} mm rmse {:.3} px matched {} (g {} i {})",
        et * 1e3,
        r0.rmse_px,
        r0.matched_points,
        r0.matched_geometric,
        r0.matched_intensity
    );
    let res: Vec<(f64, f64, f64, bool, usize, usize, bool)> = par_map(20, |k| {
        let init = perturb(
            &p.s.truth,
            5.0 * (0.3 + 0.7 * ((k * 7 % 20) as f64 / 19.0)),
            0.10 * (0.3 + 0.7 * ((k * 13 % 20) as f64 / 19.0)),
            100 + k,
        );
        match calib::calibrate_with_features(&p.features, &p.edges, &p.s.intrinsics, &init, &p.cfg, &quiet) {
            Ok(r) => {
                let (er, et) = errors(&r.t_camera_lidar, &p.s.truth);
                let ends: Vec<String> = r
                    .start_outcomes
                    .iter()
                    .map(|(t, n, rmse)| {
                        let (a, b) = errors(t, &p.s.truth);
                        format!("{a:.3}°/{:.1}mm/{n}/{rmse:.3}px", b * 1e3)
                    })
                    .collect();
                eprintln!("trial {k} starts: {}", ends.join("  "));
                (er, et, r.rmse_px, r.converged, r.matched_points, r.starts_agreeing, r.init_basin)
            }
            Err(e) => {
                eprintln!("trial {k}: {e}");
                (f64::INFINITY, f64::INFINITY, f64::INFINITY, false, 0, 0, false)
            }
        }
    });
    for (k, r) in res.iter().enumerate() {
        eprintln!(
            "trial {k}: {:.4}° {:.2} mm {:.3} px converged {} matched {} agreeing starts {} from-init basin {}",
            r.0,
            r.1 * 1e3,
            r.2,
            r.3,
            r.4,
            r.5,
            r.6
        );
    }
    // The floor: 19 of 20 within 0.05°, 5 mm and 0.3 px (RMSE over the inliers of the last, 0.7 px gate).
    let ok = |r: &(f64, f64, f64, bool, usize, usize, bool)| r.0 <= 0.05 && r.1 <= 0.005 && r.2 <= 0.3;
    let good = res.iter().filter(|r| ok(r)).count();
    assert!(good >= 19, "{good} of 20 trials within 0.05°, 5 mm, 0.3 px");
    // No false convergence: whatever reports `converged` is right.
    for (k, r) in res.iter().enumerate() {
        assert!(
            !r.3 || (r.0 <= 0.05 && r.1 <= 0.005),
            "trial {k} reports converged {:.3}° {:.1} mm off",
            r.0,
            r.1 * 1e3
        );
    }
    // The largest starts do fall into false basins on their own; the pose search and multi-start rescue them.
    let rescued = res.iter().filter(|r| !r.6 && ok(r)).count();
    assert!(rescued >= 1, "no trial needed the multi-start (the test no longer exercises it)");
}

fn murals() -> &'static Prepared {
    static P: OnceLock<Prepared> = OnceLock::new();
    P.get_or_init(|| {
        let s = build("config/worlds/calib_murals.toml", 0.0, 0.0, 0.0, 30, 2);
        let cfg = CalibConfig::default();
        let features = extract_features(&s.cloud, &cfg, true).expect("features");
        let edges = detect_image_edges(&s.gray, &cfg.image).expect("edges");
        Prepared { s, cfg, features, edges }
    })
}

#[test]
fn intensity_edges_beat_geometry_alone_in_a_texture_rich_geometry_poor_scene() {
    let p = murals();
    let geometric_only = LidarFeatures {
        edges: p.features.edges.iter().copied().filter(|e| e.kind == calib::EdgeKind::Geometric).collect(),
        intensity: 0,
        ..p.features.clone()
    };
    eprintln!("murals: {} geometric, {} intensity edges", p.features.geometric, p.features.intensity);
    let quiet = |_: &str, _: f64| {};
    let score = |f: &LidarFeatures, k: u64| -> (f64, f64) {
        let init = perturb(&p.s.truth, 3.0, 0.06, 500 + k);
        match calib::calibrate_with_features(f, &p.edges, &p.s.intrinsics, &init, &p.cfg, &quiet) {
            Ok(r) => {
                let ends: Vec<String> = r
                    .start_outcomes
                    .iter()
                    .map(|(t, n, rmse)| {
                        let (a, b) = errors(t, &p.s.truth);
                        format!("{a:.3}°/{:.1}mm/{n}/{rmse:.3}px", b * 1e3)
                    })
                    .collect();
                eprintln!("murals {k} (geometric only: {}) starts: {}", f.intensity == 0, ends.join("  "));
                errors(&r.t_camera_lidar, &p.s.truth)
            }
            Err(e) => {
                eprintln!("geometry only, trial {k}: {e}");
                (f64::INFINITY, f64::INFINITY)
            }
        }
    };
    let with: Vec<(f64, f64)> = par_map(4, |k| score(&p.features, k));
    let without: Vec<(f64, f64)> = par_map(4, |k| score(&geometric_only, k));
    eprintln!("with intensity {with:?}\nwithout {without:?}");
    // The posters repeat (checker, stripes): from 3°/6 cm every start ends in some neighbouring period (1.5–3.6° off
    // today), so only the comparison is asserted: with intensity edges every start lands nearer than the best
    // geometry-only one, and the mean error is less than half.
    let worst_with = with.iter().map(|x| x.0).fold(0.0, f64::max);
    let best_without = without.iter().map(|x| x.0).fold(f64::INFINITY, f64::min);
    assert!(worst_with < best_without, "with intensity up to {worst_with:.2}° off, without from {best_without:.2}°");
    let mean = |v: &[(f64, f64)]| v.iter().map(|x| x.0 + 10.0 * x.1.min(1.0)).sum::<f64>() / v.len() as f64;
    assert!(mean(&with) < 0.5 * mean(&without), "with {} vs without {}", mean(&with), mean(&without));
}

#[test]
fn projection_agrees_with_opencv() {
    let Some(py) = humanoid_tests::python_with(&["cv2", "numpy"]) else { return };
    let p = room();
    let proj = calib::solve::Projector::new(&p.s.intrinsics);
    let t = p.s.truth;
    let pts: Vec<_> = p.features.edges.iter().step_by(37).take(200).map(|e| e.p).collect();
    let mut ours = Vec::new();
    let mut rows = Vec::new();
    for q in &pts {
        if let Some(uv) = proj.project(&(t * q).coords) {
            ours.push(uv);
            rows.push(format!("[{},{},{}]", q.x, q.y, q.z));
        }
    }
    let c = p.s.intrinsics;
    let rv = t.rotation.scaled_axis();
    let tv = t.translation.vector;
    let script = format!(
        "import cv2, numpy as np\nP = np.array([{}], dtype=np.float64)\nK = np.array([[{},0,{}],[0,{},{}],[0,0,1]])\n\
         d = np.array({:?})\nuv, _ = cv2.projectPoints(P, np.array([{},{},{}]), np.array([{},{},{}]), K, d)\n\
         print(' '.join('%.9f %.9f' % (a, b) for a, b in uv.reshape(-1, 2)))",
        rows.join(","),
        c.fx,
        c.cx,
        c.fy,
        c.cy,
        c.distortion,
        rv.x,
        rv.y,
        rv.z,
        tv.x,
        tv.y,
        tv.z
    );
    let out = humanoid_tests::run_python(&py, &script, &[]);
    let v: Vec<f64> = out.split_whitespace().map(|x| x.parse().expect("number")).collect();
    assert_eq!(v.len(), 2 * ours.len());
    let worst = ours
        .iter()
        .enumerate()
        .map(|(i, uv)| ((uv.x - v[2 * i]).powi(2) + (uv.y - v[2 * i + 1]).powi(2)).sqrt())
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "worst difference from cv2.projectPoints {worst} px over {} points", ours.len());
}

#[test]
fn bad_inputs_give_clear_errors() {
    let p = room();
    let cfg = &p.cfg;
    // An image without edges.
    let blank = calib::io::Gray { width: 640, height: 480, data: vec![120; 640 * 480] };
    let e = detect_image_edges(&blank, &cfg.image).unwrap_err().to_string();
    assert!(e.starts_with("image:") && e.contains("edge pixels"), "{e}");
    // A cloud with no planes.
    let mut noise = calib::Cloud::default();
    let mut s = 7u64;
    for _ in 0..20_000 {
        let mut r = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        noise.push_checked(3.0 + 4.0 * r(), 4.0 * r(), 4.0 * r(), 50.0);
    }
    let e = extract_features(&noise, cfg, true).unwrap_err().to_string();
    assert!(e.starts_with("cloud:") && e.contains("no edges"), "{e}");
    // An initial guess that puts no point into the image.
    let back = nalgebra::Isometry3::from_parts(
        p.s.truth.translation,
        nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::y_axis(), std::f64::consts::PI)
            * p.s.truth.rotation,
    );
    let quiet = |_: &str, _: f64| {};
    let e = calib::calibrate_with_features(&p.features, &p.edges, &p.s.intrinsics, &back, cfg, &quiet)
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("initial extrinsic:") && e.contains("0 of"), "{e}");
}

/// `f(0..n)` on the available cores (the calibration inside uses rayon as well).
fn par_map<T: Send>(n: u64, f: impl Fn(u64) -> T + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism().map(|t| t.get()).unwrap_or(2).min(n as usize).max(1);
    let mut out: Vec<(u64, T)> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..threads)
            .map(|t| {
                let f = &f;
                sc.spawn(move || (0..n).filter(|k| *k as usize % threads == t).map(|k| (k, f(k))).collect::<Vec<_>>())
            })
            .collect();
        hs.into_iter().flat_map(|h| h.join().expect("trial thread")).collect()
    });
    out.sort_by_key(|x| x.0);
    out.into_iter().map(|x| x.1).collect()
}
