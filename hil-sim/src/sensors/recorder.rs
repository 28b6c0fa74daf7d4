//! Recording a run to MCAP, in the topics, types and QoS of [`msgs::topics`] (what a real robot's log has), plus
//! the truth:
//!
//! | topic | type | rate | frame |
//! | --- | --- | --- | --- |
//! | `/livox/lidar` | sensor_msgs/PointCloud2 (x y z intensity tag line t), full frames | 10 Hz | `lidar` |
//! | `/imu/data` | sensor_msgs/Imu (no orientation) | 400 Hz | `imu` |
//! | `/camera/image_raw/compressed` | sensor_msgs/CompressedImage JPEG (or PNG; `/camera/image_raw`, sensor_msgs/Image `rgb8`, with `recording.image_format = "raw"`) | 30 Hz | `camera` |
//! | `/camera/camera_info` | sensor_msgs/CameraInfo `plumb_bob` | 30 Hz | `camera` |
//! | `/camera/depth` | sensor_msgs/Image `32FC1` metres (when enabled) | 30 Hz | `camera` |
//! | `/joint_states` | sensor_msgs/JointState (18 joints, position + velocity) | 100 Hz | |
//! | `/tf` | tf2_msgs/TFMessage: `base → head` (the head joints) | 100 Hz | |
//! | `/tf_static` | tf2_msgs/TFMessage: `base → lidar`, `base → imu`, `head → camera` (latched) | once | |
//! | `/ground_truth/odom` | nav_msgs/Odometry `T_world_base`, twist in `base` | 200 Hz | `world` → `base` |
//!
//! Header stamps are the sensor's time of the data (a LiDAR frame's first point, an image's exposure, an IMU sample
//! plus the configured clock offset); log times are when a driver would hand the message over (a LiDAR frame at its
//! end). The run is cut into LiDAR frame periods: the camera and LiDAR of one period are rendered in parallel and
//! written, in log-time order, by a writer thread while the next period renders. Same inputs and seed, same bytes.

use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::sync::mpsc;

use kinematics::{Joint, RobotModel};
use msgs::ImageEncoding::Rgb8;
use msgs::convert::odometry;
use msgs::ros::tf2_msgs;
use msgs::{
    Image, ImuSample, JointStateSample, McapWriter, MsgsError, RosMessage, Stamp, StampedTransform, frames, topics,
};
use nalgebra::Isometry3;

use super::SensorError;
use super::camera::HeadCamera;
use super::config::SensorsConfig;
use super::imu::Imu;
use super::lidar::Mid70;
use super::motion::{MotionSource, velocity_world};
use super::raycast::Scene;
use super::world::World;

/// What to record.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordOptions {
    /// Simulated seconds; rounded down to whole LiDAR frames (at least one).
    pub duration_s: f64,
    pub seed: u64,
    /// Record `/camera/depth` (also on when `depth.enabled` in the config).
    pub depth: bool,
    /// Labels for the recording's metadata record (e.g. the world's file name and the motion's name).
    pub world_label: String,
    pub motion_label: String,
}

/// What was recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordStats {
    pub sim_seconds: f64,
    pub messages: BTreeMap<String, u64>,
    pub lidar_points: u64,
    pub lidar_frames: u64,
}

struct Outgoing {
    log_time: Stamp,
    channel: u16,
    data: Vec<u8>,
}

fn enc<M: RosMessage>(m: &M) -> Result<Vec<u8>, SensorError> {
    m.to_cdr().map_err(|source| SensorError::Msgs(MsgsError::Cdr { type_name: M::NAME, source }))
}

fn ns_at(i: u64, rate_hz: f64) -> i64 {
    (i as f64 * 1e9 / rate_hz).round() as i64
}

