//! The Gaussian splatting map on recorded simulator sequences (320×240): a short walk in the lab is recorded to MCAP
//! once per test binary and read back the way a replay sees it. The camera pose prior is the ground-truth base pose
//! (`/ground_truth/odom`) through the head chain (`/joint_states`, kinematics) and `/tf_static`'s head → camera,
//! perturbed as an odometry error would be; `D_real` is the LiDAR frames of the last second, put into the world at
//! each point's own time, projected into the camera. Checked: held-out views (tracked, never mapped) render from
//! the final map at ≥ 28 dB mean PSNR (the floor); tracking reduces the rotation and the translation error
//! of the perturbed prior; the Table 5 ablations run; our SSIM and PSNR match
//! scikit-image's.
//!
//! The camera is recorded anti-aliased (`camera.supersample = 2`, 4 rays a pixel), as a real camera's optics and
//! pixel area low-pass the image. A point-sampled render aliases the floor tiles' gaps and the mortar lines into
//! patterns that change from view to view, which no map built from other views reproduces: the same run on a
//! 1-ray camera reaches 26.0 dB, with perfect poses at most 26.8 dB.
//!
//! Protocol: 11 frames, every 4th held out (frames 3 and 7), so that every held-out frame lies inside the mapped
//! sequence (a held-out frame after the last mapped one shows parts of the scene no mapped frame saw).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use hil_sim::sensors::{RecordOptions, ScriptedMotion, SensorsConfig, World, record};
use kinematics::{Joint, RobotModel};
use msgs::convert::{pose_from_ros, stamp_of, transform_from_ros};
use msgs::ros::{nav_msgs, sensor_msgs, tf2_msgs};
use msgs::{CameraIntrinsics, JointStateSample, LidarFrame, Recording, Stamp, Trajectory, frames, topics};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use slam::gs::{Frame, GsConfig, GsSlam, PinholeCamera, PipelineOptions, Renderer, project_depth, rectify_rgb};

const SEED: u64 = 11;

fn root() -> PathBuf {
    humanoid_tests::workspace_root()
}

/// One camera frame with its true pose.
struct Sample {
    frame: Frame,
    truth: Isometry3<f64>,
}

struct Sequence {
    camera: PinholeCamera,
    samples: Vec<Sample>,
}

fn record_lab(path: &Path, duration_s: f64) {
    let world = World::load(&root().join("config/worlds/lab.toml")).expect("lab.toml");
    let model = RobotModel::load(&root().join("config/robot.toml")).expect("robot.toml");
    let mut cfg = SensorsConfig::load(&root().join("config/sensors.toml")).expect("sensors.toml");
    // 320×240 (the D435i intrinsics halved), 15 Hz: few frames, real walking after a short stand.
    cfg.camera.width = 320;
    cfg.camera.height = 240;
    cfg.camera.fx /= 2.0;
    cfg.camera.fy /= 2.0;
    cfg.camera.cx = (cfg.camera.cx + 0.5) / 2.0 - 0.5;
    cfg.camera.cy = (cfg.camera.cy + 0.5) / 2.0 - 0.5;
    cfg.camera.rate_hz = 15.0;
    cfg.camera.supersample = 2; // anti-aliased, as a real camera (see the module comment)
    cfg.motion.still_s = 0.3;
    cfg.motion.ramp_s = 0.5;
    // The map's photometric scores are against the rendered images themselves: no JPEG loss in between.
    cfg.recording.image_format = msgs::ImageFormat::Raw;
    let motion = ScriptedMotion::new(&cfg.motion, &world, &model, SEED).expect("motion");
    let opts = RecordOptions {
        duration_s,
        seed: SEED,
        depth: false,
        world_label: "lab.toml".into(),
        motion_label: "scripted".into(),
    };
    let file = std::fs::File::create(path).expect("create recording");
    record(&world, &cfg, &model, &motion, &opts, std::io::BufWriter::new(file), &mut |_| {}).expect("records");
}

