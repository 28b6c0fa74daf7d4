//! Camera frames as the map sees them: a pinhole camera, the RGB image rectified to it (the renderer has no
//! distortion), and the dense depth `D_real` made by projecting the odometry's local map into the camera (§3.3) with
//! a z-buffer, each point filling a small square (the local map is sparser than the pixels).

use msgs::{CameraIntrinsics, Image, ImageEncoding};
use nalgebra::{Isometry3, Point3, Vector2};
use rayon::prelude::*;

use super::GsError;

/// An undistorted pinhole camera (pixel centres at integer coordinates, optical frame z forward).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub width: usize,
    pub height: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl PinholeCamera {
    /// The pinhole part of a calibrated camera, scaled by `scale` (0.5 = half resolution).
    pub fn from_intrinsics(k: &CameraIntrinsics, scale: f64) -> PinholeCamera {
        let w = ((k.width as f64 * scale).round() as usize).max(1);
        let h = ((k.height as f64 * scale).round() as usize).max(1);
        // Pixel centres at integers: the centre of pixel 0 stays at 0 when scaling.
        let sx = w as f64 / k.width as f64;
        let sy = h as f64 / k.height as f64;
        PinholeCamera {
            width: w,
            height: h,
            fx: (k.fx * sx) as f32,
            fy: (k.fy * sy) as f32,
            cx: ((k.cx + 0.5) * sx - 0.5) as f32,
            cy: ((k.cy + 0.5) * sy - 0.5) as f32,
        }
    }

    pub fn pixels(&self) -> usize {
        self.width * self.height
    }

    /// The mean focal length (f of Eq. 24).
    pub fn focal(&self) -> f32 {
        0.5 * (self.fx + self.fy)
    }

    /// The same camera at half resolution, a pixel per 2×2 block (an odd last column or row is dropped): the
    /// coarse level of the coarse-to-fine tracking and mapping. Pixel centres stay at integers, as in
    /// [`PinholeCamera::from_intrinsics`]. A camera narrower or lower than 2 pixels is returned as it is.
    pub fn halved(&self) -> PinholeCamera {
        if self.width < 2 || self.height < 2 {
            return *self;
        }
        PinholeCamera {
            width: self.width / 2,
            height: self.height / 2,
            fx: 0.5 * self.fx,
            fy: 0.5 * self.fy,
            cx: 0.5 * (self.cx + 0.5) - 0.5,
            cy: 0.5 * (self.cy + 0.5) - 0.5,
        }
    }
}

/// One camera frame ready for tracking and mapping.
#[derive(Debug, Clone)]
pub struct Frame {
    pub stamp_ns: i64,
    /// RGB in [0, 1], interleaved, row-major, rectified to `camera`.
    pub rgb: Vec<f32>,
    /// `D_real`: metres along the optical axis, NaN where no LiDAR point falls.
    pub depth: Vec<f32>,
    pub camera: PinholeCamera,
    /// What a hole in `depth` means. `true`: no LiDAR point fell there (the local map is sparser than the pixels and
    /// its cone narrower than the image), so densification takes a depth from the neighbours. `false`: a depth camera
    /// looked and measured nothing valid there, and an invalid depth never becomes a Gaussian.
    pub fill_depth_holes: bool,
}

impl Frame {
    /// The fraction of pixels with a depth (x of Eq. 25).
    pub fn depth_density(&self) -> f32 {
        let n = self.depth.iter().filter(|d| d.is_finite()).count();
        n as f32 / self.depth.len().max(1) as f32
    }

