//! The LiDAR-inertial odometry on simulated sequences (LiDAR + IMU only, generated in memory, the four worlds in
//! parallel): ≥ 60 s of scripted walking with sway, bounce and servo vibration in the room, the lab and the
//! courtyard must stay within 2 cm ATE (SE(3)-aligned, as evo) without diverging and be (almost) never called
//! degenerate; in the corridor (its ends moved beyond the LiDAR's range) the degeneracy along its axis must be
//! detected and the estimate stay within 10 cm; bad frames are skipped and the filter goes on; KISS-ICP and
//! small_gicp run on the same frames and our ATE must be at most a third of the better one's.

use std::collections::HashMap;
use std::sync::OnceLock;

use hil_sim::sensors::{LidarImuRun, ScriptedMotion, SensorsConfig, World, generate_lidar_imu};
use kinematics::RobotModel;
use msgs::{LidarFrame, LidarPoint, Stamp};
use nalgebra::Isometry3;
use slam::eval::traj;
use slam::lio::{Extrinsics, Lio, LioConfig, LioError, LioOutput};

const SEED: u64 = 11;
const DURATION_S: f64 = 60.0;

struct Run {
    data: LidarImuRun,
    est: Vec<(Stamp, Isometry3<f64>)>,
    outputs: Vec<LioOutput>,
    skipped: Vec<String>,
}

/// The shipped corridor with its two ends moved out to x = ±300 m, beyond the LiDAR's range (the shipped one ends
/// 25 m ahead of the start, and that end wall fixes the axis): along the axis only the door edges and an
/// extinguisher constrain a scan, a truly degenerate corridor. The robot's 60 s walk stays between the doors.
fn long_corridor(text: &str) -> String {
    let mut t = text.to_owned();
    for (from, to) in [
        ("from = [-15.0, -1.0]\nto = [15.0, -1.0]", "from = [-300.0, -1.0]\nto = [300.0, -1.0]"),
        ("from = [-15.0, 1.0]\nto = [15.0, 1.0]", "from = [-300.0, 1.0]\nto = [300.0, 1.0]"),
        ("from = [-15.0, -1.0]\nto = [-15.0, 1.0]", "from = [-300.0, -1.0]\nto = [-300.0, 1.0]"),
        ("from = [15.0, -1.0]\nto = [15.0, 1.0]", "from = [300.0, -1.0]\nto = [300.0, 1.0]"),
        ("center = [14.94, 0.0, 2.1]", "center = [299.94, 0.0, 2.1]"), // the exit sign stays on the end wall
    ] {
        assert!(t.contains(from), "config/worlds/corridor.toml changed: no `{from}`");
        t = t.replacen(from, to, 1);
    }
    t
}

fn generate(world: &str, duration_s: f64) -> LidarImuRun {
    let root = humanoid_tests::workspace_root();
    let path = root.join(format!("config/worlds/{world}.toml"));
    let w = if world == "corridor" {
        let text = std::fs::read_to_string(&path).expect("corridor.toml");
        World::from_toml_str(&long_corridor(&text), &path).expect("long corridor loads")
    } else {
        World::load(&path).expect("world loads")
    };
    let cfg = SensorsConfig::load(&root.join("config/sensors.toml")).expect("sensors.toml loads");
    let model = RobotModel::load(&root.join("config/robot.toml")).expect("robot.toml loads");
    let motion = ScriptedMotion::new(&cfg.motion, &w, &model, SEED).expect("motion");
    generate_lidar_imu(&w, &cfg, &model, &motion, duration_s, SEED).expect("generates")
}

fn lio_config() -> LioConfig {
    LioConfig::load(&humanoid_tests::workspace_root().join("config/lio.toml")).expect("lio.toml loads")
}

/// Feeds IMU and LiDAR in time order (a LiDAR frame once the IMU has reached its end), as a driver would.
fn run_lio(data: &LidarImuRun, frames: &[LidarFrame]) -> (Vec<LioOutput>, Vec<String>) {
    let ext = Extrinsics { t_base_imu: data.t_base_imu, t_base_lidar: data.t_base_lidar };
    let mut lio = Lio::new(lio_config(), ext).expect("lio");
    let mut outs = Vec::new();
    let mut skipped = Vec::new();
    let mut imu = data.imu.iter().peekable();
    for f in frames {
        let end = f.stamp.add_nanos(100_000_000);
        while let Some(s) = imu.next_if(|s| s.stamp < end) {
            lio.push_imu(s);
        }
        match lio.push_lidar(f) {
            Ok(Some(o)) => outs.push(o),
            Ok(None) => {}
            Err(LioError::BadFrame { reason, .. }) => skipped.push(reason),
            Err(e) => panic!("{e}"),
        }
    }
    (outs, skipped)
}