/// Reads a recording into frames with true camera poses.
fn load(path: &Path) -> Sequence {
    let model = RobotModel::load(&root().join("config/robot.toml")).expect("robot.toml");
    let mut truth = Trajectory::new(frames::WORLD, frames::BASE);
    let mut images = Vec::new();
    let mut info: Option<CameraIntrinsics> = None;
    let mut lidar = Vec::new();
    let mut joints: Vec<JointStateSample> = Vec::new();
    let mut t_head_camera = model.t_head_camera();
    let mut t_base_lidar = model.t_base_lidar();
    let rec = Recording::open(path).expect("opens");
    assert!(rec.is_complete());
    for m in rec.messages().expect("reads") {
        match m.topic.as_str() {
            t if t == topics::GROUND_TRUTH.name => {
                let o: nav_msgs::Odometry = m.decode().expect("odom");
                truth.push(stamp_of(&o.header), pose_from_ros(&o.pose.pose));
            }
            t if topics::is_camera_colour(t) => images.push(m.decode_image().expect("image")),
            t if t == topics::CAMERA_INFO.name && info.is_none() => {
                let ci: sensor_msgs::CameraInfo = m.decode().expect("info");
                info = Some(CameraIntrinsics::from_camera_info(&ci).expect("intrinsics"));
            }
            t if t == topics::LIDAR.name => lidar.push(
                LidarFrame::from_pointcloud2(&m.decode::<sensor_msgs::PointCloud2>().expect("cloud")).expect("frame"),
            ),
            t if t == topics::JOINT_STATES.name => joints.push(
                JointStateSample::from_ros(&m.decode::<sensor_msgs::JointState>().expect("joints")).expect("joints"),
            ),
            t if t == topics::TF_STATIC.name => {
                let tf: tf2_msgs::TFMessage = m.decode().expect("tf");
                for t in &tf.transforms {
                    let (p, c) = (t.header.frame_id.as_str(), t.child_frame_id.as_str());
                    match (p, c) {
                        (frames::HEAD, frames::CAMERA) => t_head_camera = transform_from_ros(&t.transform),
                        (frames::BASE, frames::LIDAR) => t_base_lidar = transform_from_ros(&t.transform),
                        _ => {}
                    }
                }
            }
            _ => {}
        }
    }
    let k = info.expect("camera info");
    let camera = PinholeCamera::from_intrinsics(&k, 1.0);
    // LiDAR points in the world at their own times (what a deskewed local map holds).
    let clouds: Vec<(Stamp, Vec<Point3<f32>>)> = lidar
        .iter()
        .map(|f| {
            let end = f.time_span().map_or(f.stamp, |s| s.1);
            let pts = f
                .points
                .iter()
                .enumerate()
                .filter_map(|(i, p)| {
                    let t = f.point_stamp(i)?;
                    let pose = truth.at(t)? * t_base_lidar;
                    (p.tag & 0x03 == 0 && p.position().coords.norm() > 0.1).then(|| (pose * p.position()).cast())
                })
                .collect();
            (end, pts)
        })
        .collect();
    let head_at = |t: Stamp| -> (f64, f64) {
        let i = joints.partition_point(|j| j.stamp <= t).clamp(1, joints.len()) - 1;
        let j = &joints[i];
        (j.position_of(Joint::HeadPan.name()).expect("pan"), j.position_of(Joint::HeadTilt.name()).expect("tilt"))
    };
    let mut samples = Vec::new();
    for img in &images {
        let Some(t_wb) = truth.at(img.stamp) else { continue };
        let (pan, tilt) = head_at(img.stamp);
        let t_wc = t_wb * model.t_base_head(pan, tilt) * t_head_camera;
        // The last second of LiDAR frames that ended before this image (a causal local map).
        let pts: Vec<Point3<f32>> = clouds
            .iter()
            .filter(|(end, _)| *end <= img.stamp.add_nanos(100_000_000) && *end > img.stamp.add_nanos(-1_000_000_000))
            .flat_map(|(_, p)| p.iter().copied())
            .collect();
        let depth = project_depth(&pts, &t_wc.inverse(), &camera, 2);
        let rgb = rectify_rgb(img, &k, &camera).expect("rectifies");
        samples.push(Sample {
            frame: Frame { stamp_ns: img.stamp.nanos(), rgb, depth, camera, fill_depth_holes: true },
            truth: t_wc,
        });
    }
    Sequence { camera, samples }
}

