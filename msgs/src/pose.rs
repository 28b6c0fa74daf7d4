//! Frame names, stamped rigid transforms and trajectories (time-ordered poses with interpolation).
//!
//! Convention: `T_a_b` maps frame-b points into frame a (`p_a = T_a_b * p_b`); a [`StampedTransform`] with parent a
//! and child b holds `T_a_b`, exactly like a ROS `TransformStamped` with `header.frame_id = a`, `child_frame_id = b`.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use crate::Stamp;

/// The frame names of the robot and its world (REP 103/105).
pub mod frames {
    pub const WORLD: &str = "world";
    pub const ODOM: &str = "odom";
    pub const BASE: &str = "base";
    pub const TORSO: &str = "torso";
    pub const HEAD: &str = "head";
    /// The camera's optical frame: z forward, x right, y down.
    pub const CAMERA: &str = "camera";
    pub const LIDAR: &str = "lidar";
    pub const IMU: &str = "imu";
    pub const L_FOOT: &str = "l_foot";
    pub const R_FOOT: &str = "r_foot";
}

/// `T_parent_child` at a time.
#[derive(Debug, Clone, PartialEq)]
pub struct StampedTransform {
    pub stamp: Stamp,
    pub parent: String,
    pub child: String,
    pub transform: Isometry3<f64>,
}

/// A time-ordered sequence of poses `T_frame_child(t)`, e.g. the ground truth `T_world_base`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    pub frame: String,
    pub child: String,
    samples: Vec<(Stamp, Isometry3<f64>)>,
}

impl Trajectory {
    pub fn new(frame: impl Into<String>, child: impl Into<String>) -> Trajectory {
        Trajectory { frame: frame.into(), child: child.into(), samples: Vec::new() }
    }

    /// Appends a sample. Samples must come in increasing time; one at or before the last is ignored and `false`
    /// returned.
    pub fn push(&mut self, stamp: Stamp, pose: Isometry3<f64>) -> bool {
        if self.samples.last().is_some_and(|(t, _)| *t >= stamp) {
            return false;
        }
        self.samples.push((stamp, pose));
        true
    }

    pub fn samples(&self) -> &[(Stamp, Isometry3<f64>)] {
        &self.samples
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The pose at `t`: linear in translation, spherical-linear in rotation between the samples around it; `None`
    /// outside the sampled span.
    pub fn at(&self, t: Stamp) -> Option<Isometry3<f64>> {
        let first = self.samples.first()?;
        let last = self.samples.last()?;
        if t < first.0 || t > last.0 {
            return None;
        }
        let i = self.samples.partition_point(|(s, _)| *s <= t);
        if i == 0 {
            return Some(first.1);
        }
        let (t0, p0) = self.samples[i - 1];
        if t0 == t || i == self.samples.len() {
            return Some(p0);
        }
        let (t1, p1) = self.samples[i];
        let a = (t - t0) as f64 / (t1 - t0) as f64;
        Some(interpolate(&p0, &p1, a))
    }
}

/// `p0` for `a = 0`, `p1` for `a = 1`: translation lerp, rotation slerp.
pub fn interpolate(p0: &Isometry3<f64>, p1: &Isometry3<f64>, a: f64) -> Isometry3<f64> {
    let t = p0.translation.vector.lerp(&p1.translation.vector, a);
    let r: UnitQuaternion<f64> = p0.rotation.try_slerp(&p1.rotation, a, 1e-12).unwrap_or(p0.rotation);
    Isometry3::from_parts(Translation3::from(t), r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn interpolates_between_samples_and_refuses_outside() {
        let mut tr = Trajectory::new(frames::WORLD, frames::BASE);
        let a = Isometry3::new(Vector3::new(0.0, 0.0, 0.0), Vector3::zeros());
        let b = Isometry3::new(Vector3::new(1.0, 2.0, 0.0), Vector3::new(0.0, 0.0, 0.4));
        assert!(tr.push(Stamp(0), a));
        assert!(tr.push(Stamp(100), b));
        assert!(!tr.push(Stamp(100), b));
        let mid = tr.at(Stamp(25)).expect("inside");
        assert!((mid.translation.vector - Vector3::new(0.25, 0.5, 0.0)).norm() < 1e-12);
        assert!((mid.rotation.angle() - 0.1).abs() < 1e-12);
        assert_eq!(tr.at(Stamp(100)), Some(b));
        assert_eq!(tr.at(Stamp(101)), None);
        assert_eq!(tr.at(Stamp(-1)), None);
    }
}