/// Records `opts.duration_s` of `motion` in `world` to `out`; calls `progress` with the simulated seconds done after
/// each LiDAR frame. Returns the sink (finished) and what was written.
#[allow(clippy::too_many_arguments)]
pub fn record<W: Write + Seek + Send>(
    world: &World,
    cfg: &SensorsConfig,
    model: &RobotModel,
    motion: &dyn MotionSource,
    opts: &RecordOptions,
    out: W,
    progress: &mut dyn FnMut(f64),
) -> Result<(W, RecordStats), SensorError> {
    if !(opts.duration_s.is_finite() && opts.duration_s > 0.0) {
        return Err(SensorError::Record { reason: format!("duration {} s must be > 0", opts.duration_s) });
    }
    let scene = Scene::new(world);
    let lidar = Mid70::new(&cfg.lidar)?;
    let camera = HeadCamera::new(&cfg.camera, &cfg.depth)?;
    let mut imu = Imu::new(&cfg.imu, opts.seed);
    let with_depth = opts.depth || cfg.depth.enabled;
    let start = Stamp(cfg.recording.start_time_ns);
    let n_frames = ((opts.duration_s * cfg.lidar.frame_rate_hz + 1e-9).floor() as u64).max(1);
    let t_base_lidar = model.t_base_lidar();
    let t_base_imu = model.t_base_imu();
    let t_head_camera = model.t_head_camera();
    let joint_names: Vec<String> = model.joint_names().iter().map(|s| s.to_string()).collect();

    let mut w = McapWriter::new(out)?;
    let ch_lidar = w.add(topics::LIDAR)?.channel_id();
    let ch_imu = w.add(topics::IMU)?.channel_id();
    let codec = cfg.recording.image_format.codec(cfg.recording.jpeg_quality);
    let (image_topic, ch_image) = match codec {
        Some(_) => (topics::CAMERA_IMAGE_COMPRESSED.name, w.add(topics::CAMERA_IMAGE_COMPRESSED)?.channel_id()),
        None => (topics::CAMERA_IMAGE.name, w.add(topics::CAMERA_IMAGE)?.channel_id()),
    };
    let ch_info = w.add(topics::CAMERA_INFO)?.channel_id();
    let ch_depth = if with_depth { Some(w.add(topics::CAMERA_DEPTH)?.channel_id()) } else { None };
    let ch_joints = w.add(topics::JOINT_STATES)?.channel_id();
    let ch_tf = w.add(topics::TF)?.channel_id();
    let ch_tf_static = w.add(topics::TF_STATIC)?.channel_id();
    let ch_truth = w.add(topics::GROUND_TRUTH)?.channel_id();

    let config_toml = toml::to_string(cfg).unwrap_or_default();
    w.write_metadata(
        "humanoid_sim",
        BTreeMap::from([
            ("generator".to_string(), concat!("hil-sim ", env!("CARGO_PKG_VERSION")).to_string()),
            ("world".to_string(), world.name.clone()),
            ("world_source".to_string(), opts.world_label.clone()),
            ("motion".to_string(), opts.motion_label.clone()),
            ("seed".to_string(), opts.seed.to_string()),
            ("duration_s".to_string(), format!("{}", n_frames as f64 / cfg.lidar.frame_rate_hz)),
            ("depth".to_string(), with_depth.to_string()),
            ("robot".to_string(), model.name().to_string()),
            ("sensors_toml".to_string(), config_toml),
        ]),
    )?;

    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut lidar_points = 0u64;
    let (tx, rx) = mpsc::sync_channel::<Vec<Outgoing>>(2);

    std::thread::scope(|s| -> Result<(W, RecordStats), SensorError> {
        let writer = s.spawn(move || -> Result<McapWriter<W>, MsgsError> {
            for batch in rx {
                for m in batch {
                    w.write_cdr(m.channel, m.log_time, m.log_time, &m.data)?;
                }
            }
            Ok(w)
        });

        let produced = (|| -> Result<(), SensorError> {
            // Static transforms first, latched.
            let st = |parent: &str, child: &str, t: Isometry3<f64>| {
                StampedTransform { stamp: start, parent: parent.into(), child: child.into(), transform: t }.to_ros()
            };
            let tf_static = tf2_msgs::TFMessage {
                transforms: vec![
                    st(frames::BASE, frames::LIDAR, t_base_lidar),
                    st(frames::BASE, frames::IMU, t_base_imu),
                    st(frames::HEAD, frames::CAMERA, t_head_camera),
                ],
            };
            let mut first = vec![Outgoing { log_time: start, channel: ch_tf_static, data: enc(&tf_static)? }];
            *counts.entry(topics::TF_STATIC.name.into()).or_default() += 1;

            let (mut i_imu, mut i_truth, mut i_joint, mut i_cam) = (0u64, 0u64, 0u64, 0u64);
            let imu_sigma = imu.sample_sigma();
            for k in 0..n_frames {
                let t1_ns = ns_at(k + 1, cfg.lidar.frame_rate_hz);
                let mut batch = std::mem::take(&mut first);
                let mut push = |batch: &mut Vec<Outgoing>, topic: &str, channel: u16, log_ns: i64, data: Vec<u8>| {
                    *counts.entry(topic.to_string()).or_default() += 1;
                    batch.push(Outgoing { log_time: start.add_nanos(log_ns), channel, data });
                };

                // Camera frames of this period (rendered below, alongside the LiDAR frame).
                let mut cams = Vec::new();
                while ns_at(i_cam, cfg.camera.rate_hz) < t1_ns {
                    cams.push(i_cam);
                    i_cam += 1;
                }
                let (scan, renders) = rayon::join(
                    || lidar.scan(k, start, &scene, world, motion, &t_base_lidar, opts.seed),
                    || {
                        cams.iter()
                            .map(|&j| {
                                let ns = ns_at(j, cfg.camera.rate_hz);
                                let t = ns as f64 * 1e-9;
                                let q = motion.joints(t);
                                let t_wc =
                                    motion.t_world_base(t) * model.t_base_camera(q[Joint::HeadPan], q[Joint::HeadTilt]);
                                let frame = camera.render(&scene, world, &t_wc, j, opts.seed, with_depth);
                                // Compressed here, beside the LiDAR scan, rather than on the writer's thread.
                                let (cw, chh) = (cfg.camera.width, cfg.camera.height);
                                let img = Image::new(start.add_nanos(ns), frames::CAMERA, cw, chh, Rgb8, frame.rgb)?;
                                Ok((ns, img.to_colour_cdr(codec)?.1, frame.depth))
                            })
                            .collect::<Result<Vec<_>, SensorError>>()
                    },
                );
                let renders = renders?;

                while ns_at(i_imu, cfg.imu.rate_hz) < t1_ns {
                    let ns = ns_at(i_imu, cfg.imu.rate_hz);
                    let (gyro, accel) = imu.sample(motion, &t_base_imu, ns as f64 * 1e-9);
                    let sample = ImuSample {
                        stamp: start.add_nanos(ns).add_secs(cfg.imu.time_offset_s),
                        frame_id: frames::IMU.into(),
                        angular_velocity: gyro,
                        linear_acceleration: accel,
                        orientation: None,
                        gyro_variance: imu_sigma.0 * imu_sigma.0,
                        accel_variance: imu_sigma.1 * imu_sigma.1,
                    };
                    push(&mut batch, topics::IMU.name, ch_imu, ns, enc(&sample.to_ros())?);
                    i_imu += 1;
                }

                while ns_at(i_truth, cfg.recording.truth_rate_hz) < t1_ns {
                    let ns = ns_at(i_truth, cfg.recording.truth_rate_hz);
                    let t = ns as f64 * 1e-9;
                    let pose = motion.t_world_base(t);
                    let (v, w) = velocity_world(|s| motion.t_world_base(s), t);
                    let r_inv = pose.rotation.inverse();
                    let odom =
                        odometry(start.add_nanos(ns), frames::WORLD, frames::BASE, &pose, &(r_inv * v), &(r_inv * w));
                    push(&mut batch, topics::GROUND_TRUTH.name, ch_truth, ns, enc(&odom)?);
                    i_truth += 1;
                }

                while ns_at(i_joint, cfg.recording.joint_rate_hz) < t1_ns {
                    let ns = ns_at(i_joint, cfg.recording.joint_rate_hz);
                    let t = ns as f64 * 1e-9;
                    let q = motion.joints(t);
                    let h = super::motion::DIFF_STEP_S;
                    let (qa, qb) = (motion.joints(t - h), motion.joints(t + h));
                    let stamp = start.add_nanos(ns);
                    let js = JointStateSample {
                        stamp,
                        names: joint_names.clone(),
                        position: Joint::ALL.iter().map(|j| q[*j]).collect(),
                        velocity: Joint::ALL.iter().map(|j| (qb[*j] - qa[*j]) / (2.0 * h)).collect(),
                        effort: Vec::new(),
                    };
                    push(&mut batch, topics::JOINT_STATES.name, ch_joints, ns, enc(&js.to_ros())?);
                    let head = StampedTransform {
                        stamp,
                        parent: frames::BASE.into(),
                        child: frames::HEAD.into(),
                        transform: model.t_base_head(q[Joint::HeadPan], q[Joint::HeadTilt]),
                    };
                    push(
                        &mut batch,
                        topics::TF.name,
                        ch_tf,
                        ns,
                        enc(&tf2_msgs::TFMessage { transforms: vec![head.to_ros()] })?,
                    );
                    i_joint += 1;
                }

                for (ns, image, depth) in renders {
                    let stamp = start.add_nanos(ns);
                    let (cw, chh) = (cfg.camera.width, cfg.camera.height);
                    push(&mut batch, image_topic, ch_image, ns, image);
                    let info = camera.intrinsics().to_camera_info(stamp, frames::CAMERA);
                    push(&mut batch, topics::CAMERA_INFO.name, ch_info, ns, enc(&info)?);
                    if let (Some(ch), Some(depth)) = (ch_depth, depth) {
                        let d = Image::from_depth_m(stamp, frames::CAMERA, cw, chh, &depth);
                        push(&mut batch, topics::CAMERA_DEPTH.name, ch, ns, enc(&d.to_ros())?);
                    }
                }

                lidar_points += scan.points.len() as u64;
                push(&mut batch, topics::LIDAR.name, ch_lidar, t1_ns, enc(&scan.to_pointcloud2())?);

                batch.sort_by_key(|m| m.log_time);
                tx.send(batch).map_err(|_| SensorError::Record { reason: "the MCAP writer stopped".into() })?;
                progress(t1_ns as f64 * 1e-9);
            }
            Ok(())
        })();
        drop(tx);
        let written = writer.join().map_err(|_| SensorError::Record { reason: "the MCAP writer panicked".into() })?;
        // A writer error explains a failed send: report it first.
        let w = written?;
        produced?;
        let sink = w.finish()?;
        Ok((
            sink,
            RecordStats {
                sim_seconds: n_frames as f64 / cfg.lidar.frame_rate_hz,
                messages: counts,
                lidar_points,
                lidar_frames: n_frames,
            },
        ))
    })
}
