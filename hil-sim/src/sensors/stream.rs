//! LiDAR + IMU + ground truth of a run, generated in memory without the camera (for odometry tests and benchmarks:
//! a minute of data in seconds), and the same written as an MCAP with the recorder's topics, types and QoS (those of
//! [`msgs::topics`]).
//!
//! The frames, samples and truth are those [`super::record`] writes for the same world, config, motion and seed
//! (same random streams), minus the camera topics, joint states and `/tf`.

use std::io::{Seek, Write};

use kinematics::RobotModel;
use msgs::convert::odometry;
use msgs::ros::tf2_msgs;
use msgs::{ImuSample, LidarFrame, McapWriter, Stamp, StampedTransform, Trajectory, frames, topics};
use nalgebra::Isometry3;
use rayon::prelude::*;

use super::SensorError;
use super::config::SensorsConfig;
use super::imu::Imu;
use super::lidar::Mid70;
use super::motion::{MotionSource, velocity_world};
use super::raycast::Scene;
use super::world::World;

/// A run's LiDAR frames, IMU samples and ground truth `T_world_base`.
#[derive(Debug, Clone)]
pub struct LidarImuRun {
    pub lidar: Vec<LidarFrame>,
    pub imu: Vec<ImuSample>,
    /// `T_world_base` at the recording's truth rate.
    pub truth: Trajectory,
    pub t_base_lidar: Isometry3<f64>,
    pub t_base_imu: Isometry3<f64>,
    /// Stamp of simulated t = 0.
    pub start: Stamp,
}

fn ns_at(i: u64, rate_hz: f64) -> i64 {
    (i as f64 * 1e9 / rate_hz).round() as i64
}

/// Generates `duration_s` (whole LiDAR frames, at least one) of LiDAR, IMU and truth. LiDAR frames are cast in
/// parallel (rayon); the result does not depend on the thread count.
pub fn generate_lidar_imu(
    world: &World,
    cfg: &SensorsConfig,
    model: &RobotModel,
    motion: &dyn MotionSource,
    duration_s: f64,
    seed: u64,
) -> Result<LidarImuRun, SensorError> {
    if !(duration_s.is_finite() && duration_s > 0.0) {
        return Err(SensorError::Record { reason: format!("duration {duration_s} s must be > 0") });
    }
    let scene = Scene::new(world);
    let lidar = Mid70::new(&cfg.lidar)?;
    let start = Stamp(cfg.recording.start_time_ns);
    let n_frames = ((duration_s * cfg.lidar.frame_rate_hz + 1e-9).floor() as u64).max(1);
    let t_base_lidar = model.t_base_lidar();
    let t_base_imu = model.t_base_imu();
    let lidar_frames: Vec<LidarFrame> = (0..n_frames)
        .into_par_iter()
        .map(|k| lidar.scan(k, start, &scene, world, motion, &t_base_lidar, seed))
        .collect();
    let t_end_ns = ns_at(n_frames, cfg.lidar.frame_rate_hz);

    let mut imu = Imu::new(&cfg.imu, seed);
    let (sg, sa) = imu.sample_sigma();
    let mut samples = Vec::new();
    let mut i = 0u64;
    while ns_at(i, cfg.imu.rate_hz) < t_end_ns {
        let ns = ns_at(i, cfg.imu.rate_hz);
        let (gyro, accel) = imu.sample(motion, &t_base_imu, ns as f64 * 1e-9);
        samples.push(ImuSample {
            stamp: start.add_nanos(ns).add_secs(cfg.imu.time_offset_s),
            frame_id: frames::IMU.into(),
            angular_velocity: gyro,
            linear_acceleration: accel,
            orientation: None,
            gyro_variance: sg * sg,
            accel_variance: sa * sa,
        });
        i += 1;
    }
    let mut truth = Trajectory::new(frames::WORLD, frames::BASE);
    let mut j = 0u64;
    while ns_at(j, cfg.recording.truth_rate_hz) < t_end_ns {
        let ns = ns_at(j, cfg.recording.truth_rate_hz);
        truth.push(start.add_nanos(ns), motion.t_world_base(ns as f64 * 1e-9));
        j += 1;
    }
    // One more truth sample at the end, so that the last frame's end time lies inside the truth's span.
    truth.push(start.add_nanos(t_end_ns), motion.t_world_base(t_end_ns as f64 * 1e-9));
    Ok(LidarImuRun { lidar: lidar_frames, imu: samples, truth, t_base_lidar, t_base_imu, start })
}

/// Writes a run as MCAP with the recorder's topics (`/livox/lidar`, `/imu/data`, `/tf_static`,
/// `/ground_truth/odom`), in log-time order (a LiDAR frame logged at its period's end, as a driver hands it over).
/// `frame_period_ns` is the LiDAR frame period. The truth twist is differentiated from `motion` when given.
pub fn write_lidar_imu_mcap<W: Write + Seek>(
    run: &LidarImuRun,
    frame_period_ns: i64,
    motion: Option<&dyn MotionSource>,
    out: W,
) -> Result<W, SensorError> {
    let mut w = McapWriter::new(out)?;
    let t_lidar = w.add(topics::LIDAR)?;
    let t_imu = w.add(topics::IMU)?;
    let t_static = w.add(topics::TF_STATIC)?;
    let t_truth = w.add(topics::GROUND_TRUTH)?;
    let st = |parent: &str, child: &str, t: Isometry3<f64>| {
        StampedTransform { stamp: run.start, parent: parent.into(), child: child.into(), transform: t }.to_ros()
    };
    let tf = tf2_msgs::TFMessage {
        transforms: vec![
            st(frames::BASE, frames::LIDAR, run.t_base_lidar),
            st(frames::BASE, frames::IMU, run.t_base_imu),
        ],
    };
    w.write(t_static, run.start, &tf)?;

    enum Item<'a> {
        Lidar(&'a LidarFrame),
        Imu(&'a ImuSample),
        Truth(Stamp, Isometry3<f64>),
    }
    let mut items: Vec<(Stamp, usize, Item)> = Vec::new();
    for (k, f) in run.lidar.iter().enumerate() {
        items.push((f.stamp.add_nanos(frame_period_ns), k, Item::Lidar(f)));
    }
    for (k, s) in run.imu.iter().enumerate() {
        items.push((s.stamp, k, Item::Imu(s)));
    }
    for (k, (t, p)) in run.truth.samples().iter().enumerate() {
        items.push((*t, k, Item::Truth(*t, *p)));
    }
    items.sort_by_key(|(t, k, _)| (*t, *k));
    for (log, _, item) in items {
        match item {
            Item::Lidar(f) => w.write(t_lidar, log, &f.to_pointcloud2())?,
            Item::Imu(s) => w.write(t_imu, log, &s.to_ros())?,
            Item::Truth(t, pose) => {
                let (v, om) = match motion {
                    Some(m) => velocity_world(|s| m.t_world_base(s), t.secs_since(run.start)),
                    None => (nalgebra::Vector3::zeros(), nalgebra::Vector3::zeros()),
                };
                let r_inv = pose.rotation.inverse();
                let odom = odometry(t, frames::WORLD, frames::BASE, &pose, &(r_inv * v), &(r_inv * om));
                w.write(t_truth, log, &odom)?;
            }
        }
    }
    Ok(w.finish()?)
}
