//! A short recording of the lab world, checked the way the LiDAR-odometry and calibration work will use it:
//! independent readers (Python `mcap` + `mcap-ros2-support`, and `rosbags`) decode every message; topics, types and
//! rates are those of the issue; LiDAR frames are rosettes of ≈10 000 points whose per-point times span the frame;
//! and the data agree with the recorded truth — LiDAR points of known planes, moved into the world with the
//! ground-truth pose at their own time, lie on those planes within the noise (and do not with the frame's start
//! pose: the frames carry motion distortion); checkerboard corners are in the image where the pinhole model with
//! the recorded CameraInfo and transforms projects them; intensity follows reflectance; the gyro reads the true body
//! rate plus bias and noise; the same seed gives the same bytes.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use hil_sim::sensors::world::{Pattern, Shape};
use hil_sim::sensors::{RecordOptions, ScriptedMotion, SensorsConfig, World, record};
use kinematics::RobotModel;
use msgs::convert::{pose_from_ros, stamp_of, transform_from_ros};
use msgs::ros::{nav_msgs, sensor_msgs, tf2_msgs};
use msgs::{Image, LidarFrame, McapSummary, Stamp, Trajectory, frames, topics};
use nalgebra::{Isometry3, Point3, Vector3};

const SEED: u64 = 7;
const DURATION_S: f64 = 2.0;

fn root() -> PathBuf {
    humanoid_tests::workspace_root()
}

fn lab() -> World {
    World::load(&root().join("config/worlds/lab.toml")).expect("lab.toml loads")
}

fn model() -> RobotModel {
    RobotModel::load(&root().join("config/robot.toml")).expect("robot.toml loads")
}

/// The shipped sensor config, with a shorter stand-still so that two seconds include real walking.
fn config() -> SensorsConfig {
    let mut cfg = SensorsConfig::load(&root().join("config/sensors.toml")).expect("sensors.toml loads");
    cfg.motion.still_s = 0.5;
    cfg.motion.ramp_s = 0.5;
    cfg
}

fn record_to(path: &Path, seed: u64, duration_s: f64, depth: bool) {
    let (world, cfg, model) = (lab(), config(), model());
    let motion = ScriptedMotion::new(&cfg.motion, &world, &model, seed).expect("motion");
    let opts =
        RecordOptions { duration_s, seed, depth, world_label: "lab.toml".into(), motion_label: "scripted".into() };
    let file = std::fs::File::create(path).expect("create recording");
    let (sink, stats) =
        record(&world, &cfg, &model, &motion, &opts, std::io::BufWriter::new(file), &mut |_| {}).expect("records");
    drop(sink);
    assert_eq!(stats.lidar_frames, (duration_s * 10.0).round() as u64);
}

struct Recording {
    path: PathBuf,
    summary: McapSummary,
    /// (topic, log time) in file order.
    order: Vec<(String, Stamp)>,
    lidar: Vec<(Stamp, LidarFrame, sensor_msgs::PointCloud2)>,
    imu: Vec<sensor_msgs::Imu>,
    images: Vec<Image>,
    infos: Vec<sensor_msgs::CameraInfo>,
    depth: Vec<Image>,
    joints: Vec<sensor_msgs::JointState>,
    tf: Vec<tf2_msgs::TFMessage>,
    tf_static: Vec<tf2_msgs::TFMessage>,
    truth: Vec<nav_msgs::Odometry>,
}

impl Recording {
    fn static_tf(&self, parent: &str, child: &str) -> Isometry3<f64> {
        let t = self.tf_static[0]
            .transforms
            .iter()
            .find(|t| t.header.frame_id == parent && t.child_frame_id == child)
            .unwrap_or_else(|| panic!("/tf_static has {parent} -> {child}"));
        transform_from_ros(&t.transform)
    }

    fn truth_track(&self) -> Trajectory {
        let mut tr = Trajectory::new(frames::WORLD, frames::BASE);
        for o in &self.truth {
            assert!(tr.push(stamp_of(&o.header), pose_from_ros(&o.pose.pose)), "truth stamps increase");
        }
        tr
    }

    fn truth_at(&self) -> HashMap<i64, &nav_msgs::Odometry> {
        self.truth.iter().map(|o| (stamp_of(&o.header).nanos(), o)).collect()
    }
}

