//! Servo steps ↔ joint angles: `steps = zero_offset + sign · q · steps_per_turn / 2π` (4096 steps a turn for the
//! STS3215). Positions on the wire are `0..steps_per_turn`; a reading is unwrapped around the zero offset so that
//! offsets near either end of the encoder still give angles near 0.

use crate::error::KinematicsError;
use crate::joints::{Joint, JointVector, NUM_JOINTS};
use crate::model::RobotModel;

impl RobotModel {
    /// Radians per servo step (2π / steps_per_turn).
    pub fn rad_per_step(&self) -> f64 {
        std::f64::consts::TAU / self.steps_per_turn() as f64
    }

    /// The servo position that commands angle `q` on `joint`, rounded to the nearest step. `q` must lie within the
    /// joint's limits, give or take half a step (so a reading at a limit can be sent back); a command further out is
    /// refused, not clamped.
    pub fn angle_to_steps(&self, joint: Joint, q: f64) -> Result<u16, KinematicsError> {
        let info = self.joint(joint);
        if !q.is_finite() {
            return Err(KinematicsError::NotFinite { what: joint.name().into(), value: q });
        }
        let half = 0.5 * self.rad_per_step();
        if q < info.lower - half || q > info.upper + half {
            return Err(KinematicsError::JointLimit {
                joint: joint.name(),
                value: q,
                lower: info.lower,
                upper: info.upper,
            });
        }
        let s = (info.zero_offset as f64 + info.sign * q / self.rad_per_step()).round() as i64;
        // Limits were checked against the servo range at load; keep the guard for a model built otherwise.
        if s < 0 || s >= self.steps_per_turn() as i64 {
            return Err(KinematicsError::StepsOutOfRange {
                joint: joint.name(),
                steps: s,
                steps_per_turn: self.steps_per_turn(),
            });
        }
        Ok(s as u16)
    }

    /// The joint angle a servo position reads as. Positions past `steps_per_turn` are refused.
    pub fn steps_to_angle(&self, joint: Joint, steps: u16) -> Result<f64, KinematicsError> {
        let info = self.joint(joint);
        let n = self.steps_per_turn() as i64;
        if steps as i64 >= n {
            return Err(KinematicsError::StepsOutOfRange {
                joint: joint.name(),
                steps: steps as i64,
                steps_per_turn: self.steps_per_turn(),
            });
        }
        // Unwrap into [-n/2, n/2) around the zero offset.
        let d = (steps as i64 - info.zero_offset as i64 + n / 2).rem_euclid(n) - n / 2;
        Ok(info.sign * d as f64 * self.rad_per_step())
    }

    /// Servo positions for a whole joint vector, in canonical order (index k is servo `joint(k).servo_id`).
    pub fn angles_to_steps(&self, q: &JointVector) -> Result<[u16; NUM_JOINTS], KinematicsError> {
        let mut out = [0u16; NUM_JOINTS];
        for j in Joint::ALL {
            out[j.index()] = self.angle_to_steps(j, q[j])?;
        }
        Ok(out)
    }

    /// Joint angles from servo positions in canonical order.
    pub fn steps_to_angles(&self, steps: &[u16; NUM_JOINTS]) -> Result<JointVector, KinematicsError> {
        let mut q = JointVector::ZERO;
        for j in Joint::ALL {
            q[j] = self.steps_to_angle(j, steps[j.index()])?;
        }
        Ok(q)
    }

    /// The joint driven by servo `id`, if any.
    pub fn joint_by_servo_id(&self, id: u8) -> Option<Joint> {
        self.joints().iter().find(|j| j.servo_id == id).map(|j| j.joint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::default_model;

    #[test]
    fn steps_follow_sign_and_zero_offset() {
        let m = default_model().unwrap();
        // l_hip_pitch: sign +1, zero 2051; r_hip_pitch: sign -1, zero 2046.
        assert_eq!(m.angle_to_steps(Joint::LHipPitch, 0.0).unwrap(), 2051);
        assert_eq!(m.angle_to_steps(Joint::RHipPitch, 0.0).unwrap(), 2046);
        let quarter = std::f64::consts::FRAC_PI_4; // 512 steps
        assert_eq!(m.angle_to_steps(Joint::LHipPitch, -quarter).unwrap(), 2051 - 512);
        assert_eq!(m.angle_to_steps(Joint::RHipPitch, -quarter).unwrap(), 2046 + 512);
        assert_eq!(m.steps_to_angle(Joint::RHipPitch, 2046 + 512).unwrap(), -quarter);
        assert_eq!(m.steps_to_angle(Joint::LHipPitch, 2051 - 512).unwrap(), -quarter);
        assert!((m.rad_per_step() - std::f64::consts::TAU / 4096.0).abs() < 1e-18);
    }

    #[test]
    fn round_trip_within_half_a_step() {
        let m = default_model().unwrap();
        for j in Joint::ALL {
            let info = m.joint(j).clone();
            for k in 0..=50 {
                let q = info.lower + (info.upper - info.lower) * k as f64 / 50.0;
                let s = m.angle_to_steps(j, q).unwrap();
                let back = m.steps_to_angle(j, s).unwrap();
                assert!((back - q).abs() <= 0.5 * m.rad_per_step() + 1e-15, "{j}: {q} -> {s} -> {back}");
                // And steps -> angle -> steps is exact.
                assert_eq!(m.angle_to_steps(j, back).unwrap(), s);
            }
        }
    }

    #[test]
    fn refuses_out_of_range_commands_and_readings() {
        let m = default_model().unwrap();
        assert!(matches!(
            m.angle_to_steps(Joint::LKneePitch, -0.001),
            Err(KinematicsError::JointLimit { joint: "l_knee_pitch", .. })
        ));
        assert!(matches!(m.angle_to_steps(Joint::LKneePitch, f64::NAN), Err(KinematicsError::NotFinite { .. })));
        assert!(matches!(
            m.steps_to_angle(Joint::HeadPan, 4096),
            Err(KinematicsError::StepsOutOfRange { steps: 4096, .. })
        ));
        let q = m.steps_to_angles(&[2048; NUM_JOINTS]).unwrap();
        let s = m.angles_to_steps(&m.clamp_to_limits(&q)).unwrap();
        assert_eq!(m.joint_by_servo_id(18), Some(Joint::HeadTilt));
        assert_eq!(m.joint_by_servo_id(19), None);
        assert_eq!(s.len(), NUM_JOINTS);
    }

    #[test]
    fn readings_unwrap_around_the_zero_offset() {
        // A zero offset near the encoder's end: a reading just past the wrap is a small positive angle.
        let toml = crate::DEFAULT_MODEL_TOML.replacen(
            "servo_id = 17\nsign = 1\nzero_offset = 2048",
            "servo_id = 17\nsign = 1\nzero_offset = 4090",
            1,
        );
        let toml = toml.replacen(
            "lower = -1.50\nupper = 1.50\nservo_id = 17",
            "lower = -0.001\nupper = 0.005\nservo_id = 17",
            1,
        );
        let m = RobotModel::from_toml_str(&toml).unwrap();
        let a = m.steps_to_angle(Joint::HeadPan, 2).unwrap();
        assert!((a - 8.0 * m.rad_per_step()).abs() < 1e-15, "{a}");
        assert_eq!(m.angle_to_steps(Joint::HeadPan, 0.0).unwrap(), 4090);
    }
}
