//! The odometry on its own thread, behind `slam::lio`'s contract: IMU samples and LiDAR frames in, one pose per
//! frame out. The same [`Odometry`] runs in the live runtime and in `humanoid replay`, so a replay that feeds the
//! logged inputs in the logged order reproduces the logged poses exactly.

use anyhow::{Context, Result};
use msgs::{ImuSample, LidarFrame, Stamp};
use nalgebra::{Isometry3, Matrix6, Vector3};
use slam::lio::{Extrinsics, Lio, LioConfig, LioError};

use crate::configs::ConfigText;

/// One pose of the odometry.
#[derive(Debug, Clone, PartialEq)]
pub struct OdomPose {
    pub stamp: Stamp,
    pub t_odom_base: Isometry3<f64>,
    pub v_odom: Vector3<f64>,
    pub covariance: Matrix6<f64>,
    pub degenerate: bool,
    pub points_used: usize,
    pub ms: f64,
}

/// The estimator and its counters.
pub struct Odometry {
    lio: Lio,
    pub frames: u64,
    pub skipped: u64,
    pub poses: u64,
}

impl Odometry {
    /// The odometry with the parameters of `cfg` (a config file's text), or `slam::lio`'s defaults.
    pub fn new(cfg: Option<&ConfigText>, t_base_imu: Isometry3<f64>, t_base_lidar: Isometry3<f64>) -> Result<Odometry> {
        let cfg = match cfg {
            Some(c) => LioConfig::from_toml_named(&c.text, &c.path())?,
            None => LioConfig::default(),
        };
        Self::with_config(cfg, t_base_imu, t_base_lidar)
    }

    pub fn with_config(cfg: LioConfig, t_base_imu: Isometry3<f64>, t_base_lidar: Isometry3<f64>) -> Result<Odometry> {
        let lio = Lio::new(cfg, Extrinsics { t_base_imu, t_base_lidar }).context("starting the odometry")?;
        Ok(Odometry { lio, frames: 0, skipped: 0, poses: 0 })
    }

    /// World-frame points of the local map within `radius` of `center` (the Gaussian map's `D_real`).
    pub fn map_points_near(&self, center: &nalgebra::Point3<f64>, radius: f64) -> Vec<nalgebra::Point3<f32>> {
        self.lio.map_points_near(center, radius)
    }

    pub fn push_imu(&mut self, s: &ImuSample) {
        self.lio.push_imu(s);
    }

    /// A LiDAR frame; the pose when the filter has one.
    pub fn push_lidar(&mut self, f: &LidarFrame) -> Option<OdomPose> {
        self.frames += 1;
        match self.lio.push_lidar(f) {
            Ok(Some(o)) => {
                self.poses += 1;
                Some(OdomPose {
                    stamp: o.stamp,
                    t_odom_base: o.t_world_base,
                    v_odom: o.v_world,
                    covariance: o.pose_covariance,
                    degenerate: o.degenerate,
                    points_used: o.points_used,
                    ms: o.ms_total,
                })
            }
            Ok(None) => None,
            Err(e @ LioError::BadFrame { .. }) => {
                self.skipped += 1;
                tracing::debug!("odometry: {e}");
                None
            }
            Err(e) => {
                self.skipped += 1;
                tracing::warn!("odometry: {e}");
                None
            }
        }
    }
}

/// The `nav_msgs/Odometry` of a pose: pose in `odom`, twist in `base` (ROS convention), covariance reordered from
/// the filter's [rotation, translation] to ROS's [translation, rotation].
pub fn to_ros(p: &OdomPose) -> msgs::ros::nav_msgs::Odometry {
    let v_base = p.t_odom_base.rotation.inverse() * p.v_odom;
    let mut m = msgs::convert::odometry(
        p.stamp,
        msgs::frames::ODOM,
        msgs::frames::BASE,
        &p.t_odom_base,
        &v_base,
        &Vector3::zeros(),
    );
    for r in 0..6 {
        for c in 0..6 {
            let (rr, cc) = ((r + 3) % 6, (c + 3) % 6);
            m.pose.covariance[r * 6 + c] = p.covariance[(rr, cc)];
        }
    }
    m
}