    /// The frame through [`PinholeCamera::halved`]: each pixel's colour is the mean of its 2×2 block, its depth the
    /// mean of the block's measured depths (NaN where none is), so that a sparse `D_real` stays as dense as before
    /// rather than losing the blocks with a hole.
    pub fn halved(&self) -> Frame {
        let camera = self.camera.halved();
        if camera == self.camera {
            return self.clone();
        }
        let (w, hw, hh) = (self.camera.width, camera.width, camera.height);
        let mut rgb = vec![0f32; 3 * hw * hh];
        let mut depth = vec![f32::NAN; hw * hh];
        rgb.par_chunks_mut(3 * hw).zip(depth.par_chunks_mut(hw)).enumerate().for_each(|(y, (rgb_row, d_row))| {
            for x in 0..hw {
                let px = [
                    (2 * y) * w + 2 * x,
                    (2 * y) * w + 2 * x + 1,
                    (2 * y + 1) * w + 2 * x,
                    (2 * y + 1) * w + 2 * x + 1,
                ];
                for c in 0..3 {
                    rgb_row[3 * x + c] = 0.25 * px.iter().map(|&i| self.rgb[3 * i + c]).sum::<f32>();
                }
                let (sum, n) = px
                    .iter()
                    .map(|&i| self.depth[i])
                    .filter(|d| d.is_finite())
                    .fold((0f32, 0u32), |(s, n), d| (s + d, n + 1));
                if n > 0 {
                    d_row[x] = sum / n as f32;
                }
            }
        });
        Frame { stamp_ns: self.stamp_ns, rgb, depth, camera, fill_depth_holes: self.fill_depth_holes }
    }

    /// The RGB image as 8-bit.
    pub fn rgb8(rgb: &[f32]) -> Vec<u8> {
        rgb.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8).collect()
    }
}

/// Resamples a recorded `rgb8` (or `mono8`) image taken through `k` (with its distortion) to the pinhole camera
/// `out` (bilinear); pixels whose ray leaves the recorded image take the nearest border pixel.
pub fn rectify_rgb(img: &Image, k: &CameraIntrinsics, out: &PinholeCamera) -> Result<Vec<f32>, GsError> {
    let bpp = match img.encoding {
        ImageEncoding::Rgb8 => 3,
        ImageEncoding::Mono8 => 1,
        e => {
            return Err(GsError::Frame {
                what: format!("image at {} ns", img.stamp.nanos()),
                reason: format!("encoding {} is not rgb8 or mono8", e.ros_name()),
            });
        }
    };
    if img.width != k.width || img.height != k.height {
        return Err(GsError::Frame {
            what: format!("image at {} ns", img.stamp.nanos()),
            reason: format!("{}×{} but the camera info says {}×{}", img.width, img.height, k.width, k.height),
        });
    }
    let (iw, ih) = (img.width as usize, img.height as usize);
    if img.data.len() < iw * ih * bpp {
        return Err(GsError::Frame { what: "image".into(), reason: "fewer bytes than pixels".into() });
    }
    let get = |u: usize, v: usize, c: usize| -> f32 {
        let i = (v * iw + u) * bpp + if bpp == 3 { c } else { 0 };
        f32::from(img.data[i]) / 255.0
    };
    let mut rgb = vec![0f32; out.pixels() * 3];
    rgb.par_chunks_mut(out.width * 3).enumerate().for_each(|(v, row)| {
        for u in 0..out.width {
            let xy =
                Vector2::new((u as f64 - out.cx as f64) / out.fx as f64, (v as f64 - out.cy as f64) / out.fy as f64);
            let d = k.distort(xy);
            let su = (k.fx * d.x + k.cx).clamp(0.0, iw as f64 - 1.0);
            let sv = (k.fy * d.y + k.cy).clamp(0.0, ih as f64 - 1.0);
            let (u0, v0) = (su.floor() as usize, sv.floor() as usize);
            let (u1, v1) = ((u0 + 1).min(iw - 1), (v0 + 1).min(ih - 1));
            let (a, b) = ((su - u0 as f64) as f32, (sv - v0 as f64) as f32);
            for c in 0..3 {
                let top = get(u0, v0, c) * (1.0 - a) + get(u1, v0, c) * a;
                let bot = get(u0, v1, c) * (1.0 - a) + get(u1, v1, c) * a;
                row[3 * u + c] = top * (1.0 - b) + bot * b;
            }
        }
    });
    Ok(rgb)
}

