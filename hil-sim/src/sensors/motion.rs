//! Where the robot is: the [`MotionSource`] the sensors sample (the pose of the pelvis in the world and the joint
//! angles, as smooth functions of time), and the scripted humanoid-like motion used until the physics walk exists:
//! walking a smoothed closed loop of the world at a set speed after standing still, with ≈2 Hz lateral sway, vertical
//! bounce at the step frequency, roll/pitch/yaw wobble, a forward lean, servo vibration, gait-like leg and arm
//! joints and head pan/tilt sweeps.

use kinematics::{Joint, JointVector, RobotModel, Side};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::SensorError;
use super::config::MotionConfig;
use super::world::World;

/// A motion the sensors can sample at any time `t` (seconds since the start of the run). Both functions must be
/// smooth (the IMU differentiates the pose twice).
pub trait MotionSource: Sync {
    /// `T_world_base(t)`.
    fn t_world_base(&self, t: f64) -> Isometry3<f64>;
    /// All 18 joint angles at `t`.
    fn joints(&self, t: f64) -> JointVector;
}

/// Finite-difference step for velocities and accelerations (the motion is analytic: small steps are exact enough).
pub const DIFF_STEP_S: f64 = 1e-4;

/// Velocity of `T_world_frame(t)`: linear velocity of the frame's origin and angular velocity, both in the world
/// frame.
pub fn velocity_world(pose: impl Fn(f64) -> Isometry3<f64>, t: f64) -> (Vector3<f64>, Vector3<f64>) {
    let h = DIFF_STEP_S;
    let a = pose(t - h);
    let b = pose(t + h);
    let v = (b.translation.vector - a.translation.vector) / (2.0 * h);
    // R(t+h) = exp([ω]×·2h) R(t-h) for world-frame ω.
    let w = (b.rotation * a.rotation.inverse()).scaled_axis() / (2.0 * h);
    (v, w)
}

/// Linear acceleration of the frame's origin in the world frame.
pub fn acceleration_world(pose: impl Fn(f64) -> Isometry3<f64>, t: f64) -> Vector3<f64> {
    let h = DIFF_STEP_S;
    let a = pose(t - h).translation.vector;
    let m = pose(t).translation.vector;
    let b = pose(t + h).translation.vector;
    (a - 2.0 * m + b) / (h * h)
}

/// A closed loop along waypoints: each edge of the polygon is cut into pieces of at most [`ClosedPath::SPACING`],
/// and the points become the control points of a uniform periodic cubic B-spline (C², no overshoot: the curve
/// follows the edges and rounds the corners inside the polygon), re-parameterised by arc length.
#[derive(Debug, Clone)]
pub struct ClosedPath {
    ctrl: Vec<Vector2<f64>>,
    /// Arc-length table: (s, u, du/ds).
    table: Vec<(f64, f64, f64)>,
    length: f64,
}

impl ClosedPath {
    /// Longest edge piece between control points, metres (about the radius of a right-angle corner).
    pub const SPACING: f64 = 0.4;

    pub fn new(points: &[Vector2<f64>]) -> ClosedPath {
        let n = points.len();
        let mut ctrl = Vec::new();
        for i in 0..n {
            let (a, b) = (points[i], points[(i + 1) % n]);
            let pieces = ((b - a).norm() / Self::SPACING).ceil().max(1.0) as usize;
            for k in 0..pieces {
                ctrl.push(a + (b - a) * (k as f64 / pieces as f64));
            }
        }
        let mut path = ClosedPath { ctrl, table: Vec::new(), length: 0.0 };
        let period = path.ctrl.len() as f64;

        // Arc length by Simpson's rule on fine steps of u.
        let steps = path.ctrl.len() * 64;
        let du = period / steps as f64;
        let mut s = 0.0;
        let speed = |u: f64| path.eval(u).1.norm();
        let mut table = Vec::with_capacity(steps + 1);
        for k in 0..=steps {
            let u = k as f64 * du;
            table.push((s, u, 1.0 / speed(u).max(1e-9)));
            if k < steps {
                s += du / 6.0 * (speed(u) + 4.0 * speed(u + 0.5 * du) + speed(u + du));
            }
        }
        path.length = s;
        path.table = table;
        path
    }

