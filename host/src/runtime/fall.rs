//! Falls seen by the robot itself: from its IMU and its measured joints, never from simulator truth.
//!
//! [`Attitude`] is a Mahony complementary filter on SO(3) in the body (`base`) frame: the gyro integrated at IMU
//! rate, pulled towards the accelerometer's "up" with gain `accel_gain` only while the specific force is within
//! `accel_gate_g` of 1 g (a walking robot's sway, a push and the fall itself accelerate the body, and an
//! accelerometer that is not measuring gravity must not tilt the estimate). Yaw is free (nothing here observes it
//! and a fall does not need it).
//!
//! [`FallDetector`] declares a fall when any of these holds for one control tick:
//! - the tilt of the pelvis from upright exceeds `max_tilt_deg` (the simulator's own definition of a fall, so the
//!   two can be compared);
//! - the pelvis height over the lower foot, from the measured leg joints seen through the IMU attitude, is below
//!   `min_pelvis_height_m` (legs folding under the robot: an upright collapse);
//! - the specific force stays below `free_fall_g` for `free_fall_s` (dropped, or falling off a table).
//!
//! Once declared the fall stays declared: the runtime stops the gait and protects the servos (see
//! [`FallReaction`]).

use kinematics::{JointVector, RobotModel, Side};
use msgs::{ImuSample, Stamp};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

const G: f64 = 9.80665;

/// What the runtime does once a fall is detected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FallReaction {
    /// Every servo to damped mode at once (the winding shorted: the joint brakes but does not fight the impact —
    /// what protects the gears of a falling small humanoid; no goal is written afterwards, since a goal turns the
    /// torque back on).
    Damped,
    /// Fold into the tucked crouch at full joint speed (lower COM, arms in), then damped after `tuck_time_s`.
    Tuck,
    /// Keep the last targets with torque on (for a robot held in a harness).
    Hold,
}

/// `[fall]` of `config/host.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FallConfig {
    /// Fall detection on the robot's IMU (needs an IMU: the physics twin's or the robot's driver).
    pub enabled: bool,
    /// Pelvis tilt from upright that is a fall [deg].
    pub max_tilt_deg: f64,
    /// Pelvis height over the lower foot (measured legs through the IMU attitude) below which the robot has
    /// collapsed [m].
    pub min_pelvis_height_m: f64,
    /// Specific force below this (in g) ...
    pub free_fall_g: f64,
    /// ... for this long is a free fall [s].
    pub free_fall_s: f64,
    pub reaction: FallReaction,
    /// `tuck`: time to fold before the servos go damped [s].
    pub tuck_time_s: f64,
    /// Attitude filter: pull towards the accelerometer's up [rad/s per rad].
    pub accel_gain: f64,
    /// The accelerometer corrects the attitude only while |a| is within this of 1 g [g].
    pub accel_gate_g: f64,
    /// Refuse to start walking when the robot is tilted more than this [deg] (lying down, held sideways).
    pub max_start_tilt_deg: f64,
}

impl Default for FallConfig {
    fn default() -> Self {
        FallConfig {
            enabled: true,
            max_tilt_deg: 30.0,
            min_pelvis_height_m: 0.14,
            free_fall_g: 0.3,
            free_fall_s: 0.08,
            reaction: FallReaction::Damped,
            tuck_time_s: 0.3,
            accel_gain: 1.0,
            accel_gate_g: 0.15,
            max_start_tilt_deg: 15.0,
        }
    }
}

impl FallConfig {
    /// Range checks; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let check = |key: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(format!("`fall.{key}` = {v}: must be {lo}..={hi}"))
            }
        };
        check("max_tilt_deg", self.max_tilt_deg, 5.0, 90.0)?;
        check("min_pelvis_height_m", self.min_pelvis_height_m, 0.0, 1.0)?;
        check("free_fall_g", self.free_fall_g, 0.0, 0.9)?;
        check("free_fall_s", self.free_fall_s, 0.005, 1.0)?;
        check("tuck_time_s", self.tuck_time_s, 0.05, 3.0)?;
        check("accel_gain", self.accel_gain, 0.0, 20.0)?;
        check("accel_gate_g", self.accel_gate_g, 0.0, 1.0)?;
        check("max_start_tilt_deg", self.max_start_tilt_deg, 1.0, 90.0)?;
        Ok(())
    }
}