/// The shared recording: lab, 2 s, depth on, written once under the test target dir.
fn rec() -> &'static Recording {
    static REC: OnceLock<Recording> = OnceLock::new();
    REC.get_or_init(|| {
        let path = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sensors_lab.mcap");
        record_to(&path, SEED, DURATION_S, true);
        let file = msgs::Recording::open(&path).expect("opens");
        assert!(file.is_complete(), "a finished recording has its summary");
        let summary = file.summary().clone();
        let mut r = Recording {
            path: path.clone(),
            summary,
            order: Vec::new(),
            lidar: Vec::new(),
            imu: Vec::new(),
            images: Vec::new(),
            infos: Vec::new(),
            depth: Vec::new(),
            joints: Vec::new(),
            tf: Vec::new(),
            tf_static: Vec::new(),
            truth: Vec::new(),
        };
        let mut messages = file.messages().expect("opens");
        for m in messages.by_ref() {
            r.order.push((m.topic.clone(), m.log_time));
            match m.topic.as_str() {
                t if t == topics::LIDAR.name => {
                    let pc: sensor_msgs::PointCloud2 = m.decode().expect("PointCloud2");
                    r.lidar.push((m.log_time, LidarFrame::from_pointcloud2(&pc).expect("layout"), pc));
                }
                t if t == topics::IMU.name => r.imu.push(m.decode().expect("Imu")),
                t if topics::is_camera_colour(t) => r.images.push(m.decode_image().expect("image")),
                t if t == topics::CAMERA_INFO.name => r.infos.push(m.decode().expect("CameraInfo")),
                t if t == topics::CAMERA_DEPTH.name => {
                    r.depth.push(Image::from_ros(&m.decode().expect("Image")).expect("depth"))
                }
                t if t == topics::JOINT_STATES.name => r.joints.push(m.decode().expect("JointState")),
                t if t == topics::TF.name => r.tf.push(m.decode().expect("TFMessage")),
                t if t == topics::TF_STATIC.name => r.tf_static.push(m.decode().expect("TFMessage")),
                t if t == topics::GROUND_TRUTH.name => r.truth.push(m.decode().expect("Odometry")),
                other => panic!("unexpected topic {other}"),
            }
        }
        assert!(messages.damage().is_none(), "read to the end");
        r
    })
}

#[test]
fn topics_types_counts_and_rates() {
    let r = rec();
    let want: BTreeMap<&str, (&str, u64)> = BTreeMap::from([
        (topics::LIDAR.name, ("sensor_msgs/msg/PointCloud2", 20)),
        (topics::IMU.name, ("sensor_msgs/msg/Imu", 800)),
        (topics::CAMERA_IMAGE_COMPRESSED.name, ("sensor_msgs/msg/CompressedImage", 60)),
        (topics::CAMERA_INFO.name, ("sensor_msgs/msg/CameraInfo", 60)),
        (topics::CAMERA_DEPTH.name, ("sensor_msgs/msg/Image", 60)),
        (topics::JOINT_STATES.name, ("sensor_msgs/msg/JointState", 200)),
        (topics::TF.name, ("tf2_msgs/msg/TFMessage", 200)),
        (topics::TF_STATIC.name, ("tf2_msgs/msg/TFMessage", 1)),
        (topics::GROUND_TRUTH.name, ("nav_msgs/msg/Odometry", 400)),
    ]);
    assert_eq!(r.summary.topics.len(), want.len());
    for t in &r.summary.topics {
        let (ty, n) = want[t.topic.as_str()];
        assert_eq!((t.schema_name.as_str(), t.message_count), (ty, n), "{}", t.topic);
        assert_eq!((t.schema_encoding.as_str(), t.message_encoding.as_str()), ("ros2msg", "cdr"));
        assert!(t.metadata.contains_key("offered_qos_profiles"), "{} has rosbag2 QoS metadata", t.topic);
        // The registry's QoS: sensor data best effort, the rest reliable.
        let qos = topics::spec(&t.topic).expect("a registered topic").qos.offered_qos_profiles();
        assert_eq!(t.metadata["offered_qos_profiles"], qos, "{}", t.topic);
    }
    assert!(
        r.summary.topic(topics::TF_STATIC.name).expect("tf_static").metadata["offered_qos_profiles"]
            .contains("transient_local")
    );
    // Log times never go back, so players and readers without an index see the data in order.
    assert!(r.order.windows(2).all(|w| w[0].1 <= w[1].1), "log times are non-decreasing");

    let period = |stamps: Vec<Stamp>| -> (f64, f64) {
        let d: Vec<f64> = stamps.windows(2).map(|w| w[1].secs_since(w[0])).collect();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let spread = d.iter().map(|x| (x - mean).abs()).fold(0.0, f64::max);
        (mean, spread)
    };
    let (p, s) = period(r.imu.iter().map(|m| stamp_of(&m.header)).collect());
    assert!((p - 1.0 / 400.0).abs() < 1e-9 && s < 1e-8, "IMU period {p}");
    let (p, s) = period(r.images.iter().map(|m| m.stamp).collect());
    assert!((p - 1.0 / 30.0).abs() < 1e-8 && s < 2e-9, "camera period {p}");
    let (p, _) = period(r.lidar.iter().map(|(_, f, _)| f.stamp).collect());
    assert!((p - 0.1).abs() < 1e-9, "LiDAR period {p}");
    let (p, _) = period(r.truth.iter().map(|m| stamp_of(&m.header)).collect());
    assert!(p <= 0.01 + 1e-9, "truth at >= 100 Hz: period {p}");
    let (p, _) = period(r.joints.iter().map(|m| stamp_of(&m.header)).collect());
    assert!((p - 0.01).abs() < 1e-9, "joint states at 100 Hz: period {p}");

    // Images are 640x480 rgb8 with matching camera info; depth is 32FC1 metres, aligned (same size and stamps).
    let m = model();
    let names: Vec<String> = m.joint_names().iter().map(|s| s.to_string()).collect();
    for (img, info) in r.images.iter().zip(&r.infos) {
        assert_eq!((img.width, img.height, img.encoding), (640, 480, msgs::ImageEncoding::Rgb8));
        assert_eq!((info.width, info.height, info.distortion_model.as_str()), (640, 480, "plumb_bob"));
        assert_eq!(stamp_of(&info.header), img.stamp);
        assert_eq!(img.frame_id, frames::CAMERA);
    }
    for (d, img) in r.depth.iter().zip(&r.images) {
        assert_eq!((d.encoding, d.stamp, d.width, d.height), (msgs::ImageEncoding::Depth32F, img.stamp, 640, 480));
    }
    for j in &r.joints {
        assert_eq!(j.name, names);
        assert_eq!((j.position.len(), j.velocity.len()), (18, 18));
    }
    let statics: Vec<(&str, &str)> =
        r.tf_static[0].transforms.iter().map(|t| (t.header.frame_id.as_str(), t.child_frame_id.as_str())).collect();
    assert_eq!(statics, [(frames::BASE, frames::LIDAR), (frames::BASE, frames::IMU), (frames::HEAD, frames::CAMERA)]);
    assert!(r.tf.iter().all(|t| t.transforms.len() == 1
        && t.transforms[0].header.frame_id == frames::BASE
        && t.transforms[0].child_frame_id == frames::HEAD));
    assert!(r.truth.iter().all(|o| o.header.frame_id == frames::WORLD && o.child_frame_id == frames::BASE));
    // The mounts are the model's.
    let d = r.static_tf(frames::BASE, frames::LIDAR).inverse() * m.t_base_lidar();
    assert!(d.translation.vector.norm() < 1e-12 && d.rotation.angle() < 1e-12);
}

