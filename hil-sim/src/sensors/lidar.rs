//! The Livox Mid-70: a single beam steered by two Risley prisms, traced exactly (Snell's law at all four faces) at
//! the prisms' true speeds, so the non-repetitive rosette and its 70.4° circular field of view come out of the
//! optics, not out of a fitted curve. 100 000 points a second, each cast from the sensor pose at its own time (the
//! frame carries the motion distortion a real one has), reported along the nominal beam with range noise; the beam's
//! divergence footprint decides what it hits (edges give mixed returns); intensity is Livox reflectivity from the
//! surface's reflectance and incidence angle; returns beyond the range the target's reflectance allows are lost,
//! as is a small random share. The pattern's coverage of the field of view grows as Livox states for the Mid-70
//! (≈11 % in 0.1 s, ≈45 % in 0.5 s, ≈72 % in 1 s, counted on cells of the beam's 0.28° divergence).

use msgs::{LidarFrame, LidarPoint, Stamp};
use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use super::config::LidarConfig;
use super::motion::MotionSource;
use super::raycast::Scene;
use super::world::World;
use super::{SensorError, stream_seed};

/// Livox tag bits 0–1 = 2: "moderate-confidence noise" (spatial position).
pub const TAG_GRAZING: u8 = 0x02;

/// The Mid-70 model.
#[derive(Debug, Clone)]
pub struct Mid70 {
    cfg: LidarConfig,
    /// Prism angular speeds, rad/s, and phases, rad.
    w: [f64; 2],
    phase: [f64; 2],
    /// sin and cos of the wedge angle.
    wedge: (f64, f64),
    /// Half divergence angles, rad: horizontal, vertical.
    half_div: [f64; 2],
    points_per_frame: usize,
    point_period_ns: f64,
}

/// Refracts unit `d` at a surface with unit normal `n` (pointing back against `d`), `eta = n_from / n_to`.
fn refract(d: &Vector3<f64>, n: &Vector3<f64>, eta: f64) -> Option<Vector3<f64>> {
    let c = -n.dot(d);
    let k = 1.0 - eta * eta * (1.0 - c * c);
    (k >= 0.0).then(|| d * eta + n * (eta * c - k.sqrt()))
}

impl Mid70 {
    pub fn new(cfg: &LidarConfig) -> Result<Mid70, SensorError> {
        let rpm = std::f64::consts::TAU / 60.0;
        let points_per_frame = (cfg.points_per_second / cfg.frame_rate_hz).round() as usize;
        let m = Mid70 {
            cfg: cfg.clone(),
            w: [cfg.prism1_rpm * rpm, cfg.prism2_rpm * rpm],
            phase: [cfg.prism1_phase_deg.to_radians(), cfg.prism2_phase_deg.to_radians()],
            wedge: (cfg.wedge_deg.to_radians().sin(), cfg.wedge_deg.to_radians().cos()),
            half_div: [0.5 * cfg.divergence_deg[0].to_radians(), 0.5 * cfg.divergence_deg[1].to_radians()],
            points_per_frame,
            point_period_ns: 1e9 / cfg.points_per_second,
        };
        // Total internal reflection at some prism angle would leave holes in the pattern: refuse such optics.
        for k in 0..720 {
            let a = k as f64 * std::f64::consts::PI / 360.0;
            if m.trace(0.0, a).is_none() {
                return Err(SensorError::Config {
                    path: "sensors.toml".into(),
                    key: "lidar.wedge_deg/refractive_index".into(),
                    reason: format!(
                        "wedge {}° with index {} reflects the beam internally",
                        cfg.wedge_deg, cfg.refractive_index
                    ),
                });
            }
        }
        Ok(m)
    }

    pub fn config(&self) -> &LidarConfig {
        &self.cfg
    }

    pub fn points_per_frame(&self) -> usize {
        self.points_per_frame
    }

