//! Depth from an RGB-D camera (the D435i on the robot's head, a Kinect in the public data sets): its depth image put
//! into the colour camera — registered already, or not, through the depth-to-colour extrinsic — and fused with the
//! LiDAR's `D_real` where both exist, each weighted by its noise model. An invalid depth (0, the 16-bit maximum, out of
//! the sensor's range, NaN) never becomes a depth here: it stays NaN, so it never seeds a Gaussian or enters a loss.

use msgs::CameraIntrinsics;
use nalgebra::{Isometry3, Point3, Vector2};

use super::GsError;
use super::frame::PinholeCamera;

/// A depth sensor's 1σ error along the optical axis: σ(z) = `sigma0_m` + `per_m2` · z². A stereo camera's error grows
/// with the square of range (σ_z = z² · subpixel / (focal · baseline)), as a structured-light Kinect's does
/// (Khoshelham and Elberink 2012: 1.4 mm·z² for the Kinect v1); a LiDAR's is about constant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthNoise {
    pub sigma0_m: f32,
    pub per_m2: f32,
}

impl DepthNoise {
    /// The Intel RealSense D435i at 848×480 (baseline 50 mm, depth focal 385 px at 640 wide, 0.08 px sub-pixel):
    /// what the simulator's `[depth]` models.
    pub const D435I: DepthNoise = DepthNoise { sigma0_m: 0.001, per_m2: 0.08 / (385.0 * 0.05) };
    /// The Kinect v1 (Khoshelham and Elberink 2012), 7-Scenes' and TUM RGB-D's sensor.
    pub const KINECT_V1: DepthNoise = DepthNoise { sigma0_m: 0.001, per_m2: 0.001_425 };
    /// The Livox Mid-70's range error (2 cm 1σ at 20 m, the data sheet), independent of range.
    pub const LIVOX_MID70: DepthNoise = DepthNoise { sigma0_m: 0.02, per_m2: 0.0 };

    pub fn sigma(&self, z: f32) -> f32 {
        self.sigma0_m + self.per_m2 * z * z
    }
}

/// An RGB-D camera's depth imager as the map needs it.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthSensor {
    /// The depth image's own pinhole camera (for registered depth: the colour camera).
    pub camera: PinholeCamera,
    /// Maps depth-camera points into the colour camera (identity for registered depth).
    pub t_colour_depth: Isometry3<f64>,
    /// Depths outside [min_m, max_m] are invalid.
    pub min_m: f32,
    pub max_m: f32,
    pub noise: DepthNoise,
}

impl DepthSensor {
    /// A depth image already registered to `colour` (same pixels, same geometry): realsense2_camera's
    /// `aligned_depth_to_color`, TUM RGB-D's depth, the simulator's `/camera/depth`.
    pub fn registered(colour: PinholeCamera, min_m: f32, max_m: f32, noise: DepthNoise) -> DepthSensor {
        DepthSensor { camera: colour, t_colour_depth: Isometry3::identity(), min_m, max_m, noise }
    }

    pub fn validate(&self) -> Result<(), GsError> {
        let bad = |reason: String| Err(GsError::Frame { what: "depth sensor".into(), reason });
        if !(self.min_m.is_finite() && self.min_m >= 0.0 && self.max_m.is_finite() && self.max_m > self.min_m) {
            return bad(format!("depth range [{}, {}] m is not a range", self.min_m, self.max_m));
        }
        let n = self.noise;
        if !(n.sigma0_m.is_finite() && n.sigma0_m > 0.0 && n.per_m2.is_finite() && n.per_m2 >= 0.0) {
            return bad(format!("noise σ0 {} m, {} /m must be > 0 and ≥ 0", n.sigma0_m, n.per_m2));
        }
        let c = self.camera;
        if c.width == 0 || c.height == 0 || !(c.fx > 0.0 && c.fy > 0.0) {
            return bad(format!("depth camera {}×{} fx {} fy {}", c.width, c.height, c.fx, c.fy));
        }
        Ok(())
    }

    fn valid(&self, z: f32) -> bool {
        z.is_finite() && z >= self.min_m && z <= self.max_m
    }
}