#[test]
fn lidar_frames_are_rosettes_with_per_point_times_spanning_the_frame() {
    let r = rec();
    let mut previous_dirs: Option<Vec<Vector3<f64>>> = None;
    for (log_time, frame, pc) in &r.lidar {
        let names: Vec<&str> = pc.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["x", "y", "z", "intensity", "tag", "line", "t"]);
        assert_eq!((pc.height, pc.point_step, pc.is_bigendian), (1, 24, false));
        let n = frame.points.len();
        assert!((9_500..=10_000).contains(&n), "indoors nearly every one of the 10 000 beams returns: {n}");
        let offsets: Vec<u32> = frame.points.iter().map(|p| p.offset_ns).collect();
        assert!(offsets.windows(2).all(|w| w[0] < w[1]), "point times increase");
        assert!(offsets[0] < 50_000, "first point near the frame start: {} ns", offsets[0]);
        assert!(*offsets.last().expect("points") > 99_900_000, "last point near the frame end");
        assert_eq!(*log_time, frame.stamp.add_nanos(100_000_000), "a frame is logged when it ends");
        let mut dirs = Vec::with_capacity(n);
        for p in &frame.points {
            let v = p.position().coords;
            let off_axis = (v.x / v.norm()).acos().to_degrees();
            assert!(off_axis < 35.4, "inside the 70.4° circle: {off_axis}°");
            assert!((0.0..=255.0).contains(&p.intensity) && p.intensity.fract() == 0.0);
            assert!(p.tag == 0 || p.tag == 0x02, "tag {:#x}", p.tag);
            dirs.push(v.normalize());
        }
        // The pattern moves on from frame to frame (the prisms keep turning): the first hundred beams differ.
        if let Some(prev) = &previous_dirs {
            let same = prev.iter().zip(&dirs).take(100).filter(|(a, b)| (*a - *b).norm() < 2e-3).count();
            assert!(same < 10, "{same} of 100 beams repeat the previous frame's");
        }
        previous_dirs = Some(dirs);
    }
}