fn runs() -> &'static HashMap<&'static str, Run> {
    static RUNS: OnceLock<HashMap<&'static str, Run>> = OnceLock::new();
    RUNS.get_or_init(|| {
        let worlds = ["room", "lab", "courtyard", "corridor"];
        let handles: Vec<_> = worlds
            .iter()
            .map(|w| {
                let w = *w;
                std::thread::spawn(move || {
                    let data = generate(w, DURATION_S);
                    let (outputs, skipped) = run_lio(&data, &data.lidar);
                    let est = outputs.iter().map(|o| (o.stamp, o.t_world_base)).collect();
                    (w, Run { data, est, outputs, skipped })
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("world run")).collect()
    })
}

fn report(name: &str, run: &Run) -> traj::TrajMetrics {
    let m = traj::evaluate(&run.est, &run.data.truth).expect("metrics");
    if let Some(dir) = std::env::var_os("LIO_DUMP_DIR") {
        // For looking at a run by hand (evo_traj, plots): the estimate and the truth at its times.
        let dir = std::path::PathBuf::from(dir);
        let gt: Vec<_> = run.est.iter().filter_map(|(t, _)| run.data.truth.at(*t).map(|g| (*t, g))).collect();
        traj::write_tum(&dir.join(format!("{name}_est.tum")), &run.est).expect("write");
        traj::write_tum(&dir.join(format!("{name}_gt.tum")), &gt).expect("write");
        let from: usize = std::env::var("LIO_DUMP_FROM").ok().and_then(|v| v.parse().ok()).unwrap_or(0);
        for o in run.outputs.iter().skip(from).take(40) {
            let d = &o.diagnostics;
            eprintln!(
                "{name} {} corr {:?} ds {} matched {} rej {}/{} nis {:.2} it {} eig {:?} weak {:?}",
                o.stamp,
                d.correction.map(|v| (v * 1e4).round() / 1e4),
                d.points_downsampled,
                d.points_matched,
                d.rejected_points,
                d.rejected_blocks,
                d.nis_per_dof,
                d.iterations,
                d.info_eig_trans.map(|v| v.round()),
                d.weak_dirs
            );
        }
    }
    // The translation information's weakest direction over the run: its share of the points' information and
    // the LiDAR-only position σ along it (percentiles 10/50/90), and how often it lies along world x/y/z.
    let pct = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v.get(((v.len().max(1) - 1) as f64 * q).round() as usize).copied().unwrap_or(f64::NAN);
        [at(0.1), at(0.5), at(0.9)]
    };
    let upd_only: Vec<_> = run.outputs.iter().map(|o| &o.diagnostics).filter(|d| d.updated).collect();
    let share = pct(upd_only.iter().map(|d| d.info_share_trans[0]).collect());
    let sigma = pct(upd_only.iter().map(|d| 1.0 / d.info_eig_trans[0].max(1e-12).sqrt()).collect());
    let axis = |k: usize| upd_only.iter().filter(|d| d.weakest_dir[k].abs() > 0.9).count();
    eprintln!(
        "{name}: weakest share p10/50/90 {share:.4?} sigma_m {sigma:.4?} along x/y/z {}/{}/{} of {}",
        axis(0),
        axis(1),
        axis(2),
        upd_only.len()
    );
    let ms: Vec<f64> = run.outputs.iter().map(|o| o.ms_total).collect();
    let (med, p95) = traj::timing_summary(&ms);
    let degen = run.outputs.iter().filter(|o| o.degenerate).count();
    let upd: Vec<_> = run.outputs.iter().map(|o| &o.diagnostics).collect();
    let mean =
        |f: &dyn Fn(&slam::lio::FrameDiagnostics) -> f64| upd.iter().map(|d| f(d)).sum::<f64>() / upd.len() as f64;
    eprintln!(
        "{name}: frames {} ATE {:.4} m (max {:.4}) RPE {:.4} m/m {:.3} deg/m path {:.1} m, degenerate {degen}, \
         ms median {med:.2} p95 {p95:.2}, pts ds {:.0} matched {:.0} iters {:.2} nis {:.2} rejpts {:.1} rejblk {:.1} eig {:?}",
        run.outputs.len(),
        m.ate.rmse,
        m.ate.max,
        m.rpe_trans_per_m.rmse,
        m.rpe_rot_deg_per_m.rmse,
        m.path_length_m,
        mean(&|d| d.points_downsampled as f64),
        mean(&|d| d.points_matched as f64),
        mean(&|d| d.iterations as f64),
        mean(&|d| d.nis_per_dof),
        mean(&|d| d.rejected_points as f64),
        mean(&|d| d.rejected_blocks as f64),
        upd.get(upd.len() / 2).map(|d| d.info_eig_trans),
    );
    m
}

fn check_accurate(name: &str) {
    let run = &runs()[name];
    let m = report(name, run);
    assert!(run.skipped.is_empty(), "{name}: skipped {:?}", run.skipped);
    assert!(run.outputs.len() as f64 >= DURATION_S * 10.0 - 15.0, "{name}: {} outputs", run.outputs.len());
    assert!(m.path_length_m > 5.0, "{name}: walked only {} m", m.path_length_m);
    assert!(m.ate.rmse <= 0.02, "{name}: ATE {} m", m.ate.rmse);
    assert!(m.ate.max <= 0.06, "{name}: largest error {} m (diverged?)", m.ate.max);
}

#[test]
fn room_within_2cm() {
    check_accurate("room");
}

#[test]
fn lab_within_2cm() {
    check_accurate("lab");
}

#[test]
fn courtyard_within_2cm() {
    check_accurate("courtyard");
}

#[test]
fn corridor_degeneracy_is_detected_and_estimate_stays_within_10cm() {
    let run = &runs()["corridor"];
    let m = report("corridor", run);
    // The corridor's ends are beyond the LiDAR's range (`long_corridor`): only door edges and an extinguisher
    // constrain its axis.
    let n = run.outputs.len();
    let degenerate = run.outputs.iter().filter(|o| o.degenerate).count();
    assert!(degenerate * 10 >= n * 9, "{degenerate} of {n} frames degenerate");
    // The weak direction is the corridor's axis (world x: the robot starts heading +x and walks along it).
    let along = run
        .outputs
        .iter()
        .filter(|o| o.degenerate && o.diagnostics.weak_dirs.iter().any(|d| d[0].abs() > 0.95))
        .count();
    assert!(along * 10 >= degenerate * 9, "weak direction along the corridor in {along} of {degenerate} frames");
    let across = run.outputs.iter().flat_map(|o| o.diagnostics.weak_dirs.iter()).filter(|d| d[0].abs() < 0.5).count();
    assert_eq!(across, 0, "weak directions across the corridor");
    assert!(m.ate.max <= 0.10, "corridor: largest error {} m", m.ate.max);
    assert!(m.ate.rmse <= 0.05, "corridor: ATE {} m", m.ate.rmse);
}

#[test]
fn rooms_lab_and_courtyard_are_not_called_degenerate() {
    for w in ["room", "lab", "courtyard"] {
        let run = &runs()[w];
        let d = run.outputs.iter().filter(|o| o.degenerate).count();
        eprintln!("{w}: {d} of {} frames degenerate", run.outputs.len());
        assert!(d * 20 <= run.outputs.len(), "{w}: {d} of {} frames degenerate", run.outputs.len());
    }
}

#[test]
fn bad_frames_are_skipped_with_a_reason_and_the_filter_goes_on() {
    let run = &runs()["room"];
    let good = &run.data.lidar[..200];
    let mut frames: Vec<LidarFrame> = Vec::new();
    for (k, f) in good.iter().enumerate() {
        match k {
            40 => frames.push(LidarFrame { points: Vec::new(), ..f.clone() }),
            50 => {
                let mut far = f.clone();
                for p in &mut far.points {
                    (p.x, p.y, p.z) = (p.x * 1000.0, p.y * 1000.0, p.z * 1000.0);
                }
                frames.push(far);
            }
            60 => {
                let mut nan = f.clone();
                for p in &mut nan.points {
                    p.x = f32::NAN;
                }
                frames.push(nan);
            }
            _ => {}
        }
        let mut f = f.clone();
        if k == 70 {
            // Some NaN points in an otherwise good frame: dropped silently, the frame is used.
            for p in f.points.iter_mut().step_by(10) {
                *p = LidarPoint { x: f32::NAN, ..*p };
            }
        }
        frames.push(f);
        if k == 80 {
            frames.push(good[75].clone()); // an old frame again: out of order
        }
    }
    let (outs, skipped) = run_lio(&run.data, &frames);
    assert_eq!(skipped.len(), 4, "{skipped:?}");
    assert!(skipped[0].contains("empty"), "{}", skipped[0]);
    assert!(skipped[1].contains("outside") && skipped[1].contains("usable"), "{}", skipped[1]);
    assert!(skipped[2].contains("non-finite"), "{}", skipped[2]);
    assert!(skipped[3].contains("not after"), "{}", skipped[3]);
    // Every good frame after the initialization still gives a pose, and they stay accurate.
    let (all, _) = run_lio(&run.data, good);
    assert_eq!(outs.len(), all.len());
    let est: Vec<_> = outs.iter().map(|o| (o.stamp, o.t_world_base)).collect();
    let m = traj::evaluate(&est, &run.data.truth).expect("metrics");
    assert!(m.ate.rmse <= 0.02, "ATE {} after bad frames", m.ate.rmse);
}

/// KISS-ICP and small_gicp (peers.md, their recommended settings; KISS-ICP deskews, small_gicp cannot) on the same
/// frames of the four sequences, side by side with ours: ATE (SE(3)-aligned, as evo) over the whole 60 s and over
/// the first 20 s, and the median per-frame time. Prints the table; asserts that the peers ran and that our ATE is
/// at most a third of the better peer's on every sequence. `LIO_PEERS_SECONDS` shortens the span for a quick look.
#[test]
fn peers_side_by_side() {
    let Some(py) = humanoid_tests::python_with(&["kiss_icp", "small_gicp", "numpy", "scipy"]) else { return };
    let secs: f64 = std::env::var("LIO_PEERS_SECONDS").ok().and_then(|v| v.parse().ok()).unwrap_or(DURATION_S);
    let n_frames = (secs * 10.0).round() as usize;
    let dir = tempfile::tempdir().expect("tempdir");
    let worlds = ["room", "lab", "courtyard", "corridor"];
    for w in worlds {
        // Frames as raw little-endian: per frame n (u32), end stamp (i64 ns), then n × (x, y, z, t_s) f32.
        let run = &runs()[w];
        let mut bytes = Vec::new();
        for f in run.data.lidar.iter().take(n_frames) {
            let pts: Vec<&LidarPoint> = f.points.iter().filter(|p| p.x.is_finite()).collect();
            let end = f.stamp.add_nanos(i64::from(pts.iter().map(|p| p.offset_ns).max().unwrap_or(0)));
            bytes.extend((pts.len() as u32).to_le_bytes());
            bytes.extend(end.nanos().to_le_bytes());
            for p in pts {
                for v in [p.x, p.y, p.z, p.offset_ns as f32 * 1e-9] {
                    bytes.extend(v.to_le_bytes());
                }
            }
        }
        std::fs::write(dir.path().join(format!("{w}.bin")), bytes).expect("write frames");
    }
    let script = r#"
import sys, time, struct, numpy as np
from concurrent.futures import ProcessPoolExecutor
def frames(path):
    b = open(path, 'rb').read(); o = 0
    while o < len(b):
        n, end = struct.unpack_from('<Iq', b, o); o += 12
        a = np.frombuffer(b, dtype='<f4', count=4 * n, offset=o).reshape(n, 4); o += 16 * n
        yield end, a[:, :3].astype(np.float64), a[:, 3].astype(np.float64)
def quat(R):
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(R).as_quat()
def kiss(path):
    from kiss_icp.kiss_icp import KissICP
    from kiss_icp.config import KISSConfig
    cfg = KISSConfig(); cfg.data.max_range = 60.0; cfg.data.min_range = 0.3; cfg.data.deskew = True
    cfg.mapping.voxel_size = 0.6
    odom = KissICP(cfg); out = []
    for end, p, t in frames(path):
        t0 = time.perf_counter(); odom.register_frame(p, t); ms = (time.perf_counter() - t0) * 1e3
        out.append((end, odom.last_pose.copy(), ms))
    return out
def gicp(path):
    import small_gicp
    vm = small_gicp.GaussianVoxelMap(1.0); T = np.eye(4); Tprev = np.eye(4); out = []
    for end, p, t in frames(path):
        t0 = time.perf_counter()
        pc, tree = small_gicp.preprocess_points(p, 0.25, 10, 2)
        if len(out) == 0:
            vm.insert(pc, T)
        else:
            guess = T @ (np.linalg.inv(Tprev) @ T)
            r = small_gicp.align(vm, pc, guess, max_correspondence_distance=1.0)
            Tprev, T = T, r.T_target_source
            vm.insert(pc, T)
        ms = (time.perf_counter() - t0) * 1e3
        out.append((end, T.copy(), ms))
    return out
def run(job):
    peer, w, d = job
    res = kiss(f'{d}/{w}.bin') if peer == 'kiss' else gicp(f'{d}/{w}.bin')
    with open(f'{d}/{w}_{peer}.txt', 'w') as f:
        for end, T, ms in res:
            q = quat(T[:3, :3])
            # numpy 2 scalars repr as np.float64(..): write plain decimals.
            vals = [T[0, 3], T[1, 3], T[2, 3], q[0], q[1], q[2], q[3], ms]
            f.write(f'{end} ' + ' '.join(f'{float(v):.17g}' for v in vals) + '\n')
    return job
d = sys.argv[1]; worlds = sys.argv[2].split(',')
with ProcessPoolExecutor(2) as ex:
    list(ex.map(run, [(p, w, d) for w in worlds for p in ('kiss', 'gicp')]))
"#;
    let d = dir.path().to_str().expect("utf-8 path");
    humanoid_tests::run_python(&py, script, &[d, &worlds.join(",")]);

    let short = secs.min(20.0);
    eprintln!("ATE over the first {secs} s (and the first {short} s) of each sequence; median ms per frame");
    eprintln!("| sequence | ours ATE (m) | ours ms | KISS-ICP ATE | KISS-ICP ms | small_gicp ATE | small_gicp ms |");
    eprintln!("| --- | --- | --- | --- | --- | --- | --- |");
    let mut ratios = Vec::new();
    for w in worlds {
        let run = &runs()[w];
        let t_lidar_base = run.data.t_base_lidar.inverse();
        let ate_until = |est: &[(Stamp, Isometry3<f64>)], s: f64| {
            let until = run.data.start.add_secs(s);
            let part: Vec<_> = est.iter().filter(|(t, _)| *t <= until).copied().collect();
            traj::evaluate(&part, &run.data.truth).expect("metrics").ate.rmse
        };
        let ours = (ate_until(&run.est, secs), ate_until(&run.est, short));
        let until = run.data.start.add_secs(secs);
        let ms: Vec<f64> = run.outputs.iter().filter(|o| o.stamp <= until).map(|o| o.ms_total).collect();
        let (ours_ms, _) = traj::timing_summary(&ms);
        let mut cols = Vec::new();
        for peer in ["kiss", "gicp"] {
            let text = std::fs::read_to_string(dir.path().join(format!("{w}_{peer}.txt"))).expect("peer output");
            let mut est = Vec::new();
            let mut ms = Vec::new();
            for line in text.lines() {
                let v: Vec<f64> = line.split_whitespace().map(|s| s.parse().expect("number")).collect();
                let q = nalgebra::Quaternion::new(v[7], v[4], v[5], v[6]);
                let t_w_lidar = Isometry3::from_parts(
                    nalgebra::Translation3::new(v[1], v[2], v[3]),
                    nalgebra::UnitQuaternion::from_quaternion(q),
                );
                est.push((Stamp(v[0] as i64), t_w_lidar * t_lidar_base));
                ms.push(v[8]);
            }
            assert!(est.len() + 15 >= n_frames.min(run.data.lidar.len()), "{w} {peer}: {} poses", est.len());
            cols.push((ate_until(&est, secs), ate_until(&est, short), traj::timing_summary(&ms).0));
        }
        eprintln!(
            "| {w} | {:.4} ({:.4}) | {ours_ms:.2} | {:.4} ({:.4}) | {:.1} | {:.4} ({:.4}) | {:.1} |",
            ours.0, ours.1, cols[0].0, cols[0].1, cols[0].2, cols[1].0, cols[1].1, cols[1].2
        );
        ratios.push(ours.0 / cols[0].0.min(cols[1].0));
    }
    eprintln!("ours / better peer ATE: {ratios:.4?}");
    assert!(ratios.iter().all(|r| r.is_finite() && *r <= 1.0 / 3.0), "not a third of the better peer: {ratios:?}");
}
