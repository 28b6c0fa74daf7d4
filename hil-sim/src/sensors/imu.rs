//! The IMU: true angular velocity and specific force of the IMU frame (from the motion, differentiated), plus white
//! noise and bias random walks with the continuous-time densities Kalibr and FAST-LIO use (discrete σ = density ·
//! √rate for the noise, density · √dt a step for the walk), and random turn-on biases.

use nalgebra::{Isometry3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::config::ImuConfig;
use super::motion::{MotionSource, acceleration_world, velocity_world};

/// True (noise-free) gyro and accelerometer readings of an IMU mounted at `t_base_imu` at time `t`:
/// angular velocity in the IMU frame, and specific force `R_world_imuᵀ (a − g)` (reads +g up at rest).
pub fn imu_truth(
    motion: &dyn MotionSource,
    t_base_imu: &Isometry3<f64>,
    t: f64,
    gravity: f64,
) -> (Vector3<f64>, Vector3<f64>) {
    let pose = |s: f64| motion.t_world_base(s) * t_base_imu;
    let r = pose(t).rotation;
    let (_, w_world) = velocity_world(pose, t);
    let a_world = acceleration_world(pose, t);
    let f_world = a_world + Vector3::new(0.0, 0.0, gravity);
    (r.inverse() * w_world, r.inverse() * f_world)
}

/// A noisy IMU. Each call to [`Imu::sample`] is one sample period later: call it at the configured rate.
#[derive(Debug, Clone)]
pub struct Imu {
    cfg: ImuConfig,
    rng: ChaCha8Rng,
    gyro_bias: Vector3<f64>,
    accel_bias: Vector3<f64>,
}

fn normal3(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(StandardNormal.sample(rng), StandardNormal.sample(rng), StandardNormal.sample(rng))
}

impl Imu {
    pub fn new(cfg: &ImuConfig, seed: u64) -> Imu {
        let mut rng = ChaCha8Rng::seed_from_u64(super::stream_seed(seed, 0x0049_4d55, 0, 0)); // "IMU"
        let gyro_bias = normal3(&mut rng) * cfg.gyro_bias_initial;
        let accel_bias = normal3(&mut rng) * cfg.accel_bias_initial;
        Imu { cfg: cfg.clone(), rng, gyro_bias, accel_bias }
    }

    /// The current biases (gyro rad/s, accelerometer m/s²): ground truth for estimators.
    pub fn biases(&self) -> (Vector3<f64>, Vector3<f64>) {
        (self.gyro_bias, self.accel_bias)
    }

    /// Discrete per-sample noise σ (gyro, accel).
    pub fn sample_sigma(&self) -> (f64, f64) {
        let sr = self.cfg.rate_hz.sqrt();
        (self.cfg.gyro_noise_density * sr, self.cfg.accel_noise_density * sr)
    }

    /// The reading at `t` (gyro rad/s, accelerometer m/s²); advances the bias walks by one period.
    pub fn sample(
        &mut self,
        motion: &dyn MotionSource,
        t_base_imu: &Isometry3<f64>,
        t: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let (w, f) = imu_truth(motion, t_base_imu, t, self.cfg.gravity);
        let (sg, sa) = self.sample_sigma();
        let gyro = w + self.gyro_bias + normal3(&mut self.rng) * sg;
        let accel = f + self.accel_bias + normal3(&mut self.rng) * sa;
        let sdt = (1.0 / self.cfg.rate_hz).sqrt();
        self.gyro_bias += normal3(&mut self.rng) * (self.cfg.gyro_bias_random_walk * sdt);
        self.accel_bias += normal3(&mut self.rng) * (self.cfg.accel_bias_random_walk * sdt);
        (gyro, accel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kinematics::JointVector;
    use nalgebra::{Translation3, UnitQuaternion};

    struct Spin;
    impl MotionSource for Spin {
        fn t_world_base(&self, t: f64) -> Isometry3<f64> {
            // Turning about z at 1 rad/s on the spot, tilted 0.1 rad about x.
            Isometry3::from_parts(
                Translation3::new(0.0, 0.0, 0.3),
                UnitQuaternion::from_euler_angles(0.0, 0.0, t) * UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0),
            )
        }
        fn joints(&self, _t: f64) -> JointVector {
            JointVector::ZERO
        }
    }

    #[test]
    fn truth_has_centripetal_acceleration_and_gravity() {
        let r = 0.2;
        let mount = Isometry3::translation(r, 0.0, 0.0);
        let (w, f) = imu_truth(&Spin, &mount, 0.7, 9.81);
        // Angular velocity: world z seen in the tilted IMU frame.
        let tilt = UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0);
        assert!((w - tilt.inverse() * Vector3::z()).norm() < 1e-8, "{w}");
        // Specific force: gravity up plus the centripetal ω² r towards the axis.
        let pose = Spin.t_world_base(0.7) * mount;
        let to_axis = -(pose.translation.vector - Vector3::new(0.0, 0.0, 0.3)).normalize();
        let want = pose.rotation.inverse() * (to_axis * r + Vector3::new(0.0, 0.0, 9.81));
        assert!((f - want).norm() < 1e-5, "{f} vs {want}");
    }

    #[test]
    fn noise_has_the_configured_spread() {
        let cfg = ImuConfig { gyro_bias_random_walk: 0.0, accel_bias_random_walk: 0.0, ..ImuConfig::default() };
        let mut imu = Imu::new(&cfg, 3);
        let (bg, _) = imu.biases();
        let n = 4000;
        let mut sum2 = 0.0;
        for k in 0..n {
            let (g, _) = imu.sample(&Spin, &Isometry3::identity(), k as f64 / 400.0);
            let (w, _) = imu_truth(&Spin, &Isometry3::identity(), k as f64 / 400.0, 9.81);
            sum2 += (g - w - bg).norm_squared() / 3.0;
        }
        let sigma = (sum2 / n as f64).sqrt();
        let (want, _) = imu.sample_sigma();
        assert!((sigma / want - 1.0).abs() < 0.05, "σ {sigma} vs {want}");
    }
}