    /// The beam through the two prisms at prism angles `a1`, `a2` (optical axis = +z of the prism frame): each prism
    /// has a flat face across the axis and a face tilted by the wedge angle, turned to the prism's angle; the tilted
    /// faces face each other.
    fn trace(&self, a1: f64, a2: f64) -> Option<Vector3<f64>> {
        let n = self.cfg.refractive_index;
        let (sa, ca) = self.wedge;
        let flat = Vector3::new(0.0, 0.0, -1.0);
        let mut d = Vector3::z();
        d = refract(&d, &flat, 1.0 / n)?;
        let tilt1 = Vector3::new(sa * a1.cos(), sa * a1.sin(), ca);
        d = refract(&d, &-tilt1, n)?.normalize();
        let tilt2 = Vector3::new(-sa * a2.cos(), -sa * a2.sin(), ca);
        d = refract(&d, &-tilt2, 1.0 / n)?.normalize();
        d = refract(&d, &flat, n)?;
        Some(d.normalize())
    }

    /// The nominal beam direction in the LiDAR frame (x forward) at simulated time `t`, seconds.
    pub fn direction(&self, t: f64) -> Vector3<f64> {
        let a1 = self.w[0] * t + self.phase[0];
        let a2 = self.w[1] * t + self.phase[1];
        // Checked in `new`: no angle pair reflects internally (the second prism's angle relative to the first is
        // what matters, and all of them were tried).
        let d = self.trace(a1, a2).unwrap_or_else(Vector3::z);
        // Prism frame (a, b, c) with c on the optical axis -> LiDAR frame (x, y, z) = (c, a, b): a proper rotation.
        Vector3::new(d.z, d.x, d.y)
    }