/// Points whose world position (truth at their own time) lies in `region` of a known plane: their signed distances
/// `dist` to the plane, with the truth at their own time and, for comparison, at the frame's start.
fn plane_residuals(
    r: &Recording,
    after: f64,
    region: impl Fn(&Point3<f64>) -> bool,
    dist: impl Fn(&Point3<f64>) -> f64,
) -> (Vec<f64>, Vec<f64>) {
    let truth = r.truth_track();
    let t_bl = r.static_tf(frames::BASE, frames::LIDAR);
    let t0 = Stamp::from_ros(r.truth[0].header.stamp);
    let (mut own, mut start) = (Vec::new(), Vec::new());
    for (_, frame, _) in r.lidar.iter().filter(|(_, f, _)| f.stamp.secs_since(t0) >= after) {
        let Some(at_start) = truth.at(frame.stamp) else { continue };
        for (i, p) in frame.points.iter().enumerate() {
            let Some(pose) = frame.point_stamp(i).and_then(|t| truth.at(t)) else { continue };
            let pw = pose * t_bl * p.position();
            if region(&pw) {
                own.push(dist(&pw));
                start.push(dist(&(at_start * t_bl * p.position())));
            }
        }
    }
    (own, start)
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

#[test]
fn lidar_points_lie_on_known_planes_with_the_truth_at_their_own_time() {
    let r = rec();
    // The floor between the loop's south side and the tables, clear of furniture (lab.toml).
    let floor = |p: &Point3<f64>| (-0.2..4.0).contains(&p.x) && (-2.8..-0.95).contains(&p.y) && p.z.abs() < 0.15;
    let (own, start) = plane_residuals(r, 1.0, floor, |p| p.z);
    assert!(own.len() > 5_000, "{} floor points", own.len());
    let mean = own.iter().sum::<f64>() / own.len() as f64;
    let (rms_own, rms_start) = (rms(&own), rms(&start));
    eprintln!(
        "floor: {} points, mean {mean:.4} m, rms {rms_own:.4} m (own time) vs {rms_start:.4} m (frame start)",
        own.len()
    );
    assert!(mean.abs() < 0.003, "floor mean residual {mean}");
    assert!(rms_own < 0.012, "floor residual rms {rms_own} (range noise 2 cm along oblique beams)");
    assert!(rms_start > 2.0 * rms_own, "frames carry motion distortion: {rms_start} vs {rms_own}");

    // The east (brick) wall's inner face x = 4.9, away from the checkerboard stand and the boxes in front of it.
    let wall = |p: &Point3<f64>| {
        let clear = !(-2.4..-1.2).contains(&p.y) && !(1.9..3.1).contains(&p.y) && !(0.3..0.9).contains(&p.y);
        (p.x - 4.9).abs() < 0.15 && clear && (0.15..2.8).contains(&p.z) && p.y.abs() < 3.7
    };
    let (own, _) = plane_residuals(r, 0.0, wall, |p| p.x - 4.9);
    assert!(own.len() > 2_000, "{} wall points", own.len());
    let mean = own.iter().sum::<f64>() / own.len() as f64;
    eprintln!("east wall: {} points, mean {mean:.4} m, rms {:.4} m", own.len(), rms(&own));
    assert!(mean.abs() < 0.004 && rms(&own) < 0.03, "wall residual mean {mean} rms {}", rms(&own));
}

#[test]
fn lidar_intensity_follows_the_checkerboards_reflectance() {
    let r = rec();
    let world = lab();
    let board = world.material_index("checkerboard").expect("lab has a checkerboard");
    let prim = world.primitives.iter().find(|p| p.material == board).expect("board quad");
    let Shape::Quad { pose, half } = prim.shape else { panic!("the board is a quad") };
    let Pattern::Checker { size } = world.materials[board].pattern else { panic!("checker pattern") };
    let truth = r.truth_track();
    let t_bl = r.static_tf(frames::BASE, frames::LIDAR);
    let (mut dark, mut bright) = (Vec::new(), Vec::new());
    for (_, frame, _) in &r.lidar {
        for (i, p) in frame.points.iter().enumerate() {
            let Some(t) = frame.point_stamp(i).and_then(|t| truth.at(t)) else { continue };
            let local = pose.inverse() * (t * t_bl * p.position());
            let (u, v) = (local.x + half.x, local.y + half.y);
            // Inside the board, at least 2 cm from any cell border (beam footprint and range noise).
            let (fu, fv) = ((u / size).fract() * size, (v / size).fract() * size);
            let inside = local.z.abs() < 0.06 && u > 0.0 && v > 0.0 && u < 2.0 * half.x && v < 2.0 * half.y;
            if !inside || fu.min(size - fu) < 0.02 || fv.min(size - fv) < 0.02 {
                continue;
            }
            let phase = ((u / size).floor() as i64 + (v / size).floor() as i64).rem_euclid(2);
            if phase == 0 { dark.push(p.intensity) } else { bright.push(p.intensity) }
        }
    }
    assert!(dark.len() > 20 && bright.len() > 20, "{} dark, {} bright board points", dark.len(), bright.len());
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let (d, b) = (mean(&dark), mean(&bright));
    eprintln!("board intensity: dark {d:.1} ({} pts), bright {b:.1} ({} pts)", dark.len(), bright.len());
    // Reflectance 0.05 vs 0.85 on Livox's 0–150 diffuse scale, times the cosine of incidence (board ≈ facing).
    assert!(d < 15.0 && b > 90.0 && b < 130.0, "dark {d}, bright {b}");
}

/// plumb_bob projection written out here from the recorded K and D (independently of msgs' camera model).
fn project(info: &sensor_msgs::CameraInfo, p: &Point3<f64>) -> Option<(f64, f64)> {
    if p.z <= 0.1 {
        return None;
    }
    let (x, y) = (p.x / p.z, p.y / p.z);
    let (k1, k2, p1, p2, k3) = (info.d[0], info.d[1], info.d[2], info.d[3], info.d[4]);
    let r2 = x * x + y * y;
    let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    Some((info.k[0] * xd + info.k[2], info.k[4] * yd + info.k[5]))
}

/// An image as grey levels (mean of R, G, B), sampled bilinearly.
struct Grey {
    w: usize,
    h: usize,
    px: Vec<f64>,
}

impl Grey {
    fn new(img: &Image) -> Grey {
        let px =
            img.data.chunks_exact(3).map(|c| (f64::from(c[0]) + f64::from(c[1]) + f64::from(c[2])) / 3.0).collect();
        Grey { w: img.width as usize, h: img.height as usize, px }
    }

    fn at(&self, u: f64, v: f64) -> f64 {
        let (u0, v0) = (u.floor().clamp(0.0, (self.w - 2) as f64), v.floor().clamp(0.0, (self.h - 2) as f64));
        let (a, b) = (u - u0, v - v0);
        let i = v0 as usize * self.w + u0 as usize;
        let p = &self.px;
        p[i] * (1.0 - a) * (1.0 - b)
            + p[i + 1] * a * (1.0 - b)
            + p[i + self.w] * (1.0 - a) * b
            + p[i + self.w + 1] * a * b
    }
}

/// The point-symmetry centre of a checker corner near `(u, v)`: where `I(p + d) = I(p - d)` best over a disc
/// (an affine view of a checker corner is point-symmetric). Coarse 0.5 px search over ±3 px, then 0.1 px steps.
fn locate_corner(img: &Grey, u: f64, v: f64) -> Option<(f64, f64)> {
    let offsets: Vec<(f64, f64)> = (-4i32..=4)
        .flat_map(|dv| (-4i32..=4).map(move |du| (du, dv)))
        .filter(|&(du, dv)| (dv > 0 || (dv == 0 && du > 0)) && du * du + dv * dv <= 16)
        .map(|(du, dv)| (f64::from(du), f64::from(dv)))
        .collect();
    let (lo, hi) = offsets.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &(du, dv)| {
        let g = img.at(u + du, v + dv);
        (lo.min(g), hi.max(g))
    });
    if hi - lo < 80.0 {
        return None;
    }
    let asym = |pu: f64, pv: f64| -> f64 {
        offsets.iter().map(|&(du, dv)| (img.at(pu + du, pv + dv) - img.at(pu - du, pv - dv)).powi(2)).sum()
    };
    let search = |cu: f64, cv: f64, half: i32, step: f64| {
        let mut best = (f64::INFINITY, cu, cv);
        for j in -half..=half {
            for i in -half..=half {
                let (pu, pv) = (cu + f64::from(i) * step, cv + f64::from(j) * step);
                let s = asym(pu, pv);
                if s < best.0 {
                    best = (s, pu, pv);
                }
            }
        }
        (best.1, best.2)
    };
    let (cu, cv) = search(u, v, 6, 0.5);
    Some(search(cu, cv, 5, 0.1))
}

