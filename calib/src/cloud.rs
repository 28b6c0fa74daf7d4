//! The dense cloud the features come from: several LiDAR frames accumulated in the LiDAR frame of a reference time.
//! A static sensor's frames are simply concatenated (a Mid-70's rosette fills its field of view over seconds); a
//! moving sensor's frames need their poses (from the odometry), given by the caller.

use msgs::LidarFrame;
use nalgebra::{Isometry3, Point3};

/// One point: position in the LiDAR frame, metres, and intensity (Livox reflectivity or the file's value).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CloudPoint {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub intensity: f32,
}

impl CloudPoint {
    pub fn p(&self) -> Point3<f64> {
        Point3::new(f64::from(self.x), f64::from(self.y), f64::from(self.z))
    }
}

/// A point cloud in the LiDAR frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Cloud {
    pub points: Vec<CloudPoint>,
}

impl Cloud {
    /// Adds a point when all coordinates are finite (NaN intensity becomes 0).
    pub fn push_checked(&mut self, x: f64, y: f64, z: f64, intensity: f64) {
        if x.is_finite() && y.is_finite() && z.is_finite() {
            let intensity = if intensity.is_finite() { intensity as f32 } else { 0.0 };
            self.points.push(CloudPoint { x: x as f32, y: y as f32, z: z as f32, intensity });
        }
    }

    /// Concatenates the frames of a static sensor.
    pub fn from_static_frames(frames: &[LidarFrame]) -> Cloud {
        Cloud::from_frames(frames, None)
    }

    /// Accumulates frames into the LiDAR frame of the first one. `t_ref_frame[i]` maps frame `i`'s points into the
    /// reference LiDAR frame (for a moving sensor: `T_world_lidar(t0)⁻¹ · T_world_lidar(t_i)` from the odometry);
    /// `None` = static sensor.
    pub fn from_frames(frames: &[LidarFrame], t_ref_frame: Option<&[Isometry3<f64>]>) -> Cloud {
        let mut c = Cloud::default();
        c.points.reserve(frames.iter().map(|f| f.points.len()).sum());
        for (i, f) in frames.iter().enumerate() {
            let t = t_ref_frame.and_then(|t| t.get(i)).copied().unwrap_or_else(Isometry3::identity);
            for p in &f.points {
                let q = t * p.position();
                c.push_checked(q.x, q.y, q.z, f64::from(p.intensity));
            }
        }
        c
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}
