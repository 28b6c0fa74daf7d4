//! Closed-loop additions to the gait's open-loop targets, for a robot (or its physics twin) that can fall: gyro
//! feedback to the ankles and hips ([`Balance`]) and a velocity feed-forward of the position servos' lag
//! ([`ServoLead`]). Both are plain data in, joint offsets out: the caller reads the IMU and writes the servos.
//!
//! Gains come from `config/gait.toml` `[balance]`, tuned on `humanoid walk --sim --physics` (README): there the
//! roll-rate feedback to the ankles lets 4.5–5.5 cm steps stay up that fall open loop (it does not help against
//! pushes).

use kinematics::{Joint, JointVector};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::GaitError;
use crate::plan::Support;

/// `[balance]` of `config/gait.toml`. Every key is optional; a missing section is all zeros (feedback off), so an
/// older gait file walks open-loop as before.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BalanceConfig {
    /// Ankle-pitch correction per body pitch rate [rad per rad/s].
    pub ankle_pitch: f64,
    /// Ankle-roll correction per body roll rate [rad per rad/s].
    pub ankle_roll: f64,
    /// Hip-pitch correction per body pitch rate [rad per rad/s].
    pub hip_pitch: f64,
    /// Hip-roll correction per body roll rate [rad per rad/s].
    pub hip_roll: f64,
    /// Low-pass time constant of the gyro before the gains [s] (0: none).
    pub filter_s: f64,
    /// Corrections only on the stance leg(s): a swinging foot is left on its trajectory.
    pub stance_only: bool,
    /// Servo lag feed-forward [s]: targets are advanced by `lead_s × their rate` ([`ServoLead`]); 0 = off.
    pub servo_lead_s: f64,
}

impl Default for BalanceConfig {
    fn default() -> Self {
        BalanceConfig {
            ankle_pitch: 0.0,
            ankle_roll: 0.0,
            hip_pitch: 0.0,
            hip_roll: 0.0,
            filter_s: 0.02,
            stance_only: false,
            servo_lead_s: 0.0,
        }
    }
}

impl BalanceConfig {
    /// Range checks; the error names the key.
    pub fn validate(&self) -> Result<(), GaitError> {
        for (key, v) in [
            ("balance.ankle_pitch", self.ankle_pitch),
            ("balance.ankle_roll", self.ankle_roll),
            ("balance.hip_pitch", self.hip_pitch),
            ("balance.hip_roll", self.hip_roll),
        ] {
            if !(v.is_finite() && v.abs() <= 1.0) {
                return Err(GaitError::Invalid { key, value: v, reason: "must lie within ±1 rad per rad/s".into() });
            }
        }
        if !(self.filter_s.is_finite() && (0.0..=1.0).contains(&self.filter_s)) {
            return Err(GaitError::Invalid {
                key: "balance.filter_s",
                value: self.filter_s,
                reason: "must be 0..=1 s".into(),
            });
        }
        if !(self.servo_lead_s.is_finite() && (0.0..=0.2).contains(&self.servo_lead_s)) {
            return Err(GaitError::Invalid {
                key: "balance.servo_lead_s",
                value: self.servo_lead_s,
                reason: "must be 0..=0.2 s".into(),
            });
        }
        Ok(())
    }

    /// Any gyro gain non-zero.
    pub fn has_feedback(&self) -> bool {
        [self.ankle_pitch, self.ankle_roll, self.hip_pitch, self.hip_roll].iter().any(|g| *g != 0.0)
    }
}

/// Gyro feedback: the body rates (IMU frame ≈ pelvis: x forward, y left, z up), low-passed, times the gains, as
/// offsets on the ankle and hip pitch and roll joints.
#[derive(Debug, Clone)]
pub struct Balance {
    cfg: BalanceConfig,
    rate: Vector3<f64>,
}

impl Balance {
    pub fn new(cfg: &BalanceConfig) -> Balance {
        Balance { cfg: cfg.clone(), rate: Vector3::zeros() }
    }

    pub fn config(&self) -> &BalanceConfig {
        &self.cfg
    }

    /// The filtered body rate [rad/s] the last correction used.
    pub fn rate(&self) -> Vector3<f64> {
        self.rate
    }

    /// Forgets the filter state (after a pause in the feedback).
    pub fn reset(&mut self) {
        self.rate = Vector3::zeros();
    }