#[test]
fn checkerboard_corners_are_where_the_pinhole_model_projects_them() {
    let r = rec();
    let world = lab();
    let board = world.material_index("checkerboard").expect("checkerboard");
    let prim = world.primitives.iter().find(|p| p.material == board).expect("board quad");
    let Shape::Quad { pose, half } = prim.shape else { panic!("quad") };
    let Pattern::Checker { size } = world.materials[board].pattern else { panic!("checker") };
    let (nu, nv) = ((2.0 * half.x / size).round() as i32, (2.0 * half.y / size).round() as i32);
    let corners: Vec<Point3<f64>> = (1..nu)
        .flat_map(|i| (1..nv).map(move |j| (i, j)))
        .map(|(i, j)| pose * Point3::new(-half.x + f64::from(i) * size, -half.y + f64::from(j) * size, 0.0))
        .collect();

    let truth = r.truth_at();
    let head: HashMap<i64, Isometry3<f64>> =
        r.tf.iter()
            .map(|m| (stamp_of(&m.transforms[0].header).nanos(), transform_from_ros(&m.transforms[0].transform)))
            .collect();
    let t_head_camera = r.static_tf(frames::HEAD, frames::CAMERA);
    let mut errors = Vec::new();
    let mut bias = (0.0, 0.0);
    let mut frames_used = 0;
    for (img, info) in r.images.iter().zip(&r.infos) {
        // Frames whose stamp has a truth sample and a head transform (every third frame: 100 ms).
        let (Some(odom), Some(t_base_head)) = (truth.get(&img.stamp.nanos()), head.get(&img.stamp.nanos())) else {
            continue;
        };
        let t_world_camera = pose_from_ros(&odom.pose.pose) * t_base_head * t_head_camera;
        let cam_from_world = t_world_camera.inverse();
        let mut found = 0;
        let grey = Grey::new(img);
        for c in &corners {
            let Some((u, v)) = project(info, &(cam_from_world * c)) else { continue };
            if !(12.0..628.0).contains(&u) || !(12.0..468.0).contains(&v) {
                continue;
            }
            if let Some((fu, fv)) = locate_corner(&grey, u, v) {
                errors.push(((fu - u).powi(2) + (fv - v).powi(2)).sqrt());
                bias = (bias.0 + fu - u, bias.1 + fv - v);
                found += 1;
            }
        }
        if found >= 20 {
            frames_used += 1;
        }
    }
    assert!(frames_used >= 3, "the board is seen in {frames_used} checked frames");
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    let max = errors[errors.len() - 1];
    let bias = (bias.0 / errors.len() as f64, bias.1 / errors.len() as f64);
    eprintln!(
        "{} corners in {frames_used} frames: median {median:.3} px, max {max:.3} px, mean offset ({:.3}, {:.3}) px",
        errors.len(),
        bias.0,
        bias.1
    );
    assert!(median < 0.4 && max < 1.0, "corner reprojection: median {median} px, max {max} px");
    assert!(bias.0.hypot(bias.1) < 0.15, "no systematic offset: {bias:?} px");
}