    /// Length of the loop, metres.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// Position, first and second derivative at spline parameter `u` (wrapped; one unit per control point).
    fn eval(&self, u: f64) -> (Vector2<f64>, Vector2<f64>, Vector2<f64>) {
        let n = self.ctrl.len();
        let u = u.rem_euclid(n as f64);
        let i = (u.floor() as usize).min(n - 1);
        let t = u - i as f64;
        let p = |k: isize| self.ctrl[(i as isize + k).rem_euclid(n as isize) as usize];
        let (p0, p1, p2, p3) = (p(-1), p(0), p(1), p(2));
        let (t2, t3) = (t * t, t * t * t);
        let pos = (p0 * (1.0 - t).powi(3)
            + p1 * (3.0 * t3 - 6.0 * t2 + 4.0)
            + p2 * (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0)
            + p3 * t3)
            / 6.0;
        let d = (p0 * (-3.0 * (1.0 - t).powi(2))
            + p1 * (9.0 * t2 - 12.0 * t)
            + p2 * (-9.0 * t2 + 6.0 * t + 3.0)
            + p3 * (3.0 * t2))
            / 6.0;
        let dd = p0 * (1.0 - t) + p1 * (3.0 * t - 2.0) + p2 * (-3.0 * t + 1.0) + p3 * t;
        (pos, d, dd)
    }

    /// Position and unit tangent at arc length `s` (wrapped around the loop).
    pub fn at(&self, s: f64) -> (Vector2<f64>, Vector2<f64>) {
        let s = s.rem_euclid(self.length);
        let k = self.table.partition_point(|e| e.0 <= s).saturating_sub(1).min(self.table.len() - 2);
        let (s0, u0, d0) = self.table[k];
        let (s1, u1, d1) = self.table[k + 1];
        // Cubic Hermite in s for u(s), with the exact du/ds at both ends: C¹ and very close to the true inverse.
        let hs = s1 - s0;
        let x = if hs > 0.0 { (s - s0) / hs } else { 0.0 };
        let (x2, x3) = (x * x, x * x * x);
        let u = (2.0 * x3 - 3.0 * x2 + 1.0) * u0
            + (x3 - 2.0 * x2 + x) * hs * d0
            + (-2.0 * x3 + 3.0 * x2) * u1
            + (x3 - x2) * hs * d1;
        let (p, d, _) = self.eval(u);
        (p, d.normalize())
    }
}

struct Vibration {
    freq: f64,
    /// Phase and relative weight for each of 6 axes (3 rotation, 3 translation).
    phase: [f64; 6],
    weight: [f64; 6],
}

/// The scripted walk (see the module docs).
pub struct ScriptedMotion {
    cfg: MotionConfig,
    path: ClosedPath,
    /// Pelvis height when standing in the crouch.
    base_height: f64,
    vibration: Vec<Vibration>,
    model: RobotModel,
}

fn smoothstep5(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * x * (x * (6.0 * x - 15.0) + 10.0)
}