    /// Frame `k`: points from simulated time `k / frame_rate` on, for the sensor mounted at `t_base_lidar` on a body
    /// moving as `motion`. `start` is the stamp of simulated t = 0.
    #[allow(clippy::too_many_arguments)]
    pub fn scan(
        &self,
        k: u64,
        start: Stamp,
        scene: &Scene,
        world: &World,
        motion: &dyn MotionSource,
        t_base_lidar: &Isometry3<f64>,
        seed: u64,
    ) -> LidarFrame {
        let frame_ns = (k as f64 * 1e9 / self.cfg.frame_rate_hz).round() as i64;
        const CHUNK: usize = 1000;
        let chunks = self.points_per_frame.div_ceil(CHUNK);
        let points: Vec<LidarPoint> = (0..chunks)
            .into_par_iter()
            .map(|c| {
                let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x004c_4944_4152, k, c as u64)); // "LIDAR"
                let lo = c * CHUNK;
                let hi = ((c + 1) * CHUNK).min(self.points_per_frame);
                (lo..hi)
                    .filter_map(|i| {
                        let offset_ns = (i as f64 * self.point_period_ns).round() as u32;
                        let t = (frame_ns + i64::from(offset_ns)) as f64 * 1e-9;
                        self.point(t, offset_ns, scene, world, motion, t_base_lidar, &mut rng)
                    })
                    .collect::<Vec<_>>()
            })
            .collect::<Vec<_>>()
            .concat();
        LidarFrame { stamp: start.add_nanos(frame_ns), frame_id: msgs::frames::LIDAR.to_string(), points }
    }

    #[allow(clippy::too_many_arguments)]
    fn point(
        &self,
        t: f64,
        offset_ns: u32,
        scene: &Scene,
        world: &World,
        motion: &dyn MotionSource,
        t_base_lidar: &Isometry3<f64>,
        rng: &mut ChaCha8Rng,
    ) -> Option<LidarPoint> {
        let cfg = &self.cfg;
        let d = self.direction(t);
        // Where in the divergence footprint this return comes from (uniform over the ellipse).
        let (r, a) = (rng.random::<f64>().sqrt(), rng.random_range(0.0..std::f64::consts::TAU));
        let across = Vector3::z().cross(&d);
        let horizontal = if across.norm() > 1e-9 { across.normalize() } else { Vector3::y() };
        let vertical = d.cross(&horizontal);
        let beam = (d + horizontal * (r * a.cos() * self.half_div[0]) + vertical * (r * a.sin() * self.half_div[1]))
            .normalize();
        let noise: f64 = StandardNormal.sample(rng);
        let inoise: f64 = StandardNormal.sample(rng);
        let (u_drop, u_range): (f64, f64) = (rng.random(), rng.random());

        let t_world_lidar = motion.t_world_base(t) * t_base_lidar;
        let origin = Point3::from(t_world_lidar.translation.vector);
        let dir = t_world_lidar.rotation * beam;
        let hit = scene.cast(&origin, &dir, cfg.max_range_m * 1.5)?;
        if hit.t < cfg.min_range_m || u_drop < cfg.dropout_probability {
            return None;
        }
        let cos_inc = hit.normal.dot(&-dir).clamp(0.0, 1.0);
        let (_, reflectance) = world.materials[hit.material].sample(hit.uv);
        let rho = f64::from(reflectance);
        // Detection range grows with the square root of the returned power (ρ cos θ); a soft edge of ±10 %.
        let echo = if rho > 1.0 { rho } else { rho * cos_inc };
        let reach = cfg.max_range_m * (echo / cfg.reference_reflectance).max(0.0).sqrt();
        if hit.t > reach * (0.9 + 0.2 * u_range) {
            return None;
        }
        let range = hit.t + cfg.range_noise_m * noise;
        if range < cfg.min_range_m {
            return None;
        }
        let p = d * range;
        // Livox reflectivity: 0–150 for diffuse 0–100 %, 151–255 for retro-reflectors.
        let refl = if rho <= 1.0 {
            150.0 * rho * cos_inc
        } else {
            150.0 + 105.0 * (rho - 1.0).min(1.0) * (0.5 + 0.5 * cos_inc)
        };
        let intensity = (refl + cfg.intensity_noise * inoise).round().clamp(0.0, 255.0) as f32;
        let tag = if cos_inc < cfg.grazing_tag_deg.to_radians().cos() { TAG_GRAZING } else { 0 };
        Some(LidarPoint { x: p.x as f32, y: p.y as f32, z: p.z as f32, intensity, tag, line: 0, offset_ns })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rosette_fills_the_70_4_degree_circle() {
        let m = Mid70::new(&LidarConfig::default()).expect("optics");
        let mut max_angle: f64 = 0.0;
        let mut centre_hits = 0;
        for i in 0..100_000 {
            let d = m.direction(i as f64 * 1e-5);
            assert!((d.norm() - 1.0).abs() < 1e-12);
            let angle = d.x.clamp(-1.0, 1.0).acos().to_degrees();
            max_angle = max_angle.max(angle);
            if angle < 3.0 {
                centre_hits += 1;
            }
        }
        assert!((max_angle - 35.2).abs() < 0.1, "half field of view {max_angle}°");
        // A rosette crosses the centre often (its petals all pass through it).
        assert!(centre_hits > 300, "{centre_hits} points within 3° of the axis");
    }

    #[test]
    fn coverage_grows_with_integration_time_as_livox_states() {
        // Livox: ≈11 % of the field of view in 0.1 s, ≈45 % in 0.5 s, ≈72 % in 1 s. Counted here on cells of 0.28°
        // (the beam's larger divergence) in the equidistant projection of the 70.4° circle.
        let m = Mid70::new(&LidarConfig::default()).expect("optics");
        let cell = 0.28;
        let half = 35.2;
        let nb = (2.0 * half / cell) as usize + 1;
        let inside: usize = (0..nb * nb)
            .filter(|k| {
                let (x, y) = (((k % nb) as f64 + 0.5) * cell - half, ((k / nb) as f64 + 0.5) * cell - half);
                x * x + y * y <= half * half
            })
            .count();
        let mut hit = vec![false; nb * nb];
        let mut i = 0usize;
        for (secs, want) in [(0.1, 0.11), (0.5, 0.45), (1.0, 0.72)] {
            while (i as f64) < secs * 1e5 {
                let d = m.direction(i as f64 * 1e-5);
                let theta = d.x.clamp(-1.0, 1.0).acos().to_degrees();
                let phi = d.z.atan2(d.y);
                let (x, y) = (theta * phi.cos() + half, theta * phi.sin() + half);
                let (ix, iy) = (((x / cell) as usize).min(nb - 1), ((y / cell) as usize).min(nb - 1));
                hit[iy * nb + ix] = true;
                i += 1;
            }
            let covered = hit.iter().filter(|h| **h).count() as f64 / inside as f64;
            assert!((covered - want).abs() < 0.03, "{secs} s: {covered:.3} of the field of view, Livox says {want}");
        }
    }

    #[test]
    fn pattern_does_not_repeat_frame_to_frame() {
        let m = Mid70::new(&LidarConfig::default()).expect("optics");
        let a: Vec<Vector3<f64>> = (0..100).map(|i| m.direction(i as f64 * 1e-5)).collect();
        let b: Vec<Vector3<f64>> = (0..100).map(|i| m.direction(0.1 + i as f64 * 1e-5)).collect();
        let same = a.iter().zip(&b).filter(|(x, y)| (*x - *y).norm() < 1e-3).count();
        assert!(same < 5, "{same} of 100 directions repeat after one frame");
    }

    struct Still;
    impl MotionSource for Still {
        fn t_world_base(&self, _t: f64) -> Isometry3<f64> {
            Isometry3::identity()
        }
        fn joints(&self, _t: f64) -> kinematics::JointVector {
            kinematics::JointVector::ZERO
        }
    }

    fn wall_at(distance: f64, reflectance: f64) -> World {
        let text = format!(
            "[world]\nname = \"w\"\n[material.m]\ncolor = [0.5, 0.5, 0.5]\nreflectance = {reflectance}\n\
             [[plane]]\npoint = [{distance}, 0.0, 0.0]\nnormal = [-1.0, 0.0, 0.0]\nmaterial = \"m\"\n\
             [motion]\npath = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]\n"
        );
        World::from_toml_str(&text, std::path::Path::new("w")).expect("valid")
    }

    #[test]
    fn returns_are_lost_beyond_the_range_the_reflectance_allows() {
        let m = Mid70::new(&LidarConfig::default()).expect("optics");
        let scan = |d: f64, r: f64| {
            let w = wall_at(d, r);
            m.scan(0, Stamp(0), &Scene::new(&w), &w, &Still, &Isometry3::identity(), 1)
        };
        // Mid-70: 90 m at 10 %, 260 m at 80 % (at normal incidence; off-axis beams see the wall obliquely).
        let near = scan(40.0, 0.1);
        assert!(near.points.len() > 9_900, "{}", near.points.len());
        let mean_range = near.points.iter().map(|p| p.position().x).sum::<f64>() / near.points.len() as f64;
        assert!((mean_range - 40.0).abs() < 0.01, "{mean_range}");
        assert!(scan(120.0, 0.1).points.is_empty(), "a 10 % wall at 120 m is out of range");
        assert!(scan(120.0, 0.8).points.len() > 9_000, "an 80 % wall at 120 m is seen");
        // Intensity: Livox reflectivity 150 ρ cos θ, so about 15 on axis for ρ = 0.1.
        let on_axis: Vec<f32> =
            near.points.iter().filter(|p| p.y.abs() < 2.0 && p.z.abs() < 2.0).map(|p| p.intensity).collect();
        let mean = on_axis.iter().sum::<f32>() / on_axis.len() as f32;
        assert!((mean - 15.0).abs() < 1.5, "{mean}");
    }

    #[test]
    fn impossible_optics_are_refused() {
        let cfg = LidarConfig { wedge_deg: 50.0, refractive_index: 2.0, ..LidarConfig::default() };
        assert!(Mid70::new(&cfg).is_err());
    }
}