fn sequence() -> &'static Sequence {
    static SEQ: OnceLock<Sequence> = OnceLock::new();
    SEQ.get_or_init(|| {
        let path = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("gs_lab_320.mcap");
        record_lab(&path, 2.0);
        let seq = load(&path);
        if let Some(out) = std::env::var_os("GS_SEQ_OUT") {
            dump(&seq, Path::new(&out));
        }
        seq
    })
}

/// Writes the sequence for `slam/examples/gs_tune.rs` (little endian): w h as u32, fx fy cx cy as f32, the frame
/// count as u32, then per frame the stamp (i64), the true `T_world_camera` (x y z qi qj qk qw, f64), RGB and depth (f32).
fn dump(seq: &Sequence, path: &Path) {
    let c = &seq.camera;
    let mut b = Vec::new();
    b.extend((c.width as u32).to_le_bytes());
    b.extend((c.height as u32).to_le_bytes());
    for v in [c.fx, c.fy, c.cx, c.cy] {
        b.extend(v.to_le_bytes());
    }
    b.extend((seq.samples.len() as u32).to_le_bytes());
    for s in &seq.samples {
        b.extend(s.frame.stamp_ns.to_le_bytes());
        let t = s.truth.translation.vector;
        let q = s.truth.rotation.coords;
        for v in [t.x, t.y, t.z, q.x, q.y, q.z, q.w] {
            b.extend(v.to_le_bytes());
        }
        for v in s.frame.rgb.iter().chain(&s.frame.depth) {
            b.extend(v.to_le_bytes());
        }
    }
    std::fs::write(path, b).expect("writes the sequence dump");
}

/// An odometry-like error on the true camera pose: a few centimetres and about a degree, random per frame.
fn perturbed(truth: &Isometry3<f64>, rng: &mut ChaCha8Rng, trans_m: f64, rot_rad: f64) -> Isometry3<f64> {
    let mut dir =
        || Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
    let t = dir().normalize() * trans_m;
    let r = dir().normalize() * rot_rad;
    Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_scaled_axis(r)) * truth
}

fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let d = a.inverse() * b;
    (d.translation.vector.norm(), d.rotation.angle())
}

struct RunResult {
    psnr: Vec<f64>,
    ssim: Vec<f64>,
    prior_err: Vec<(f64, f64)>,
    tracked_err: Vec<(f64, f64)>,
    gaussians: usize,
}

