//! Our trajectory metrics equal evo's on the same TUM files within 1e-6: ATE (`evo_ape tum gt est -a`), RPE per
//! metre (`evo_rpe … -a --delta 1 --delta_unit m --all_pairs`, translation and angle) and between consecutive
//! frames (`evo_rpe … -a`), on a drifting, misaligned estimate of a walking-like trajectory.

use std::path::Path;
use std::process::Command;

use msgs::{Stamp, Trajectory};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use slam::eval::traj;

fn walk(t: f64) -> Isometry3<f64> {
    let w = std::f64::consts::TAU * 2.0 * t;
    Isometry3::from_parts(
        Translation3::new(
            2.0 * (0.1 * t).cos(),
            1.5 * (0.1 * t).sin() + 0.012 * w.sin(),
            0.3 + 0.004 * (2.0 * w).cos(),
        ),
        UnitQuaternion::from_euler_angles(0.035 * w.sin(), 0.05, 0.1 * t + std::f64::consts::FRAC_PI_2),
    )
}

/// Runs an evo command with `--save_results` and returns (rmse, mean, max) from the saved stats.
fn evo(py: &Path, home: &Path, tool: &str, args: &[&str], zip: &Path) -> [f64; 3] {
    let bin = py.parent().expect("venv bin").join(tool);
    let out = Command::new(&bin)
        .args(args)
        .arg("--save_results")
        .arg(zip)
        .env("HOME", home)
        .env("MPLBACKEND", "Agg")
        .output()
        .expect("evo runs");
    assert!(out.status.success(), "{tool} {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    let script = "import sys, json, zipfile\nz = zipfile.ZipFile(sys.argv[1])\ns = json.loads(z.read('stats.json'))\nprint(repr(s['rmse']), repr(s['mean']), repr(s['max']))";
    let text = humanoid_tests::run_python(py, script, &[zip.to_str().expect("utf-8 path")]);
    let v: Vec<f64> = text.split_whitespace().map(|s| s.parse().expect("float")).collect();
    [v[0], v[1], v[2]]
}

#[test]
fn ate_and_rpe_equal_evo() {
    let Some(py) = humanoid_tests::python_with(&["evo"]) else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let home = dir.path().join("home");
    std::fs::create_dir_all(&home).expect("home");

    // Ground truth at 200 Hz; the estimate at 10 Hz with random-walk drift, noise and a rigid offset.
    let mut gt = Trajectory::new("world", "base");
    for i in 0..=12_000 {
        gt.push(Stamp(1_700_000_000_000_000_000 + i * 5_000_000), walk(i as f64 * 0.005));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // Box–Muller standard normal.
    let mut normal = move || {
        let (u, v): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    };
    let offset = Isometry3::new(Vector3::new(0.7, -1.2, 0.05), Vector3::new(0.01, -0.02, 0.8));
    let mut drift = Vector3::zeros();
    let mut yaw = 0.0;
    let mut est = Vec::new();
    for k in 0..600 {
        let t = Stamp(1_700_000_000_000_000_000 + k * 100_000_000 + 99_990_000);
        let Some(g) = gt.at(t) else { continue };
        drift += Vector3::new(normal(), normal(), 0.3 * normal()) * 0.002;
        yaw += 0.0005 * normal();
        let jitter = Vector3::new(normal(), normal(), normal()) * 0.003;
        let e =
            Isometry3::from_parts(Translation3::from(drift + jitter), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw));
        est.push((t, offset * e * g));
    }
    // evo associates by nearest stamp: give it the ground truth interpolated at the estimate's times, as we use it.
    let gt_at: Vec<(Stamp, Isometry3<f64>)> = est.iter().filter_map(|(t, _)| gt.at(*t).map(|g| (*t, g))).collect();
    let (gt_path, est_path) = (dir.path().join("gt.tum"), dir.path().join("est.tum"));
    traj::write_tum(&gt_path, &gt_at).expect("write gt");
    traj::write_tum(&est_path, &est).expect("write est");

    // Ours, from the files as written.
    let gt_read = traj::read_tum(&gt_path).expect("read gt");
    let est_read = traj::read_tum(&est_path).expect("read est");
    let mut gt_tr = Trajectory::new("world", "base");
    for (t, p) in &gt_read {
        gt_tr.push(*t, *p);
    }
    let ours = traj::evaluate(&est_read, &gt_tr).expect("metrics");
    assert!(ours.ate.rmse > 0.01 && ours.rpe_trans_per_m.count > 100, "{ours:?}");

    let (g, e) = (gt_path.to_str().expect("utf-8"), est_path.to_str().expect("utf-8"));
    let z = |name: &str| dir.path().join(name);
    let ape = evo(&py, &home, "evo_ape", &["tum", g, e, "-a"], &z("ape.zip"));
    let per_m = ["--delta", "1", "--delta_unit", "m", "--all_pairs"];
    let rpe_t: Vec<&str> = ["tum", g, e, "-a", "-r", "trans_part"].into_iter().chain(per_m).collect();
    let rpe_t = evo(&py, &home, "evo_rpe", &rpe_t, &z("rpe_t.zip"));
    let rpe_r: Vec<&str> = ["tum", g, e, "-a", "-r", "angle_deg"].into_iter().chain(per_m).collect();
    let rpe_r = evo(&py, &home, "evo_rpe", &rpe_r, &z("rpe_r.zip"));
    let rpe_f = evo(&py, &home, "evo_rpe", &["tum", g, e, "-a", "-r", "trans_part"], &z("rpe_f.zip"));
    let rpe_fr = evo(&py, &home, "evo_rpe", &["tum", g, e, "-a", "-r", "angle_deg"], &z("rpe_fr.zip"));

    let close = |what: &str, ours: &traj::Stats, evo: [f64; 3]| {
        for (name, a, b) in [("rmse", ours.rmse, evo[0]), ("mean", ours.mean, evo[1]), ("max", ours.max, evo[2])] {
            assert!((a - b).abs() <= 1e-6, "{what} {name}: ours {a} evo {b}");
        }
        eprintln!("{what}: ours {:.9} evo {:.9}", ours.rmse, evo[0]);
    };
    close("ATE", &ours.ate, ape);
    close("RPE trans per m", &ours.rpe_trans_per_m, rpe_t);
    close("RPE rot deg per m", &ours.rpe_rot_deg_per_m, rpe_r);
    close("RPE trans per frame", &ours.rpe_trans_frame, rpe_f);
    close("RPE rot deg per frame", &ours.rpe_rot_deg_frame, rpe_fr);
}
