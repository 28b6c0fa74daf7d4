//! The head camera (RealSense D435i colour stream): a pinhole camera with radial-tangential distortion, rendered by
//! casting one ray (or S×S rays) a pixel into the same world the LiDAR sees. Each pixel's ray is the exact inverse
//! of the distortion model that `CameraInfo` publishes, so a world point projects where the model says. Shading is
//! Lambertian under the world's lights (no shadows), then exposure, gamma and per-pixel noise. Optional depth is
//! aligned to the colour image (same rays): z in metres with stereo-like noise σ_z ∝ z², NaN where a D435i has no
//! measurement (too near, too far, too oblique, random dropouts).

use msgs::CameraIntrinsics;
use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use super::config::{CameraConfig, DepthConfig};
use super::raycast::Scene;
use super::world::{Light, World};
use super::{SensorError, stream_seed};

const GAMMA_STEPS: usize = 4096;

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// `rgb8`, rows top to bottom.
    pub rgb: Vec<u8>,
    /// Metres along the optical axis, NaN for no measurement.
    pub depth: Option<Vec<f32>>,
}

/// The camera model and its per-pixel rays.
#[derive(Debug, Clone)]
pub struct HeadCamera {
    cfg: CameraConfig,
    depth: DepthConfig,
    intrinsics: CameraIntrinsics,
    /// Unit rays (camera frame) through pixel centres, row-major.
    centre_rays: Vec<Vector3<f64>>,
    /// S×S rays a pixel when supersampling (pixel-major), else empty.
    sub_rays: Vec<Vector3<f64>>,
}