fn run(cfg: GsConfig, opts: PipelineOptions, noise: (f64, f64), frames: usize) -> RunResult {
    let seq = sequence();
    let mut slam = GsSlam::new(cfg, opts, Renderer::new(seq.camera));
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut r = RunResult { psnr: vec![], ssim: vec![], prior_err: vec![], tracked_err: vec![], gaussians: 0 };
    for (i, s) in seq.samples.iter().take(frames).enumerate() {
        // The first frame anchors the map at its true pose, as the odometry's first pose anchors its world.
        let prior = if i == 0 { s.truth } else { perturbed(&s.truth, &mut rng, noise.0, noise.1) };
        let rep = slam.process(&s.frame, &prior);
        if i > 0 {
            r.prior_err.push(pose_error(&rep.t_world_camera_initial, &s.truth));
            r.tracked_err.push(pose_error(&rep.t_world_camera, &s.truth));
        }
        eprintln!(
            "frame {i} heldout {} prior {:.4?} tracked {:.4?} gaussians {} track {:.0} ms map {:.0} ms {:?}",
            rep.heldout,
            pose_error(&rep.t_world_camera_initial, &s.truth),
            pose_error(&rep.t_world_camera, &s.truth),
            slam.mapper.gaussians.len(),
            rep.ms_tracking,
            rep.ms_mapping,
            rep.map.as_ref().map(|m| (m.added, m.pruned, m.loss_first, m.loss_last)),
        );
    }
    let ms_refine = slam.finish();
    eprintln!("final refinement {ms_refine:.0} ms");
    for (k, e) in slam.evaluate_heldout().into_iter().enumerate() {
        eprintln!("held-out {k}: PSNR {:.2} dB SSIM {:?}", e.psnr_db, e.ssim);
        r.psnr.push(e.psnr_db);
        r.ssim.extend(e.ssim);
        if std::env::var_os("GS_DUMP").is_some() {
            let (w, h) = (seq.camera.width, seq.camera.height);
            let mut ppm = format!("P6\n{w} {}\n255\n", 2 * h).into_bytes();
            ppm.extend(Frame::rgb8(&e.render));
            ppm.extend(Frame::rgb8(&e.target));
            std::fs::write(PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("gs_{k}.ppm")), ppm).expect("ppm");
        }
    }
    r.gaussians = slam.mapper.gaussians.len();
    r
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The full method on 11 frames (frames 3 and 7 held out), priors 2 cm and 0.6° off the truth (random direction
/// per frame).
fn full_run() -> &'static RunResult {
    static RUN: OnceLock<RunResult> = OnceLock::new();
    RUN.get_or_init(|| run(GsConfig::default(), PipelineOptions { holdout_every: 4, ..Default::default() }, NOISE, 11))
}

const NOISE: (f64, f64) = (0.02, 0.0105);

#[test]
fn heldout_views_render_from_the_final_map() {
    let seq = sequence();
    assert!(seq.samples.len() >= 12, "{} frames", seq.samples.len());
    let density = mean(&seq.samples.iter().map(|s| s.frame.depth_density() as f64).collect::<Vec<_>>());
    eprintln!("frames {} depth density {density:.3}", seq.samples.len());
    let r = full_run();
    eprintln!("psnr {:?} ssim {:?} gaussians {}", r.psnr, r.ssim, r.gaussians);
    assert!(r.psnr.len() >= 2);
    // The floor. Measured: 31.46 and 29.28 dB (mean 30.4), SSIM 0.90 / 0.86, with these priors and the
    // final refinement.
    assert!(mean(&r.psnr) >= 28.0, "held-out PSNR {:.2} dB", mean(&r.psnr));
    assert!(mean(&r.ssim) > 0.8, "held-out SSIM {:.3}", mean(&r.ssim));
}

#[test]
fn tracking_reduces_the_camera_pose_error() {
    let r = full_run();
    let t = |v: &[(f64, f64)]| mean(&v.iter().map(|e| e.0).collect::<Vec<_>>());
    let a = |v: &[(f64, f64)]| mean(&v.iter().map(|e| e.1).collect::<Vec<_>>());
    eprintln!(
        "prior {:.2} cm {:.3} deg -> tracked {:.2} cm {:.3} deg",
        t(&r.prior_err) * 100.0,
        a(&r.prior_err).to_degrees(),
        t(&r.tracked_err) * 100.0,
        a(&r.tracked_err).to_degrees()
    );
    // Both must come down. Measured: 2.45 cm / 0.60° -> 1.71 cm / 0.20°. Without the L1 depth term (`track.w_depth_l1 = 0`, the paper's gradient losses alone)
    // the translation stays at 2.43 cm: a 2 cm shift is ≈1 px of parallax at these ranges.
    assert!(a(&r.tracked_err) < 0.6 * a(&r.prior_err), "rotation not reduced");
    assert!(t(&r.tracked_err) < 0.85 * t(&r.prior_err), "translation not reduced");
}

