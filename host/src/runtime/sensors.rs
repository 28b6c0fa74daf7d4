//! The simulated sensors on their own thread: the IMU (400 Hz) and the Mid-70 (10 Hz) of `hil_sim::sensors`, moved
//! by the robot's pose as the loop reports it — the gait's pelvis on the scripted (kinematic) twin, or the physics.
//!
//! The sensors need the motion around each sample (the IMU differentiates it; a LiDAR frame spans 100 ms), so each
//! output waits until the pose is known two control ticks past it, and outputs leave in stamp order (an IMU sample
//! before a LiDAR frame ending at the same time) — whatever the thread timing, the sequence is the same, so the
//! odometry fed from it, and its replay from the log, are deterministic.

use std::collections::VecDeque;
use std::sync::Arc;

use anyhow::{Context, Result};
use hil_sim::sensors::{Imu, Mid70, MotionSource, Scene, SensorsConfig, World};
use kinematics::{JointVector, RobotModel};
use msgs::{ImuSample, LidarFrame, Stamp, frames};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// Where the robot is at one control tick.
#[derive(Debug, Clone)]
pub struct PoseSample {
    pub stamp: Stamp,
    pub t_world_base: Isometry3<f64>,
    pub joints: JointVector,
    /// IMU samples measured elsewhere since the last tick (the physics' IMU); the simulated one is then off.
    pub imu: Vec<ImuSample>,
}

/// What the sensors produce.
#[derive(Debug, Clone)]
pub enum SensorEvent {
    Imu(ImuSample),
    Lidar(Arc<LidarFrame>),
}

/// The pose history as a smooth function of time: Catmull-Rom through the samples' positions, slerp of attitude.
struct SampledMotion {
    start: Stamp,
    samples: VecDeque<(f64, Isometry3<f64>, JointVector)>,
}

impl SampledMotion {
    fn segment(&self, t: f64) -> (usize, f64) {
        let n = self.samples.len();
        if n < 2 {
            return (0, 0.0);
        }
        let i = self.samples.partition_point(|s| s.0 <= t).clamp(1, n - 1) - 1;
        let (t0, t1) = (self.samples[i].0, self.samples[i + 1].0);
        (i, ((t - t0) / (t1 - t0)).clamp(0.0, 1.0))
    }
}

impl MotionSource for SampledMotion {
    fn t_world_base(&self, t: f64) -> Isometry3<f64> {
        let n = self.samples.len();
        if n == 0 {
            return Isometry3::identity();
        }
        if n == 1 {
            return self.samples[0].1;
        }
        let (i, u) = self.segment(t);
        let p = |k: isize| {
            let k = k.clamp(0, n as isize - 1) as usize;
            self.samples[k].1.translation.vector
        };
        let (p0, p1, p2, p3) = (p(i as isize - 1), p(i as isize), p(i as isize + 1), p(i as isize + 2));
        let (u2, u3) = (u * u, u * u * u);
        let pos = (p1 * 2.0
            + (p2 - p0) * u
            + (p0 * 2.0 - p1 * 5.0 + p2 * 4.0 - p3) * u2
            + (p1 * 3.0 - p0 - p2 * 3.0 + p3) * u3)
            * 0.5;
        let r = self.samples[i].1.rotation.slerp(&self.samples[i + 1].1.rotation, u);
        Isometry3::from_parts(Translation3::from(pos), r)
    }

    fn joints(&self, t: f64) -> JointVector {
        if self.samples.is_empty() {
            return JointVector::ZERO;
        }
        let (i, u) = self.segment(t);
        let j = (i + 1).min(self.samples.len() - 1);
        self.samples[i].2.lerp(&self.samples[j].2, u)
    }
}

/// The simulated IMU and LiDAR.
pub struct SensorSim {
    motion: SampledMotion,
    cfg: SensorsConfig,
    imu: Imu,
    lidar: Option<Mid70>,
    world: World,
    scene: Scene,
    seed: u64,
    t_base_imu: Isometry3<f64>,
    t_base_lidar: Isometry3<f64>,
    imu_sigma: (f64, f64),
    next_imu: u64,
    next_lidar: u64,
    /// How far past a sample the pose must be known.
    lag: f64,
    /// The IMU comes with the poses (physics) instead of from the pose history.
    external_imu: bool,
    ext: VecDeque<ImuSample>,
}