#[test]
fn depth_is_aligned_and_metric() {
    let r = rec();
    let truth = r.truth_at();
    let head: HashMap<i64, Isometry3<f64>> =
        r.tf.iter()
            .map(|m| (stamp_of(&m.transforms[0].header).nanos(), transform_from_ros(&m.transforms[0].transform)))
            .collect();
    let t_head_camera = r.static_tf(frames::HEAD, frames::CAMERA);
    let mut errors = Vec::new();
    let mut valid = 0usize;
    let mut total = 0usize;
    for (d, info) in r.depth.iter().zip(&r.infos) {
        let (Some(odom), Some(t_bh)) = (truth.get(&d.stamp.nanos()), head.get(&d.stamp.nanos())) else { continue };
        let t_wc = pose_from_ros(&odom.pose.pose) * t_bh * t_head_camera;
        let cam = msgs::CameraIntrinsics::from_camera_info(info).expect("plumb_bob");
        // Pixels looking at the floor: their depth, back-projected, must land on z = 0.
        for v in (300..480).step_by(12) {
            for u in (0..640).step_by(12) {
                total += 1;
                let Some(z) = d.depth_m(u, v) else { continue };
                valid += 1;
                let ray = cam.ray(f64::from(u), f64::from(v)).expect("ray");
                let p = t_wc * Point3::from(ray * (f64::from(z) / ray.z));
                let floor_area = (-0.2..4.0).contains(&p.x) && (-2.8..-0.95).contains(&p.y);
                if floor_area && p.z.abs() < 0.1 {
                    errors.push(p.z);
                }
            }
        }
    }
    assert!(errors.len() > 500, "{} floor depth pixels", errors.len());
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    eprintln!(
        "depth on the floor: {} px, mean {mean:.4} m, rms {:.4} m; {valid}/{total} valid",
        errors.len(),
        rms(&errors)
    );
    assert!(mean.abs() < 0.004 && rms(&errors) < 0.01, "depth floor residual mean {mean}, rms {}", rms(&errors));
    assert!(valid as f64 > 0.9 * total as f64, "most floor pixels have depth: {valid}/{total}");
}