/// `D_real`: world points projected into the camera at `t_camera_world`, nearest point per pixel, each point
/// covering a `splat`×`splat` square (front points win). NaN where nothing falls.
pub fn project_depth(
    points_world: &[Point3<f32>],
    t_camera_world: &Isometry3<f64>,
    cam: &PinholeCamera,
    splat: usize,
) -> Vec<f32> {
    let t: Isometry3<f32> = t_camera_world.cast();
    zbuffer(points_world.iter().map(|p| t * p), cam, splat)
}

/// Points in the camera's frame projected with a z-buffer: nearest point per pixel, each covering a
/// `splat`×`splat` square; NaN where nothing falls. Points nearer than the renderer's near plane are dropped.
pub(crate) fn zbuffer(
    points_camera: impl IntoIterator<Item = Point3<f32>>,
    cam: &PinholeCamera,
    splat: usize,
) -> Vec<f32> {
    let (w, h) = (cam.width, cam.height);
    let mut depth = vec![f32::INFINITY; w * h];
    let half = (splat as isize - 1) / 2;
    let extra = splat as isize - 1 - half;
    for pc in points_camera {
        if pc.z < super::render::NEAR_M {
            continue;
        }
        let u = (cam.fx * pc.x / pc.z + cam.cx).round() as isize;
        let v = (cam.fy * pc.y / pc.z + cam.cy).round() as isize;
        for vv in (v - half).max(0)..=(v + extra).min(h as isize - 1) {
            for uu in (u - half).max(0)..=(u + extra).min(w as isize - 1) {
                let i = vv as usize * w + uu as usize;
                if pc.z < depth[i] {
                    depth[i] = pc.z;
                }
            }
        }
    }
    for d in &mut depth {
        if !d.is_finite() {
            *d = f32::NAN;
        }
    }
    depth
}