impl ScriptedMotion {
    pub fn new(
        cfg: &MotionConfig,
        world: &World,
        model: &RobotModel,
        seed: u64,
    ) -> Result<ScriptedMotion, SensorError> {
        let path = ClosedPath::new(&world.path);
        let mut q = JointVector::ZERO;
        Self::crouch(cfg.crouch_knee_rad, &mut q);
        let foot = model.t_base_foot(Side::Left, &q);
        let base_height = -foot.translation.vector.z;
        if !(base_height.is_finite() && base_height > 0.05) {
            return Err(SensorError::Motion {
                reason: format!("pelvis height {base_height} m from the leg kinematics is not above the ground"),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4d4f_5449_4f4e); // "MOTION"
        let k = cfg.vibration_hz.len().max(1) as f64;
        let vibration = cfg
            .vibration_hz
            .iter()
            .map(|&freq| Vibration {
                freq,
                phase: std::array::from_fn(|_| rng.random_range(0.0..std::f64::consts::TAU)),
                weight: std::array::from_fn(|_| rng.random_range(0.5..1.0) / k.sqrt()),
            })
            .collect();
        Ok(ScriptedMotion { cfg: cfg.clone(), path, base_height, vibration, model: model.clone() })
    }

    fn crouch(knee: f64, q: &mut JointVector) {
        for (hip, kn, ankle) in [
            (Joint::LHipPitch, Joint::LKneePitch, Joint::LAnklePitch),
            (Joint::RHipPitch, Joint::RKneePitch, Joint::RAnklePitch),
        ] {
            q[hip] = -0.5 * knee;
            q[kn] = knee;
            q[ankle] = -0.5 * knee;
        }
    }

    /// The loop the robot walks.
    pub fn path(&self) -> &ClosedPath {
        &self.path
    }

    /// Pelvis height above the floor when standing.
    pub fn base_height(&self) -> f64 {
        self.base_height
    }

    /// Gait envelope 0 (standing) .. 1 (walking at full speed).
    pub fn gait(&self, t: f64) -> f64 {
        smoothstep5((t - self.cfg.still_s) / self.cfg.ramp_s)
    }

    /// Distance walked along the loop at `t`: the integral of `speed · gait(t)`.
    pub fn distance(&self, t: f64) -> f64 {
        let tau = (t - self.cfg.still_s) / self.cfg.ramp_s;
        let (v, r) = (self.cfg.speed, self.cfg.ramp_s);
        if tau <= 0.0 {
            0.0
        } else if tau < 1.0 {
            v * r * tau.powi(4) * (tau * (tau - 3.0) + 2.5)
        } else {
            v * r * 0.5 + v * (t - self.cfg.still_s - r)
        }
    }

    fn gait_phase(&self, t: f64) -> f64 {
        std::f64::consts::TAU * self.cfg.sway_hz * (t - self.cfg.still_s).max(0.0)
    }

    /// Head pan and tilt at `t` (within the joints' limits).
    pub fn head(&self, t: f64) -> (f64, f64) {
        let c = &self.cfg;
        let tau = std::f64::consts::TAU;
        let pan = c.head_pan_rad * (tau * t / c.head_pan_period_s).sin();
        let tilt = c.head_tilt_offset_rad + c.head_tilt_rad * (tau * t / c.head_tilt_period_s + 0.7).sin();
        let jp = self.model.joint(Joint::HeadPan);
        let jt = self.model.joint(Joint::HeadTilt);
        (pan.clamp(jp.lower, jp.upper), tilt.clamp(jt.lower, jt.upper))
    }
}

impl MotionSource for ScriptedMotion {
    fn t_world_base(&self, t: f64) -> Isometry3<f64> {
        let c = &self.cfg;
        let g = self.gait(t);
        let phi = self.gait_phase(t);
        let (p, tangent) = self.path.at(self.distance(t));
        let normal = Vector2::new(-tangent.y, tangent.x);
        let heading = tangent.y.atan2(tangent.x);

        let lateral = c.sway_m * g * phi.sin();
        let mut pos = Vector3::new(p.x + normal.x * lateral, p.y + normal.y * lateral, self.base_height);
        pos.z += c.bounce_m * g * -(2.0 * phi).cos();
        let mut roll = c.roll_rad * g * phi.sin();
        let mut pitch = c.lean_rad * g + c.pitch_rad * g * (2.0 * phi + 0.5).sin();
        let mut yaw = heading + c.yaw_rad * g * (phi + 0.3).sin();

        // Servo vibration: always there while the servos hold, stronger when walking.
        let vib_scale = 0.3 + 0.7 * g;
        let tau = std::f64::consts::TAU;
        let mut dpos = Vector3::zeros();
        for v in &self.vibration {
            let s = |axis: usize| v.weight[axis] * (tau * v.freq * t + v.phase[axis]).sin();
            roll += c.vibration_rad * vib_scale * s(0);
            pitch += c.vibration_rad * vib_scale * s(1);
            yaw += c.vibration_rad * vib_scale * s(2);
            dpos += Vector3::new(s(3), s(4), s(5)) * (c.vibration_m * vib_scale);
        }
        pos += dpos;
        Isometry3::from_parts(Translation3::from(pos), UnitQuaternion::from_euler_angles(roll, pitch, yaw))
    }

    fn joints(&self, t: f64) -> JointVector {
        let c = &self.cfg;
        let g = self.gait(t);
        let phi = self.gait_phase(t);
        let mut q = JointVector::ZERO;
        Self::crouch(c.crouch_knee_rad, &mut q);
        // Legs: each swings (forward, knee lifted) in its half of the sway cycle; feet kept flat.
        for (side, offset) in [(Side::Left, 0.0), (Side::Right, std::f64::consts::PI)] {
            let [hip_roll, hip_pitch, knee, ankle_pitch, ankle_roll] = match side {
                Side::Left => {
                    [Joint::LHipRoll, Joint::LHipPitch, Joint::LKneePitch, Joint::LAnklePitch, Joint::LAnkleRoll]
                }
                Side::Right => {
                    [Joint::RHipRoll, Joint::RHipPitch, Joint::RKneePitch, Joint::RAnklePitch, Joint::RAnkleRoll]
                }
            };
            let s = (phi + offset).sin();
            q[hip_pitch] += -0.22 * g * s;
            q[knee] += 0.35 * g * s.max(0.0);
            q[ankle_pitch] = -(q[hip_pitch] + q[knee]);
            q[hip_roll] = 0.04 * g * phi.sin();
            q[ankle_roll] = -q[hip_roll];
        }
        // Arms swing against the legs.
        q[Joint::LShoulderPitch] = 0.25 * g * phi.sin();
        q[Joint::RShoulderPitch] = -0.25 * g * phi.sin();
        q[Joint::LShoulderRoll] = 0.15;
        q[Joint::RShoulderRoll] = -0.15;
        q[Joint::LElbow] = -0.4;
        q[Joint::RElbow] = -0.4;
        let (pan, tilt) = self.head(t);
        q[Joint::HeadPan] = pan;
        q[Joint::HeadTilt] = tilt;
        self.model.clamp_to_limits(&q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_is_closed_smooth_and_arc_length_parameterised() {
        let pts = [Vector2::new(0.0, 0.0), Vector2::new(3.0, 0.0), Vector2::new(3.0, 2.0), Vector2::new(0.0, 2.0)];
        let path = ClosedPath::new(&pts);
        assert!(path.length() > 8.5 && path.length() < 10.0, "{}", path.length());
        // Starts near the first waypoint, closes on itself, and stays inside the polygon (no overshoot).
        let (a, _) = path.at(0.0);
        let (b, _) = path.at(path.length());
        assert!((a - b).norm() < 1e-9 && a.norm() < 0.1, "{a}");
        for k in 0..500 {
            let (p, _) = path.at(k as f64 * path.length() / 500.0);
            assert!(p.x > -1e-9 && p.x < 3.0 + 1e-9 && p.y > -1e-9 && p.y < 2.0 + 1e-9, "{p} outside the rectangle");
        }
        // Unit speed in s: successive points 1 cm apart in s are 1 cm apart in space.
        for k in 0..1000 {
            let s = k as f64 * 0.0107;
            let d = (path.at(s + 0.01).0 - path.at(s).0).norm();
            assert!((d - 0.01).abs() < 2e-5, "at s={s}: {d}");
        }
    }

    #[test]
    fn velocity_of_a_known_motion() {
        let pose = |t: f64| {
            Isometry3::from_parts(
                Translation3::new(t * t, 2.0 * t, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5 * t),
            )
        };
        let (v, w) = velocity_world(pose, 1.0);
        assert!((v - Vector3::new(2.0, 2.0, 0.0)).norm() < 1e-6);
        assert!((w - Vector3::new(0.0, 0.0, 0.5)).norm() < 1e-9);
        assert!((acceleration_world(pose, 1.0) - Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-4);
    }
}