/// The body's attitude `R_world_base` (yaw free) from gyro and accelerometer.
#[derive(Debug, Clone)]
pub struct Attitude {
    q: UnitQuaternion<f64>,
    r_base_imu: UnitQuaternion<f64>,
    last: Option<Stamp>,
    initialised: bool,
    gain: f64,
    gate: f64,
}

impl Attitude {
    pub fn new(r_base_imu: UnitQuaternion<f64>, gain: f64, gate_g: f64) -> Attitude {
        Attitude { q: UnitQuaternion::identity(), r_base_imu, last: None, initialised: false, gain, gate: gate_g }
    }

    /// Whether a first accelerometer reading has set roll and pitch.
    pub fn is_initialised(&self) -> bool {
        self.initialised
    }

    /// `R_world_base`.
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        self.q
    }

    /// Angle of the body's z axis from the world's [rad].
    pub fn tilt(&self) -> f64 {
        (self.q * Vector3::z()).z.clamp(-1.0, 1.0).acos()
    }

    /// One IMU sample (stamps must increase; a repeated or older one only corrects).
    pub fn push(&mut self, s: &ImuSample) {
        let w = self.r_base_imu * s.angular_velocity;
        let a = self.r_base_imu * s.linear_acceleration;
        if !(w.iter().chain(a.iter()).all(|v| v.is_finite())) {
            return;
        }
        let an = a.norm();
        if !self.initialised {
            if an > 0.5 * G {
                // Roll and pitch from gravity (the specific force points up in the body).
                self.q = UnitQuaternion::rotation_between(&a, &Vector3::z())
                    .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
                self.initialised = true;
                self.last = Some(s.stamp);
            }
            return;
        }
        let dt = self.last.map_or(0.0, |l| s.stamp.secs_since(l)).clamp(0.0, 0.05);
        self.last = Some(self.last.map_or(s.stamp, |l| l.max(s.stamp)));
        // Trust the accelerometer only near 1 g, fading out between the gate and 1.5 times it.
        let dev = (an / G - 1.0).abs();
        let weight = if self.gate <= 0.0 {
            0.0
        } else if dev <= self.gate {
            1.0
        } else {
            (1.0 - 2.0 * (dev - self.gate) / self.gate).max(0.0)
        };
        let mut omega = w;
        if weight > 0.0 && an > 1e-6 {
            let up_measured = a / an;
            let up_estimated = self.q.inverse() * Vector3::z();
            omega += up_measured.cross(&up_estimated) * (self.gain * weight);
        }
        self.q *= UnitQuaternion::from_scaled_axis(omega * dt);
        self.q.renormalize_fast();
    }
}

/// Why a fall was declared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FallCause {
    Tilt,
    Collapse,
    FreeFall,
}

/// A detected fall, with the evidence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FallEvent {
    /// The IMU sample's stamp at which it was declared.
    #[serde(skip)]
    pub stamp: Stamp,
    pub cause: FallCause,
    pub tilt_deg: f64,
    pub pelvis_height_m: Option<f64>,
    pub accel_g: f64,
}

impl std::fmt::Display for FallEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let h = self.pelvis_height_m.map_or(String::new(), |h| format!(", pelvis {h:.3} m"));
        match self.cause {
            FallCause::Tilt => write!(f, "IMU tilt {:.1}° beyond the limit{h}", self.tilt_deg),
            FallCause::Collapse => write!(f, "legs folded: pelvis below the limit (tilt {:.1}°{h})", self.tilt_deg),
            FallCause::FreeFall => {
                write!(f, "free fall: specific force {:.2} g (tilt {:.1}°)", self.accel_g, self.tilt_deg)
            }
        }
    }
}

/// The loop's view of the body, published on `/runtime/state`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BodyState {
    pub tilt_deg: f64,
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub pelvis_height_m: Option<f64>,
    pub accel_g: f64,
    pub fallen: bool,
}

/// See the module docs.
pub struct FallDetector {
    cfg: FallConfig,
    attitude: Attitude,
    model: RobotModel,
    low_g_since: Option<Stamp>,
    last_accel_g: f64,
    pelvis_height: Option<f64>,
    fall: Option<FallEvent>,
    samples: u64,
}

impl FallDetector {
    pub fn new(cfg: &FallConfig, model: &RobotModel) -> FallDetector {
        FallDetector {
            attitude: Attitude::new(model.t_base_imu().rotation, cfg.accel_gain, cfg.accel_gate_g),
            cfg: cfg.clone(),
            model: model.clone(),
            low_g_since: None,
            last_accel_g: 1.0,
            pelvis_height: None,
            fall: None,
            samples: 0,
        }
    }