/// Fills holes of a depth image from valid neighbours (mean of the 3×3 valid ones), `passes` times: where new
/// Gaussians need a depth and the LiDAR left a gap.
pub fn fill_holes(depth: &[f32], w: usize, h: usize, passes: usize) -> Vec<f32> {
    let mut cur = depth.to_vec();
    for _ in 0..passes {
        let prev = cur.clone();
        let mut changed = false;
        for v in 0..h {
            for u in 0..w {
                if prev[v * w + u].is_finite() {
                    continue;
                }
                let (mut s, mut n) = (0f32, 0);
                for vv in v.saturating_sub(1)..=(v + 1).min(h - 1) {
                    for uu in u.saturating_sub(1)..=(u + 1).min(w - 1) {
                        let d = prev[vv * w + uu];
                        if d.is_finite() {
                            s += d;
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    cur[v * w + u] = s / n as f32;
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    cur
}

/// Fills every hole of a depth image (push-pull: a pyramid of valid-pixel means, holes taken from the coarsest
/// level that has data there). New Gaussians need a depth at every pixel the map does not cover, and the LiDAR's
/// cone leaves parts of the camera image without points; their depth is then extrapolated from the nearest data.
/// All NaN stays all NaN.
pub fn fill_all(depth: &[f32], w: usize, h: usize) -> Vec<f32> {
    if w <= 1 && h <= 1 || depth.iter().all(|d| d.is_finite()) || depth.iter().all(|d| !d.is_finite()) {
        return depth.to_vec();
    }
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    let mut coarse = vec![f32::NAN; cw * ch];
    for v in 0..ch {
        for u in 0..cw {
            let (mut s, mut n) = (0f32, 0);
            for vv in 2 * v..(2 * v + 2).min(h) {
                for uu in 2 * u..(2 * u + 2).min(w) {
                    let d = depth[vv * w + uu];
                    if d.is_finite() {
                        s += d;
                        n += 1;
                    }
                }
            }
            if n > 0 {
                coarse[v * cw + u] = s / n as f32;
            }
        }
    }
    let coarse = fill_all(&coarse, cw, ch);
    (0..w * h).map(|i| if depth[i].is_finite() { depth[i] } else { coarse[(i / w / 2) * cw + (i % w) / 2] }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use msgs::Stamp;

    #[test]
    fn projected_depth_keeps_the_nearest_point() {
        let cam = PinholeCamera { width: 20, height: 10, fx: 10.0, fy: 10.0, cx: 9.5, cy: 4.5 };
        let pts = vec![Point3::new(0.05f32, 0.05, 2.0), Point3::new(0.05, 0.05, 1.0), Point3::new(0.0, 0.0, -1.0)];
        let d = project_depth(&pts, &Isometry3::identity(), &cam, 1);
        assert_eq!(d.iter().filter(|d| d.is_finite()).count(), 1);
        assert_eq!(d[5 * 20 + 10], 1.0);
        let d2 = project_depth(&pts, &Isometry3::identity(), &cam, 2);
        assert_eq!(d2.iter().filter(|d| d.is_finite()).count(), 4);
        let f = fill_holes(&d, 20, 10, 2);
        assert_eq!(f.iter().filter(|d| d.is_finite()).count(), 25);
        let all = fill_all(&d, 20, 10);
        assert!(all.iter().all(|&x| x == 1.0), "{all:?}");
        assert!(fill_all(&[f32::NAN; 6], 3, 2).iter().all(|x| x.is_nan()));
    }

    #[test]
    fn a_halved_frame_averages_its_blocks_and_sees_the_same_rays() {
        let cam = PinholeCamera { width: 5, height: 4, fx: 10.0, fy: 12.0, cx: 2.0, cy: 1.5 };
        let rgb: Vec<f32> = (0..5 * 4 * 3).map(|i| i as f32).collect();
        let mut depth = vec![f32::NAN; 20];
        depth[0] = 2.0; // block (0, 0): one depth of four
        depth[2] = 1.0; // block (1, 0): two
        depth[8] = 3.0;
        let half = Frame { stamp_ns: 7, rgb, depth, camera: cam, fill_depth_holes: true }.halved();
        assert_eq!((half.camera.width, half.camera.height, half.stamp_ns), (2, 2, 7));
        // Pixel (0, 0) of the half frame: pixels (0, 0), (1, 0), (0, 1), (1, 1) = 0, 1, 5, 6.
        assert_eq!(&half.rgb[..3], &[9.0, 10.0, 11.0]);
        assert_eq!(half.depth[0], 2.0);
        assert_eq!(half.depth[1], 2.0);
        assert!(half.depth[2].is_nan() && half.depth[3].is_nan());
        // The centre of a block (x = 0.5 at full resolution) projects to the half pixel 0.
        let c = half.camera;
        let ray = ((0.5 - cam.cx) / cam.fx, (2.5 - cam.cy) / cam.fy);
        assert!((c.fx * ray.0 + c.cx).abs() < 1e-6 && (c.fy * ray.1 + c.cy - 1.0).abs() < 1e-6);
        let tiny = PinholeCamera { width: 1, height: 4, ..cam };
        assert_eq!(tiny.halved(), tiny);
    }

    #[test]
    fn rectifying_an_undistorted_image_is_the_identity() {
        let k = CameraIntrinsics { width: 8, height: 6, fx: 8.0, fy: 8.0, cx: 3.5, cy: 2.5, distortion: [0.0; 5] };
        let data: Vec<u8> = (0..8 * 6 * 3).map(|i| (i * 5 % 256) as u8).collect();
        let img = Image::new(Stamp(0), "camera", 8, 6, ImageEncoding::Rgb8, data.clone()).expect("image");
        let cam = PinholeCamera::from_intrinsics(&k, 1.0);
        let rgb = rectify_rgb(&img, &k, &cam).expect("rectifies");
        for (a, b) in rgb.iter().zip(&data) {
            assert!((a * 255.0 - *b as f32).abs() < 1e-3);
        }
        let half = PinholeCamera::from_intrinsics(&k, 0.5);
        assert_eq!((half.width, half.height), (4, 3));
        assert!((half.cx - 1.5).abs() < 1e-6 && (half.fx - 4.0).abs() < 1e-6);
    }
}