impl SensorSim {
    pub fn new(
        sensors: &std::path::Path,
        world: &std::path::Path,
        model: &RobotModel,
        seed: u64,
        lidar: bool,
        dt: f64,
    ) -> Result<SensorSim> {
        let cfg = SensorsConfig::load(sensors).with_context(|| format!("sensors {}", sensors.display()))?;
        let world = World::load(world).with_context(|| format!("world {}", world.display()))?;
        let scene = Scene::new(&world);
        let imu = Imu::new(&cfg.imu, seed);
        let imu_sigma = imu.sample_sigma();
        let lidar = if lidar { Some(Mid70::new(&cfg.lidar)?) } else { None };
        Ok(SensorSim {
            motion: SampledMotion { start: Stamp::ZERO, samples: VecDeque::new() },
            cfg,
            imu,
            lidar,
            world,
            scene,
            seed,
            t_base_imu: model.t_base_imu(),
            t_base_lidar: model.t_base_lidar(),
            imu_sigma,
            next_imu: 0,
            next_lidar: 0,
            lag: 2.0 * dt,
            external_imu: false,
            ext: VecDeque::new(),
        })
    }

    /// Takes the IMU samples from the poses ([`PoseSample::imu`]) instead of simulating them.
    pub fn use_external_imu(&mut self) {
        self.external_imu = true;
    }

    /// Where a walk starting at the odom origin stands in the world: the first point of the world's loop, facing
    /// along it, so the LiDAR sees the room from where the scripted walks start.
    pub fn t_world_odom(&self) -> Isometry3<f64> {
        let p = &self.world.path;
        match (p.first(), p.get(1)) {
            (Some(a), Some(b)) => {
                let d = b - a;
                Isometry3::from_parts(
                    Translation3::new(a.x, a.y, 0.0),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), d.y.atan2(d.x)),
                )
            }
            (Some(a), None) => Isometry3::translation(a.x, a.y, 0.0),
            _ => Isometry3::identity(),
        }
    }

    fn imu_ns(&self, i: u64) -> i64 {
        (i as f64 * 1e9 / self.cfg.imu.rate_hz).round() as i64
    }

    fn lidar_ns(&self, k: u64) -> i64 {
        (k as f64 * 1e9 / self.cfg.lidar.frame_rate_hz).round() as i64
    }

    /// Adds the pose at one tick and emits every output that is now fully known, in stamp order.
    pub fn push(&mut self, s: PoseSample, out: &mut impl FnMut(SensorEvent)) {
        if self.motion.samples.is_empty() {
            self.motion.start = s.stamp;
        }
        let t = s.stamp.secs_since(self.motion.start);
        self.motion.samples.push_back((t, s.t_world_base, s.joints));
        // Two seconds of history is plenty for a 100 ms frame.
        while self.motion.samples.front().is_some_and(|f| f.0 < t - 2.0) {
            self.motion.samples.pop_front();
        }
        let known = t - self.lag;
        self.ext.extend(s.imu);
        loop {
            let lidar_end = self.lidar.as_ref().map(|_| self.lidar_ns(self.next_lidar + 1));
            if self.external_imu {
                match (self.ext.front(), lidar_end) {
                    (Some(i), e) if e.is_none_or(|e| i.stamp.secs_since(self.motion.start) <= e as f64 * 1e-9) => {
                        if let Some(i) = self.ext.pop_front() {
                            out(SensorEvent::Imu(i));
                        }
                        continue;
                    }
                    (_, None) => return,
                    _ => {}
                }
            }
            let ti = self.imu_ns(self.next_imu);
            let imu_first = !self.external_imu && lidar_end.is_none_or(|e| ti <= e);
            if imu_first {
                if ti as f64 * 1e-9 > known {
                    return;
                }
                let (gyro, accel) = self.imu.sample(&self.motion, &self.t_base_imu, ti as f64 * 1e-9);
                let sample = ImuSample {
                    stamp: self.motion.start.add_nanos(ti).add_secs(self.cfg.imu.time_offset_s),
                    frame_id: frames::IMU.into(),
                    angular_velocity: gyro,
                    linear_acceleration: accel,
                    orientation: None,
                    gyro_variance: self.imu_sigma.0 * self.imu_sigma.0,
                    accel_variance: self.imu_sigma.1 * self.imu_sigma.1,
                };
                self.next_imu += 1;
                out(SensorEvent::Imu(sample));
            } else {
                let end = lidar_end.unwrap_or(0);
                if end as f64 * 1e-9 > known {
                    return;
                }
                let Some(lidar) = &self.lidar else { return };
                let frame = lidar.scan(
                    self.next_lidar,
                    self.motion.start,
                    &self.scene,
                    &self.world,
                    &self.motion,
                    &self.t_base_lidar,
                    self.seed,
                );
                self.next_lidar += 1;
                out(SensorEvent::Lidar(Arc::new(frame)));
            }
        }
    }
}