    /// One control tick: `gyro` is the mean body rate over the tick [rad/s], `dt` the tick [s], `support` the
    /// gait's support phase. Returns the joint offsets to add to the targets (zero on every other joint); a
    /// non-finite gyro reading is ignored.
    pub fn correct(&mut self, gyro: &Vector3<f64>, dt: f64, support: Support) -> JointVector {
        if gyro.iter().all(|v| v.is_finite()) && dt.is_finite() && dt > 0.0 {
            let a = dt / (self.cfg.filter_s + dt);
            self.rate += (gyro - self.rate) * a;
        }
        let (roll, pitch) = (self.rate.x, self.rate.y);
        let c = &self.cfg;
        let mut dq = JointVector::ZERO;
        let legs = [
            (Support::Left, Joint::LAnklePitch, Joint::LAnkleRoll, Joint::LHipPitch, Joint::LHipRoll),
            (Support::Right, Joint::RAnklePitch, Joint::RAnkleRoll, Joint::RHipPitch, Joint::RHipRoll),
        ];
        for (side, ankle_p, ankle_r, hip_p, hip_r) in legs {
            if c.stance_only && support != Support::Double && support != side {
                continue;
            }
            dq[ankle_p] = c.ankle_pitch * pitch;
            dq[ankle_r] = c.ankle_roll * roll;
            dq[hip_p] = c.hip_pitch * pitch;
            dq[hip_r] = c.hip_roll * roll;
        }
        dq
    }

    /// The targets `q` offset by [`Balance::correct`] for the mean of this tick's gyro readings (the IMU's samples
    /// since the last tick); `q` unchanged when there are none. The caller clamps to the joint limits.
    pub fn apply(
        &mut self,
        q: &JointVector,
        rates: impl IntoIterator<Item = Vector3<f64>>,
        dt: f64,
        support: Support,
    ) -> JointVector {
        let (sum, n) = rates.into_iter().fold((Vector3::zeros(), 0usize), |(s, n), r| (s + r, n + 1));
        if n == 0 {
            return *q;
        }
        let dq = self.correct(&(sum / n as f64), dt, support);
        let mut out = *q;
        for j in Joint::ALL {
            out[j] += dq[j];
        }
        out
    }
}

/// Feed-forward of a position servo's lag: a P-only servo with back-EMF damping `b` and stiffness `kp` trails a
/// target moving at `q̇` by about `(b/kp)·q̇` (≈ 0.035 s × q̇ for the STS3215), so the target is sent that much ahead:
/// `q + lead·(q − q_prev)/dt`.
#[derive(Debug, Clone)]
pub struct ServoLead {
    lead_s: f64,
    prev: Option<JointVector>,
}

impl ServoLead {
    pub fn new(lead_s: f64) -> ServoLead {
        ServoLead { lead_s: if lead_s.is_finite() { lead_s.max(0.0) } else { 0.0 }, prev: None }
    }

    /// The target to send for `q` this tick (`dt` [s] since the previous one); the first call passes `q` through.
    pub fn apply(&mut self, q: &JointVector, dt: f64) -> JointVector {
        let out = match self.prev {
            Some(p) if self.lead_s > 0.0 && dt > 0.0 => {
                let mut o = *q;
                for j in Joint::ALL {
                    o[j] += self.lead_s * (q[j] - p[j]) / dt;
                }
                o
            }
            _ => *q,
        };
        self.prev = Some(*q);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roll_rate_moves_ankle_roll_by_the_gain_and_stance_only_spares_the_swing_leg() {
        let cfg = BalanceConfig { ankle_roll: 0.1, filter_s: 0.0, stance_only: true, ..Default::default() };
        let mut b = Balance::new(&cfg);
        let dq = b.correct(&Vector3::new(0.5, 0.0, 0.0), 0.01, Support::Left);
        assert!((dq[Joint::LAnkleRoll] - 0.05).abs() < 1e-12);
        assert_eq!(dq[Joint::RAnkleRoll], 0.0);
        let dq = b.correct(&Vector3::new(0.5, 0.0, 0.0), 0.01, Support::Double);
        assert!((dq[Joint::RAnkleRoll] - 0.05).abs() < 1e-12);
        assert_eq!(dq[Joint::LHipPitch], 0.0);
        assert!(b.correct(&Vector3::new(f64::NAN, 0.0, 0.0), 0.01, Support::Double)[Joint::LAnkleRoll].is_finite());
    }

    #[test]
    fn filter_and_lead() {
        let cfg = BalanceConfig { ankle_pitch: 1.0, filter_s: 0.01, ..Default::default() };
        let mut b = Balance::new(&cfg);
        // One tick equal to the time constant: half way.
        let dq = b.correct(&Vector3::new(0.0, 0.2, 0.0), 0.01, Support::Double);
        assert!((dq[Joint::LAnklePitch] - 0.1).abs() < 1e-12);
        let mut lead = ServoLead::new(0.03);
        let mut q = JointVector::ZERO;
        assert_eq!(lead.apply(&q, 0.01)[Joint::LKneePitch], 0.0);
        q[Joint::LKneePitch] = 0.01; // 1 rad/s
        assert!((lead.apply(&q, 0.01)[Joint::LKneePitch] - 0.04).abs() < 1e-12);
        assert!(BalanceConfig { hip_roll: 2.0, ..Default::default() }.validate().is_err());
        assert!(BalanceConfig { servo_lead_s: -0.1, ..Default::default() }.validate().is_err());
    }
}