/// The depth image `depth_m` (metres along the depth camera's axis, row-major, `sensor.camera`'s size; NaN, 0 or out
/// of range = invalid) as `D_real` in the colour camera `colour` (which may be scaled): each valid pixel is
/// back-projected, moved into the colour camera and projected with a z-buffer (the nearest surface wins, as the
/// colour camera sees it). A depth pixel covers a square as wide as it is in colour pixels (at least one) and one
/// more where the cameras differ in place, so that the parallax opens no cracks; where the depth camera saw
/// nothing valid the result is NaN.
pub fn depth_into_colour(depth_m: &[f32], sensor: &DepthSensor, colour: &PinholeCamera) -> Result<Vec<f32>, GsError> {
    sensor.validate()?;
    let dc = sensor.camera;
    if depth_m.len() != dc.pixels() {
        return Err(GsError::Frame {
            what: "depth image".into(),
            reason: format!("{} values for a {}×{} depth camera", depth_m.len(), dc.width, dc.height),
        });
    }
    let identity = sensor.t_colour_depth == Isometry3::identity();
    // The same pixels (registered at the same resolution): a copy with the invalid ones NaN.
    if identity && dc == *colour {
        return Ok(depth_m.iter().map(|&z| if sensor.valid(z) { z } else { f32::NAN }).collect());
    }
    let ratio = (colour.fx / dc.fx).max(colour.fy / dc.fy);
    let splat = (ratio.ceil() as usize).max(1) + usize::from(!identity && ratio >= 0.75);
    let t: Isometry3<f32> = sensor.t_colour_depth.cast();
    let points = (0..dc.height).flat_map(|v| (0..dc.width).map(move |u| (u, v))).filter_map(|(u, v)| {
        let z = depth_m[v * dc.width + u];
        sensor.valid(z).then(|| t * Point3::new((u as f32 - dc.cx) / dc.fx * z, (v as f32 - dc.cy) / dc.fy * z, z))
    });
    Ok(super::frame::zbuffer(points, colour, splat))
}

/// A depth image registered to a colour image that has lens distortion `k` (TUM RGB-D's Freiburg 1 and 2), resampled
/// to the undistorted pinhole `out` the map renders: nearest neighbour, as depth must not be blended across an edge.
/// Rays that leave the image are NaN.
pub fn rectify_depth(depth_m: &[f32], k: &CameraIntrinsics, out: &PinholeCamera) -> Result<Vec<f32>, GsError> {
    let (iw, ih) = (k.width as usize, k.height as usize);
    if depth_m.len() != iw * ih {
        return Err(GsError::Frame {
            what: "depth image".into(),
            reason: format!("{} values for a {iw}×{ih} camera", depth_m.len()),
        });
    }
    let mut d = vec![f32::NAN; out.pixels()];
    for v in 0..out.height {
        for u in 0..out.width {
            let xy =
                Vector2::new((u as f64 - out.cx as f64) / out.fx as f64, (v as f64 - out.cy as f64) / out.fy as f64);
            let p = k.distort(xy);
            let (su, sv) = ((k.fx * p.x + k.cx).round(), (k.fy * p.y + k.cy).round());
            if su >= 0.0 && sv >= 0.0 && (su as usize) < iw && (sv as usize) < ih {
                d[v * out.width + u] = depth_m[sv as usize * iw + su as usize];
            }
        }
    }
    Ok(d)
}

/// What [`fuse_depth`] did, pixel by pixel.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FusionStats {
    /// Pixels with both depths, consistent: the inverse-variance mean.
    pub fused: usize,
    /// Pixels with both, further apart than 3σ of their difference (an occlusion edge seen from two places, a
    /// reflection): the one with the smaller σ.
    pub conflicting: usize,
    pub lidar_only: usize,
    pub camera_only: usize,
}