impl HeadCamera {
    pub fn new(cfg: &CameraConfig, depth: &DepthConfig) -> Result<HeadCamera, SensorError> {
        let intrinsics = CameraIntrinsics {
            width: cfg.width,
            height: cfg.height,
            fx: cfg.fx,
            fy: cfg.fy,
            cx: cfg.cx,
            cy: cfg.cy,
            distortion: cfg.distortion,
        };
        let ray = |u: f64, v: f64| -> Result<Vector3<f64>, SensorError> {
            let xy = intrinsics.undistort(Vector2::new((u - cfg.cx) / cfg.fx, (v - cfg.cy) / cfg.fy));
            match xy {
                // A distortion that folds over (the model no longer invertible) would render garbage: refuse it.
                Some(xy) if xy.norm() < 5.0 => Ok(Vector3::new(xy.x, xy.y, 1.0).normalize()),
                _ => Err(SensorError::Config {
                    path: "sensors.toml".into(),
                    key: "camera.distortion".into(),
                    reason: format!("{:?} cannot be inverted at pixel ({u}, {v})", cfg.distortion),
                }),
            }
        };
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        let mut centre_rays = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                centre_rays.push(ray(u as f64, v as f64)?);
            }
        }
        let s = cfg.supersample as usize;
        let mut sub_rays = Vec::new();
        if s > 1 {
            sub_rays.reserve(w * h * s * s);
            for v in 0..h {
                for u in 0..w {
                    for j in 0..s {
                        for i in 0..s {
                            let du = (i as f64 + 0.5) / s as f64 - 0.5;
                            let dv = (j as f64 + 0.5) / s as f64 - 0.5;
                            sub_rays.push(ray(u as f64 + du, v as f64 + dv)?);
                        }
                    }
                }
            }
        }
        Ok(HeadCamera { cfg: cfg.clone(), depth: depth.clone(), intrinsics, centre_rays, sub_rays })
    }

    pub fn intrinsics(&self) -> &CameraIntrinsics {
        &self.intrinsics
    }

    pub fn config(&self) -> &CameraConfig {
        &self.cfg
    }

    fn shade(&self, scene: &Scene, world: &World, origin: &Point3<f64>, dir: &Vector3<f64>) -> [f32; 3] {
        let Some(hit) = scene.cast(origin, dir, 1e4) else { return world.sky };
        let (albedo, _) = world.materials[hit.material].sample(hit.uv);
        let mut light = f64::from(world.ambient);
        for l in &world.lights {
            light += match *l {
                Light::Directional { towards, intensity } => intensity * hit.normal.dot(&towards).max(0.0),
                Light::Point { position, intensity } => {
                    let to = position - hit.point;
                    let r2 = to.norm_squared().max(1e-6);
                    intensity * hit.normal.dot(&(to / r2.sqrt())).max(0.0) / r2
                }
            };
        }
        let l = (light * self.cfg.exposure) as f32;
        [albedo[0] * l, albedo[1] * l, albedo[2] * l]
    }

    /// Renders the view from `t_world_camera` (the optical frame's pose). `frame` and `seed` pick the noise.
    pub fn render(
        &self,
        scene: &Scene,
        world: &World,
        t_world_camera: &Isometry3<f64>,
        frame: u64,
        seed: u64,
        with_depth: bool,
    ) -> CameraFrame {
        let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
        let s2 = (self.cfg.supersample * self.cfg.supersample) as usize;
        let origin = Point3::from(t_world_camera.translation.vector);
        let rot = t_world_camera.rotation.to_rotation_matrix();
        // Gamma through a table: 4096 steps of linear light are finer than the 8-bit output.
        let inv_gamma = 1.0 / self.cfg.gamma;
        let gamma_lut: Vec<f32> =
            (0..GAMMA_STEPS).map(|i| ((i as f64 / (GAMMA_STEPS - 1) as f64).powf(inv_gamma) * 255.0) as f32).collect();
        let noise_dn = self.cfg.noise_dn as f32;
        let d = &self.depth;
        let min_cos = d.max_incidence_deg.to_radians().cos();
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = if with_depth { vec![f32::NAN; w * h] } else { Vec::new() };
        let depth_rows: Vec<&mut [f32]> =
            if with_depth { depth.chunks_mut(w).collect() } else { (0..h).map(|_| &mut [][..]).collect() };
        rgb.par_chunks_mut(w * 3).zip(depth_rows.into_par_iter()).enumerate().for_each(|(v, (row, drow))| {
            let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x4341_4d45_5241, frame, v as u64)); // "CAMERA"
            for u in 0..w {
                let px = v * w + u;
                let mut c = [0f32; 3];
                if s2 > 1 {
                    for k in 0..s2 {
                        let sc = self.shade(scene, world, &origin, &(rot * self.sub_rays[px * s2 + k]));
                        for i in 0..3 {
                            c[i] += sc[i] / s2 as f32;
                        }
                    }
                } else {
                    c = self.shade(scene, world, &origin, &(rot * self.centre_rays[px]));
                }
                for i in 0..3 {
                    let n: f32 = StandardNormal.sample(&mut rng);
                    let lin = (c[i].clamp(0.0, 1.0) * (GAMMA_STEPS - 1) as f32 + 0.5) as usize;
                    let val = gamma_lut[lin.min(GAMMA_STEPS - 1)] + noise_dn * n;
                    row[u * 3 + i] = (val.clamp(0.0, 255.0) + 0.5) as u8;
                }
                if with_depth {
                    let ray_c = self.centre_rays[px];
                    let dir = rot * ray_c;
                    let (n, drop): (f64, f64) = (StandardNormal.sample(&mut rng), rng.random());
                    if let Some(hit) = scene.cast(&origin, &dir, d.max_m * 2.0) {
                        let z = hit.t * ray_c.z;
                        let cos_inc = hit.normal.dot(&-dir);
                        if z >= d.min_m && z <= d.max_m && cos_inc >= min_cos && drop >= d.invalid_probability {
                            let sigma = z * z * d.subpixel / (d.focal_px * d.baseline_m);
                            drow[u] = (z + sigma * n) as f32;
                        }
                    }
                }
            }
        });
        CameraFrame { rgb, depth: with_depth.then_some(depth) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_rays_reproject_to_their_pixels() {
        let cam = HeadCamera::new(&CameraConfig::default(), &DepthConfig::default()).expect("camera");
        let c = cam.intrinsics();
        for (u, v) in [(0usize, 0usize), (639, 0), (0, 479), (639, 479), (320, 240), (17, 301)] {
            let r = cam.centre_rays[v * 640 + u];
            let px = c.project(&Point3::from(r * 2.0)).expect("in front");
            assert!((px - Vector2::new(u as f64, v as f64)).norm() < 1e-6, "({u},{v}) -> {px}");
        }
    }

    #[test]
    fn folding_distortion_is_refused() {
        let cfg = CameraConfig { distortion: [-1.5, 0.0, 0.0, 0.0, 0.0], ..CameraConfig::default() };
        assert!(HeadCamera::new(&cfg, &DepthConfig::default()).is_err());
    }
}
