//! The dense cloud the features come from: several LiDAR frames accumulated in the LiDAR frame of a reference time.
//! A static sensor's frames are simply concatenated (a Mid-70's rosette fills its field of view over seconds); a
//! moving sensor's frames need their poses (from the odometry), given by the caller.

use msgs::LidarFrame;
use nalgebra::{Isometry3, Point3};

/// One point: position in the LiDAR frame, metres, intensity (Livox reflectivity or the file's value) and the
/// laser (ring) that measured it, [`NO_RING`] when the source does not say.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CloudPoint {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub intensity: f32,
    pub ring: u16,
}

/// The ring of a point whose source gives none (a Livox rosette, a file without a `ring`/`line` field).
pub const NO_RING: u16 = u16::MAX;

impl Default for CloudPoint {
    fn default() -> Self {
        CloudPoint { x: 0.0, y: 0.0, z: 0.0, intensity: 0.0, ring: NO_RING }
    }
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
        self.push_with_ring(x, y, z, intensity, NO_RING);
    }

    /// [`Cloud::push_checked`] with the point's laser index.
    pub fn push_with_ring(&mut self, x: f64, y: f64, z: f64, intensity: f64, ring: u16) {
        if x.is_finite() && y.is_finite() && z.is_finite() {
            let intensity = if intensity.is_finite() { intensity as f32 } else { 0.0 };
            self.points.push(CloudPoint { x: x as f32, y: y as f32, z: z as f32, intensity, ring });
        }
    }

    /// Whether every point carries its laser index.
    pub fn has_rings(&self) -> bool {
        !self.points.is_empty() && self.points.iter().all(|p| p.ring != NO_RING)
    }

    /// The factor that brings the intensities to the 0–255 scale the thresholds are in (`[rings]`, `[dense]`,
    /// `[intensity]`), whatever the source's unit: KITTI's reflectance is 0–1, Livox's reflectivity and most
    /// PCDs 0–255, some drivers 0–65535. Read from the 99th percentile, so a few saturated returns do not decide.
    pub fn intensity_unit(&self) -> IntensityUnit {
        let mut v: Vec<f32> = self.points.iter().map(|p| p.intensity).filter(|i| i.is_finite()).collect();
        if v.is_empty() {
            return IntensityUnit::Byte;
        }
        let k = (v.len() * 99 / 100).min(v.len() - 1);
        let (_, p99, _) = v.select_nth_unstable_by(k, f32::total_cmp);
        let p99 = *p99;
        if p99 <= 1.0 {
            IntensityUnit::Unit
        } else if p99 <= 255.0 {
            IntensityUnit::Byte
        } else {
            IntensityUnit::Other { p99 }
        }
    }

    /// The cloud with its intensities on the 0–255 scale (see [`Cloud::intensity_unit`]) and the unit it found.
    pub fn normalised(&self) -> (Cloud, IntensityUnit) {
        let unit = self.intensity_unit();
        let k = unit.scale();
        let mut c = self.clone();
        if k != 1.0 {
            for p in &mut c.points {
                p.intensity = (p.intensity * k).clamp(0.0, 255.0);
            }
        }
        (c, unit)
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

/// The unit a cloud's intensities were found in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IntensityUnit {
    /// 0–1 (KITTI's reflectance): scaled by 255.
    Unit,
    /// 0–255 (Livox reflectivity, most PCDs): as it is.
    Byte,
    /// Larger (a 16-bit driver): its 99th percentile becomes 255.
    Other { p99: f32 },
}

impl IntensityUnit {
    pub fn scale(&self) -> f32 {
        match self {
            IntensityUnit::Unit => 255.0,
            IntensityUnit::Byte => 1.0,
            IntensityUnit::Other { p99 } => 255.0 / p99,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            IntensityUnit::Unit => "0-1",
            IntensityUnit::Byte => "0-255",
            IntensityUnit::Other { .. } => "other (99th percentile = 255)",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intensities_are_brought_to_the_byte_scale_whatever_their_unit() {
        let cloud = |scale: f64| {
            let mut c = Cloud::default();
            for i in 0..1000 {
                c.push_checked(1.0, 0.0, 0.0, (i % 100) as f64 / 99.0 * scale);
            }
            c
        };
        for (scale, unit) in [(1.0, "0-1"), (255.0, "0-255"), (65535.0, "other (99th percentile = 255)")] {
            let (n, u) = cloud(scale).normalised();
            assert_eq!(u.name(), unit);
            let max = n.points.iter().map(|p| p.intensity).fold(0f32, f32::max);
            assert!((max - 255.0).abs() < 0.5, "{unit}: max {max}");
        }
    }
}