#[test]
fn imu_reads_the_true_body_rate_and_gravity_plus_bias_and_noise() {
    let r = rec();
    let cfg = config();
    let truth = r.truth_at();
    let r_bi = r.static_tf(frames::BASE, frames::IMU).rotation;
    // Gyro minus the true rate (the odometry twist is in the base frame), where an IMU and a truth stamp coincide.
    let mut residuals = Vec::new();
    let mut true_rates = Vec::new();
    for m in &r.imu {
        let Some(o) = truth.get(&stamp_of(&m.header).nanos()) else { continue };
        let w = &o.twist.twist.angular;
        let w_imu = r_bi.inverse() * Vector3::new(w.x, w.y, w.z);
        let g = &m.angular_velocity;
        residuals.push(Vector3::new(g.x, g.y, g.z) - w_imu);
        true_rates.push(w_imu.norm());
    }
    assert!(residuals.len() >= 390, "{} coinciding samples", residuals.len());
    let n = residuals.len() as f64;
    let mean: Vector3<f64> = residuals.iter().sum::<Vector3<f64>>() / n;
    let sd = (residuals.iter().map(|x| (x - mean).norm_squared()).sum::<f64>() / (3.0 * n)).sqrt();
    let sigma = cfg.imu.gyro_noise_density * cfg.imu.rate_hz.sqrt();
    let rate_rms = (true_rates.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    eprintln!("gyro: bias estimate {mean:?}, noise {sd:.5} rad/s (σ {sigma:.5}), true rate rms {rate_rms:.3} rad/s");
    assert!(sd > 0.8 * sigma && sd < 1.3 * sigma, "gyro noise {sd} vs σ {sigma}");
    assert!(mean.norm() < 5.0 * cfg.imu.gyro_bias_initial, "gyro bias {}", mean.norm());
    assert!(rate_rms > 20.0 * sigma, "the body really turns ({rate_rms} rad/s rms): the check is not vacuous");
    // Standing still (first 0.5 s): the accelerometer reads gravity, rotated into the IMU frame.
    let t0 = stamp_of(&r.imu[0].header);
    let mut f_sum = Vector3::zeros();
    let mut up_sum = Vector3::zeros();
    let mut k = 0.0;
    for m in r.imu.iter().filter(|m| stamp_of(&m.header).secs_since(t0) < 0.45) {
        let Some(o) = truth.get(&stamp_of(&m.header).nanos()) else { continue };
        let r_wi = pose_from_ros(&o.pose.pose).rotation * r_bi;
        let a = &m.linear_acceleration;
        f_sum += Vector3::new(a.x, a.y, a.z);
        up_sum += r_wi.inverse() * Vector3::z();
        k += 1.0;
    }
    let f = f_sum / k;
    let up = (up_sum / k).normalize();
    let angle = f.normalize().dot(&up).clamp(-1.0, 1.0).acos();
    assert!((f.norm() - cfg.imu.gravity).abs() < 0.1, "|f| at rest {}", f.norm());
    assert!(angle < 0.012, "gravity direction off by {angle} rad (bias ≈ 0.02 m/s²)");
}

#[test]
fn independent_readers_decode_every_message() {
    let r = rec();
    let Some(py) = humanoid_tests::python_with(&["mcap", "mcap_ros2", "rosbags", "cv2"]) else { return };
    let path = r.path.to_str().expect("utf-8 path");
    let script = r#"
import json, sys
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
counts, first = {}, {}
with open(sys.argv[1], 'rb') as f:
    reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
    profile = reader.get_header().profile
    for schema, channel, message, msg in reader.iter_decoded_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if channel.topic in first:
            continue
        t = channel.topic
        if t == '/livox/lidar':
            first[t] = {'fields': [[f.name, f.offset, f.datatype] for f in msg.fields], 'point_step': msg.point_step,
                        'width': msg.width, 'bytes': len(msg.data), 'stamp': [msg.header.stamp.sec, msg.header.stamp.nanosec]}
        elif t == '/imu/data':
            first[t] = [msg.angular_velocity.x, msg.linear_acceleration.z, msg.orientation_covariance[0]]
        elif t == '/camera/camera_info':
            first[t] = [msg.distortion_model, list(msg.d), list(msg.k)]
        elif t == '/camera/image_raw/compressed':
            import cv2, numpy as np
            bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
            first[t] = [msg.format, list(bgr.shape), [float(bgr[:, :, c].mean()) for c in (2, 1, 0)],
                        [msg.header.stamp.sec, msg.header.stamp.nanosec]]
        elif t == '/camera/image_raw' or t == '/camera/depth':
            first[t] = [msg.encoding, msg.width, msg.height, msg.step, len(msg.data)]
        elif t == '/ground_truth/odom':
            p = msg.pose.pose.position
            first[t] = [msg.child_frame_id, p.x, p.y, p.z]
        elif t == '/tf_static':
            first[t] = [[x.header.frame_id, x.child_frame_id, x.transform.translation.x] for x in msg.transforms]
        elif t == '/joint_states':
            first[t] = [list(msg.name), list(msg.position)]
print(json.dumps({'profile': profile, 'counts': counts, 'first': first}))
"#;
    let out = humanoid_tests::run_python(&py, script, &[path]);
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("json from the mcap reader");
    assert_eq!(v["profile"], "ros2");
    for t in &r.summary.topics {
        assert_eq!(v["counts"][&t.topic].as_u64(), Some(t.message_count), "mcap-ros2 decoded all of {}", t.topic);
    }
    let first = &v["first"];
    let (_, frame, pc) = &r.lidar[0];
    assert_eq!(first[topics::LIDAR.name]["bytes"].as_u64(), Some(pc.data.len() as u64));
    assert_eq!(first[topics::LIDAR.name]["width"].as_u64(), Some(frame.points.len() as u64));
    assert_eq!(first[topics::LIDAR.name]["fields"][6], serde_json::json!(["t", 20, 6]));
    assert_eq!(first[topics::IMU.name][0].as_f64(), Some(r.imu[0].angular_velocity.x));
    assert_eq!(first[topics::IMU.name][2].as_f64(), Some(-1.0));
    assert_eq!(first[topics::CAMERA_INFO.name][0], "plumb_bob");
    assert_eq!(first[topics::CAMERA_INFO.name][1].as_array().map(|a| a.len()), Some(5));
    // The JPEG as OpenCV decodes it: our format string, the size, and the same colours (RGB, not BGR) as ours.
    let jpeg = &first[topics::CAMERA_IMAGE_COMPRESSED.name];
    assert_eq!(jpeg[0], "rgb8; jpeg compressed bgr8");
    assert_eq!(jpeg[1], serde_json::json!([480, 640, 3]));
    let t0 = r.images[0].stamp.to_ros();
    assert_eq!(jpeg[3], serde_json::json!([t0.sec, t0.nanosec]));
    for c in 0..3 {
        let ours = r.images[0].data.iter().skip(c).step_by(3).map(|&v| f64::from(v)).sum::<f64>() / (640.0 * 480.0);
        let cv = jpeg[2][c].as_f64().expect("mean");
        assert!((ours - cv).abs() < 0.5, "channel {c}: mean {ours} here, {cv} in OpenCV");
    }
    assert_eq!(first[topics::CAMERA_DEPTH.name], serde_json::json!(["32FC1", 640, 480, 2560, 1228800]));
    assert_eq!(first[topics::GROUND_TRUTH.name][0], frames::BASE);
    assert_eq!(first[topics::GROUND_TRUTH.name][1].as_f64(), Some(r.truth[0].pose.pose.position.x));
    assert_eq!(first[topics::TF_STATIC.name][0][1], frames::LIDAR);
    assert_eq!(first[topics::JOINT_STATES.name][0].as_array().map(|a| a.len()), Some(18));

    let script = r#"
import json, sys
from pathlib import Path
from rosbags.highlevel import AnyReader
counts, types = {}, {}
# No default typestore: every type must come from the bag's own ros2msg schemas.
with AnyReader([Path(sys.argv[1])]) as reader:
    for c in reader.connections:
        types[c.topic] = c.msgtype
    for conn, ts, raw in reader.messages():
        msg = reader.deserialize(raw, conn.msgtype)
        counts[conn.topic] = counts.get(conn.topic, 0) + 1
        if conn.topic == '/livox/lidar' and counts[conn.topic] == 1:
            point_step = msg.point_step
    print(json.dumps({'counts': counts, 'types': types, 'point_step': point_step,
                      'duration': reader.duration, 'start': reader.start_time}))
"#;
    let out = humanoid_tests::run_python(&py, script, &[path]);
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("json from rosbags");
    for t in &r.summary.topics {
        assert_eq!(v["counts"][&t.topic].as_u64(), Some(t.message_count), "rosbags decoded all of {}", t.topic);
        assert_eq!(v["types"][&t.topic].as_str(), Some(t.schema_name.as_str()));
    }
    assert_eq!(v["point_step"], 24);
    assert_eq!(v["start"].as_i64(), Some(r.summary.start.nanos()));
}

/// `recording.image_format = "raw"` writes sensor_msgs/Image as older recordings have it; the reader gives the same
/// frames from it as from the JPEG default, within the JPEG's loss.
#[test]
fn raw_images_on_request_read_like_the_jpeg_ones() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let images = |format: msgs::ImageFormat, name: &str| {
        let path = dir.join(name);
        let (world, mut cfg, model) = (lab(), config(), model());
        cfg.recording.image_format = format;
        let motion = ScriptedMotion::new(&cfg.motion, &world, &model, SEED).expect("motion");
        let opts = RecordOptions {
            duration_s: 0.2,
            seed: SEED,
            depth: false,
            world_label: "lab.toml".into(),
            motion_label: "scripted".into(),
        };
        let file = std::fs::File::create(&path).expect("create");
        record(&world, &cfg, &model, &motion, &opts, std::io::BufWriter::new(file), &mut |_| {}).expect("records");
        let rec = msgs::Recording::open(&path).expect("opens");
        let topic = rec.colour_topic().expect("colour images");
        let imgs: Vec<Image> = rec.colour_images().expect("reads").collect::<Result<_, _>>().expect("decodes");
        let bytes = rec.file_len();
        let _ = std::fs::remove_file(&path);
        (topic, imgs, bytes)
    };
    let (raw_topic, raw, raw_bytes) = images(msgs::ImageFormat::Raw, "sensors_raw.mcap");
    let (jpeg_topic, jpeg, jpeg_bytes) = images(msgs::ImageFormat::Jpeg, "sensors_jpeg.mcap");
    assert_eq!((raw_topic, jpeg_topic), (topics::CAMERA_IMAGE.name, topics::CAMERA_IMAGE_COMPRESSED.name));
    assert_eq!(raw.len(), 6);
    assert_eq!(raw.len(), jpeg.len());
    for (a, b) in raw.iter().zip(&jpeg) {
        assert_eq!((a.stamp, a.width, a.height, a.encoding), (b.stamp, b.width, b.height, b.encoding));
        let mean =
            a.data.iter().zip(&b.data).map(|(x, y)| f64::from(x.abs_diff(*y))).sum::<f64>() / a.data.len() as f64;
        assert!(mean < 4.0, "mean JPEG error {mean} counts");
    }
    assert!(jpeg_bytes * 3 < raw_bytes, "JPEG {jpeg_bytes} B vs raw {raw_bytes} B");
}

#[test]
fn the_same_seed_gives_the_same_file() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let (a, b, c) = (dir.join("sensors_seed_a.mcap"), dir.join("sensors_seed_b.mcap"), dir.join("sensors_seed_c.mcap"));
    record_to(&a, 11, 0.2, false);
    record_to(&b, 11, 0.2, false);
    record_to(&c, 12, 0.2, false);
    let (ba, bb, bc) = (std::fs::read(&a).expect("a"), std::fs::read(&b).expect("b"), std::fs::read(&c).expect("c"));
    assert!(ba == bb, "same seed, same bytes ({} vs {} bytes)", ba.len(), bb.len());
    assert!(ba != bc, "another seed, other noise");
    for p in [a, b, c] {
        let _ = std::fs::remove_file(p);
    }
}