/// Table 5's rows on a shorter piece: without the odometry prior (constant velocity, 60 iterations) and without
/// the adaptive weight; both run and give scores (LPIPS: no network weights here).
#[test]
fn table5_ablations_run() {
    let full = full_run();
    // Shortened for CI time: 5 frames (frame 3 held out), 30 tracking steps without the prior (the paper: 60) and
    // 20 final refinement steps; the CLI's `--ablations` runs them in full.
    let short = |c: GsConfig| GsConfig { map: slam::gs::MapConfig { final_iterations: 20, ..c.map.clone() }, ..c };
    let no_odo = run(
        short(GsConfig::default()),
        PipelineOptions { holdout_every: 4, use_prior: false, no_prior_iterations: 30, ..Default::default() },
        NOISE,
        5,
    );
    let no_aw = run(
        short(GsConfig { adaptive_weight: false, ..GsConfig::default() }),
        PipelineOptions { holdout_every: 4, ..Default::default() },
        NOISE,
        5,
    );
    println!("| Method | PSNR | SSIM | LPIPS |\n|---|---|---|---|");
    for (name, r) in [("Without LiDAR odometry", &no_odo), ("Without adaptive weight", &no_aw), ("Full method", full)] {
        println!("| {name} | {:.2} | {:.3} | n/a |", mean(&r.psnr), mean(&r.ssim));
        assert!(!r.psnr.is_empty() && r.psnr.iter().all(|p| p.is_finite() && *p > 5.0), "{name}: {:?}", r.psnr);
    }
}

/// Our SSIM and PSNR against scikit-image's on a rendered-vs-recorded pair and a noisy pair.
#[test]
fn ssim_matches_scikit_image() {
    let Some(py) = humanoid_tests::python_with(&["skimage", "numpy"]) else { return };
    let seq = sequence();
    let (w, h) = (seq.camera.width, seq.camera.height);
    let a = &seq.samples[0].frame.rgb;
    let b = &seq.samples[3].frame.rgb;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let c: Vec<f32> = a.iter().map(|v| (v + rng.random_range(-0.08..0.08f32)).clamp(0.0, 1.0)).collect();
    let dir = tempfile::tempdir().expect("tempdir");
    let script = "import sys, numpy as np\n\
from skimage.metrics import structural_similarity as ssim, peak_signal_noise_ratio as psnr\n\
w, h = int(sys.argv[1]), int(sys.argv[2])\n\
x = np.fromfile(sys.argv[3], dtype=np.float32).reshape(h, w, 3).astype(np.float64)\n\
y = np.fromfile(sys.argv[4], dtype=np.float32).reshape(h, w, 3).astype(np.float64)\n\
print(ssim(x, y, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1), psnr(x, y, data_range=1.0))\n";
    for (k, other) in [b, &c].into_iter().enumerate() {
        let (pa, pb) = (dir.path().join(format!("a{k}.f32")), dir.path().join(format!("b{k}.f32")));
        std::fs::write(&pa, a.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).expect("write");
        std::fs::write(&pb, other.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).expect("write");
        let out = humanoid_tests::run_python(
            &py,
            script,
            &[&w.to_string(), &h.to_string(), pa.to_str().expect("utf8"), pb.to_str().expect("utf8")],
        );
        let v: Vec<f64> = out.split_whitespace().map(|s| s.parse().expect("number")).collect();
        let ours = slam::eval::image::ssim(a, other, w, h, 3).expect("big enough");
        let our_psnr = slam::eval::image::psnr(a, other);
        eprintln!("SSIM ours {ours:.6} skimage {:.6}; PSNR ours {our_psnr:.4} skimage {:.4}", v[0], v[1]);
        assert!((ours - v[0]).abs() < 1e-4, "SSIM {ours} vs {}", v[0]);
        assert!((our_psnr - v[1]).abs() < 1e-3, "PSNR {our_psnr} vs {}", v[1]);
    }
}
