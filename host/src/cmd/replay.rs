//! `humanoid replay run.mcap`: re-runs the estimators from a run's log — the logged IMU samples and full LiDAR frames
//! fed in the logged order, with the robot model and odometry config the run attached — and compares the poses with
//! the ones the run logged on `/odom`. The runtime feeds its odometry in one fixed order, so they must be identical.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use kinematics::RobotModel;
use msgs::ros::{nav_msgs, sensor_msgs};
use msgs::{ImuSample, LidarFrame, Recording, topics};
use slam::lio::LioConfig;

use crate::runtime::odometry::{self, Odometry};

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// A log of `humanoid run --mcap` (a `.part` file of a killed run works too, up to its damage).
    #[arg(value_name = "run.mcap")]
    pub recording: PathBuf,
    /// Odometry parameters to use instead of the ones the run attached.
    #[arg(long)]
    pub lio: Option<PathBuf>,
    /// Write the replayed trajectory in TUM format (`t x y z qx qy qz qw`).
    #[arg(long, value_name = "traj.txt")]
    pub tum: Option<PathBuf>,
    /// Print the summary as one JSON line.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, serde::Serialize)]
struct ReplaySummary {
    imu_samples: u64,
    lidar_frames: u64,
    poses: u64,
    logged_poses: u64,
    /// Every replayed pose equals the logged one bit for bit (same stamps, same numbers).
    identical: bool,
    max_position_diff_m: f64,
    log_complete: bool,
}

pub fn run(args: &ReplayArgs) -> Result<()> {
    let rec = Recording::open(&args.recording)?;
    let extras = rec.extras()?;
    let robot = extras.attachment("config/robot.toml").context("the log has no config/robot.toml attachment")?;
    let model = RobotModel::from_toml_str(std::str::from_utf8(robot).context("config/robot.toml is not UTF-8")?)
        .context("the logged robot model")?;
    let cfg = match (&args.lio, extras.attachment("config/lio.toml")) {
        (Some(p), _) => LioConfig::load(p)?,
        (None, Some(text)) => LioConfig::from_toml_str(std::str::from_utf8(text).context("lio.toml is not UTF-8")?)?,
        (None, None) => LioConfig::default(),
    };
    let mut odo = Odometry::with_config(cfg, model.t_base_imu(), model.t_base_lidar())?;
    let (mut imu_n, mut lidar_n) = (0u64, 0u64);
    let mut replayed = Vec::new();
    let mut logged = Vec::new();
    // The run's own log: its full frames are on /livox/lidar.
    let (imu, lidar, odom) = (topics::IMU.name, topics::LIDAR.name, topics::ODOM.name);
    let mut reader = rec.messages_on(&[imu, lidar, odom])?;
    for m in reader.by_ref() {
        match m.topic.as_str() {
            t if t == imu => {
                let s = ImuSample::from_ros(&m.decode::<sensor_msgs::Imu>()?);
                odo.push_imu(&s);
                imu_n += 1;
            }
            t if t == lidar => {
                let f = LidarFrame::from_pointcloud2(&m.decode::<sensor_msgs::PointCloud2>()?)?;
                lidar_n += 1;
                if let Some(p) = odo.push_lidar(&f) {
                    replayed.push(odometry::to_ros(&p));
                }
            }
            t if t == odom => logged.push(m.decode::<nav_msgs::Odometry>()?),
            _ => {}
        }
    }
    // A killed run's log ends at its damage (the reader has warned): everything before it has been read.
    let complete = rec.is_complete() && !reader.ended_early();
    // A killed run may have logged the inputs of a pose whose own /odom message did not make it: compare the common part.
    let n = if complete { replayed.len().max(logged.len()) } else { replayed.len().min(logged.len()) };
    let mut identical = replayed.len() == logged.len() || !complete;
    let mut max_diff = 0.0f64;
    for i in 0..n {
        match (replayed.get(i), logged.get(i)) {
            (Some(a), Some(b)) => {
                if a != b {
                    identical = false;
                }
                let (pa, pb) = (&a.pose.pose.position, &b.pose.pose.position);
                max_diff = max_diff.max(((pa.x - pb.x).powi(2) + (pa.y - pb.y).powi(2) + (pa.z - pb.z).powi(2)).sqrt());
            }
            _ => identical = false,
        }
    }
    if let Some(path) = &args.tum {
        let poses: Vec<_> = replayed
            .iter()
            .map(|o| (msgs::Stamp::from_ros(o.header.stamp), msgs::convert::pose_from_ros(&o.pose.pose)))
            .collect();
        slam::eval::traj::write_tum(path, &poses)?;
    }
    let s = ReplaySummary {
        imu_samples: imu_n,
        lidar_frames: lidar_n,
        poses: replayed.len() as u64,
        logged_poses: logged.len() as u64,
        identical,
        max_position_diff_m: max_diff,
        log_complete: complete,
    };
    if args.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    if !identical {
        bail!("the replay differs from the logged odometry (max {:.3e} m)", max_diff);
    }
    Ok(())
}