    /// IMU samples so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The attitude estimate, once initialised.
    pub fn attitude(&self) -> Option<&Attitude> {
        self.attitude.is_initialised().then_some(&self.attitude)
    }

    pub fn fall(&self) -> Option<&FallEvent> {
        self.fall.as_ref()
    }

    /// The pelvis height over the lower foot for joints `q`, seen through the current attitude.
    fn height(&self, q: &JointVector) -> f64 {
        let r = self.attitude.rotation();
        [Side::Left, Side::Right]
            .into_iter()
            .map(|s| -(r * self.model.t_base_foot(s, q).translation.vector).z)
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// One control tick: the IMU samples since the last one and the measured joints. Returns the fall when it is
    /// declared this tick.
    pub fn observe(&mut self, imu: &[ImuSample], q_meas: &JointVector) -> Option<FallEvent> {
        for s in imu {
            self.samples += 1;
            self.attitude.push(s);
            let a = (self.model.t_base_imu().rotation * s.linear_acceleration).norm() / G;
            if a.is_finite() {
                self.last_accel_g = a;
                if a < self.cfg.free_fall_g {
                    let since = *self.low_g_since.get_or_insert(s.stamp);
                    if self.fall.is_none() && s.stamp.secs_since(since) >= self.cfg.free_fall_s {
                        self.fall = Some(self.event(s.stamp, FallCause::FreeFall));
                        return self.fall.clone();
                    }
                } else {
                    self.low_g_since = None;
                }
            }
            if self.fall.is_none()
                && self.attitude.is_initialised()
                && self.attitude.tilt() > self.cfg.max_tilt_deg.to_radians()
            {
                self.fall = Some(self.event(s.stamp, FallCause::Tilt));
                return self.fall.clone();
            }
        }
        if !self.attitude.is_initialised() {
            return None;
        }
        let h = self.height(q_meas);
        self.pelvis_height = Some(h);
        if self.fall.is_none() && h < self.cfg.min_pelvis_height_m {
            let stamp = imu.last().map_or(Stamp::ZERO, |s| s.stamp);
            self.fall = Some(self.event(stamp, FallCause::Collapse));
            return self.fall.clone();
        }
        None
    }

    fn event(&self, stamp: Stamp, cause: FallCause) -> FallEvent {
        FallEvent {
            stamp,
            cause,
            tilt_deg: self.attitude.tilt().to_degrees(),
            pelvis_height_m: self.pelvis_height,
            accel_g: self.last_accel_g,
        }
    }

    /// What the loop knows of the body now.
    pub fn state(&self) -> Option<BodyState> {
        let a = self.attitude()?;
        let (roll, pitch, _) = a.rotation().euler_angles();
        Some(BodyState {
            tilt_deg: a.tilt().to_degrees(),
            roll_deg: roll.to_degrees(),
            pitch_deg: pitch.to_degrees(),
            pelvis_height_m: self.pelvis_height,
            accel_g: self.last_accel_g,
            fallen: self.fall.is_some(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t: f64, gyro: Vector3<f64>, accel: Vector3<f64>) -> ImuSample {
        ImuSample {
            stamp: Stamp::from_secs_f64(t),
            frame_id: msgs::frames::IMU.into(),
            angular_velocity: gyro,
            linear_acceleration: accel,
            orientation: None,
            gyro_variance: 0.0,
            accel_variance: 0.0,
        }
    }

    /// A body rotating about x at `rate` from upright: the IMU's gyro and the gravity it feels.
    fn tipping(rate: f64, seconds: f64) -> Vec<ImuSample> {
        (0..(seconds * 400.0) as usize)
            .map(|i| {
                let t = i as f64 / 400.0;
                let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), rate * t);
                sample(t, Vector3::new(rate, 0.0, 0.0), r.inverse() * Vector3::new(0.0, 0.0, G))
            })
            .collect()
    }

    #[test]
    fn attitude_follows_a_tip_over_and_levels_from_gravity() {
        let mut a = Attitude::new(UnitQuaternion::identity(), 1.0, 0.15);
        for s in tipping(1.0, 0.5) {
            a.push(&s);
        }
        assert!((a.tilt() - 0.5).abs() < 0.01, "tilt {} after 0.5 s at 1 rad/s", a.tilt());
        // Start 20° off with a still body: the accelerometer pulls it level (time constant 1 / gain).
        let mut a = Attitude::new(UnitQuaternion::identity(), 1.0, 0.15);
        a.push(&sample(0.0, Vector3::zeros(), Vector3::new(0.0, 0.0, G)));
        a.q = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 20f64.to_radians());
        for i in 1..4000 {
            a.push(&sample(i as f64 / 400.0, Vector3::zeros(), Vector3::new(0.0, 0.0, G)));
        }
        assert!(a.tilt().to_degrees() < 0.2, "{}", a.tilt().to_degrees());
    }

    #[test]
    fn accelerations_far_from_one_g_do_not_tilt_the_estimate() {
        let mut a = Attitude::new(UnitQuaternion::identity(), 1.0, 0.15);
        a.push(&sample(0.0, Vector3::zeros(), Vector3::new(0.0, 0.0, G)));
        // A 1 s shove of 0.8 g sideways on an upright, non-rotating body.
        for i in 1..400 {
            a.push(&sample(i as f64 / 400.0, Vector3::zeros(), Vector3::new(0.0, 0.8 * G, G)));
        }
        assert!(a.tilt().to_degrees() < 0.5, "tilted {}°", a.tilt().to_degrees());
    }

    #[test]
    fn a_tip_over_is_a_fall_when_it_passes_the_limit_and_a_free_fall_too() {
        let model = kinematics::default_model().unwrap();
        let cfg = FallConfig::default();
        let mut d = FallDetector::new(&cfg, &model);
        let q = JointVector::ZERO;
        let samples = tipping(2.0, 0.5);
        let mut when = None;
        for chunk in samples.chunks(4) {
            if let Some(f) = d.observe(chunk, &q) {
                when = Some((f.stamp.as_secs_f64(), f.cause));
            }
        }
        let (t, cause) = when.expect("a fall");
        assert_eq!(cause, FallCause::Tilt);
        let expected = 30f64.to_radians() / 2.0;
        assert!((t - expected).abs() < 0.01, "declared at {t:.3} s, tilt passed 30° at {expected:.3} s");
        assert!(d.state().unwrap().fallen);

        let mut d = FallDetector::new(&cfg, &model);
        let mut s: Vec<ImuSample> =
            (0..40).map(|i| sample(i as f64 / 400.0, Vector3::zeros(), Vector3::new(0.0, 0.0, G))).collect();
        s.extend((40..200).map(|i| sample(i as f64 / 400.0, Vector3::zeros(), Vector3::new(0.0, 0.0, 0.05 * G))));
        let f = s.chunks(4).find_map(|c| d.observe(c, &q)).expect("free fall");
        assert_eq!(f.cause, FallCause::FreeFall);
        assert!((f.stamp.as_secs_f64() - (0.1 + cfg.free_fall_s)).abs() < 0.005, "{}", f.stamp.as_secs_f64());
    }

    #[test]
    fn folded_legs_under_an_upright_body_are_a_collapse() {
        let model = kinematics::default_model().unwrap();
        // Legs folded to their stops put the pelvis ≈ 0.16 m up: a limit just above that.
        let cfg = FallConfig { min_pelvis_height_m: 0.17, ..FallConfig::default() };
        let mut d = FallDetector::new(&cfg, &model);
        let still: Vec<ImuSample> =
            (0..8).map(|i| sample(i as f64 / 400.0, Vector3::zeros(), Vector3::new(0.0, 0.0, G))).collect();
        let straight = JointVector::ZERO;
        assert!(d.observe(&still, &straight).is_none());
        let h = d.state().unwrap().pelvis_height_m.unwrap();
        assert!(h > 0.2, "straight legs put the pelvis {h:.3} m up");
        let mut folded = JointVector::ZERO;
        for (hip, knee, ankle) in [
            (kinematics::Joint::LHipPitch, kinematics::Joint::LKneePitch, kinematics::Joint::LAnklePitch),
            (kinematics::Joint::RHipPitch, kinematics::Joint::RKneePitch, kinematics::Joint::RAnklePitch),
        ] {
            folded[hip] = -1.6;
            folded[knee] = 2.3;
            folded[ankle] = -0.7;
        }
        let more: Vec<ImuSample> =
            (8..12).map(|i| sample(i as f64 / 400.0, Vector3::zeros(), Vector3::new(0.0, 0.0, G))).collect();
        let f = d.observe(&more, &folded).unwrap_or_else(|| panic!("collapse: {:?}", d.state()));
        assert_eq!(f.cause, FallCause::Collapse);
    }
}