/// `D_real` from the LiDAR's projected depth and the camera's (both in the colour camera, NaN = none), each weighted
/// by its noise model: where both exist and agree within 3σ of their difference, the inverse-variance mean; where
/// they disagree, the more certain one; elsewhere whichever exists.
pub fn fuse_depth(
    lidar: &[f32],
    lidar_noise: DepthNoise,
    camera: &[f32],
    camera_noise: DepthNoise,
) -> (Vec<f32>, FusionStats) {
    let mut stats = FusionStats::default();
    let out = lidar
        .iter()
        .zip(camera)
        .map(|(&l, &c)| match (l.is_finite(), c.is_finite()) {
            (true, true) => {
                let (sl, sc) = (lidar_noise.sigma(l), camera_noise.sigma(c));
                let (wl, wc) = (1.0 / (sl * sl), 1.0 / (sc * sc));
                if (l - c).abs() <= 3.0 * (sl * sl + sc * sc).sqrt() {
                    stats.fused += 1;
                    (wl * l + wc * c) / (wl + wc)
                } else {
                    stats.conflicting += 1;
                    if sl <= sc { l } else { c }
                }
            }
            (true, false) => {
                stats.lidar_only += 1;
                l
            }
            (false, true) => {
                stats.camera_only += 1;
                c
            }
            (false, false) => f32::NAN,
        })
        .collect();
    (out, stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn cam(w: usize, h: usize, f: f32) -> PinholeCamera {
        PinholeCamera { width: w, height: h, fx: f, fy: f, cx: (w as f32 - 1.0) / 2.0, cy: (h as f32 - 1.0) / 2.0 }
    }

    #[test]
    fn registered_depth_keeps_valid_pixels_and_drops_invalid_ones() {
        let c = cam(4, 2, 4.0);
        let s = DepthSensor::registered(c, 0.3, 5.0, DepthNoise::D435I);
        let d = [1.0, 0.0, 65.535, f32::NAN, 0.2, 4.9, 5.1, 2.0];
        let out = depth_into_colour(&d, &s, &c).expect("registered");
        let valid: Vec<bool> = out.iter().map(|v| v.is_finite()).collect();
        assert_eq!(valid, [true, false, false, false, false, true, false, true]);
        assert_eq!((out[0], out[5], out[7]), (1.0, 4.9, 2.0));
        assert!(depth_into_colour(&d[..7], &s, &c).unwrap_err().to_string().contains("7 values for a 4×2"));
        let bad = DepthSensor { min_m: 3.0, max_m: 1.0, ..s };
        assert!(depth_into_colour(&d, &bad, &c).unwrap_err().to_string().contains("not a range"));
    }

    #[test]
    fn unregistered_depth_lands_where_the_colour_camera_sees_the_surface() {
        // A plane 2 m ahead seen by a depth camera 5 cm to the colour camera's right (x), twice as wide.
        let dc = cam(64, 48, 60.0);
        let cc = cam(32, 24, 30.0);
        let t_colour_depth = Isometry3::from_parts(Translation3::new(0.05, 0.0, 0.0), UnitQuaternion::identity());
        let s = DepthSensor { camera: dc, t_colour_depth, min_m: 0.3, max_m: 8.0, noise: DepthNoise::KINECT_V1 };
        let out = depth_into_colour(&vec![2.0; 64 * 48], &s, &cc).expect("reprojects");
        // Every colour pixel a depth pixel reaches reads 2 m; the shift is 0.05 · 30 / 2 = 0.75 px, so all but the
        // leftmost column are covered.
        for v in 0..24 {
            for u in 1..32 {
                assert_eq!(out[v * 32 + u], 2.0, "({u}, {v})");
            }
        }
        // A near box in the middle of the depth image occludes the far plane behind it.
        let mut d = vec![3.0f32; 64 * 48];
        for v in 20..28 {
            for u in 28..36 {
                d[v * 64 + u] = 1.0;
            }
        }
        let out = depth_into_colour(&d, &s, &cc).expect("reprojects");
        let centre = out[12 * 32 + 16];
        assert_eq!(centre, 1.0, "the nearer surface wins");
        assert_eq!(out[2 * 32 + 2], 3.0);
    }

    #[test]
    fn rectified_depth_without_distortion_is_the_same_image() {
        let k = CameraIntrinsics { width: 6, height: 4, fx: 6.0, fy: 6.0, cx: 2.5, cy: 1.5, distortion: [0.0; 5] };
        let d: Vec<f32> = (0..24).map(|i| 1.0 + i as f32).collect();
        let out = rectify_depth(&d, &k, &PinholeCamera::from_intrinsics(&k, 1.0)).expect("rectifies");
        assert_eq!(out, d);
        let barrel = CameraIntrinsics { distortion: [1.0, 0.0, 0.0, 0.0, 0.0], ..k };
        let out = rectify_depth(&d, &barrel, &PinholeCamera::from_intrinsics(&k, 1.0)).expect("rectifies");
        // The centre stays, the corners look outside the image.
        assert_eq!(out[6 + 2], d[6 + 2]);
        assert!(out[0].is_nan());
    }

    #[test]
    fn fusion_weights_by_noise_and_keeps_the_surer_depth_on_conflict() {
        let cam_noise = DepthNoise::D435I;
        let lidar = [1.0, 6.0, f32::NAN, 2.0, f32::NAN, 1.0];
        let camera = [1.002, 6.3, 3.0, f32::NAN, f32::NAN, 1.5];
        let (d, s) = fuse_depth(&lidar, DepthNoise::LIVOX_MID70, &camera, cam_noise);
        // At 1 m the camera (σ 5.2 mm) outweighs the LiDAR (2 cm).
        assert!(d[0] > 1.0015 && d[0] < 1.002, "{}", d[0]);
        // At 6 m the camera's σ is 15 cm: consistent with 6.0 ± 2 cm, the mean leans to the LiDAR.
        assert!(d[1] > 6.0 && d[1] < 6.01, "{}", d[1]);
        assert_eq!((d[2], d[3]), (3.0, 2.0));
        assert!(d[4].is_nan());
        // 1.0 against 1.5 is far outside 3σ: the camera is surer at 1 m.
        assert_eq!(d[5], 1.5);
        assert_eq!(s, FusionStats { fused: 2, conflicting: 1, lidar_only: 1, camera_only: 1 });
    }
}
