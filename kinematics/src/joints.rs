//! The 18 joints by name, in the canonical order (servo ids 1..=18), and a joint-angle vector indexed by them.

use std::collections::HashMap;
use std::ops::{Index, IndexMut};

use crate::error::KinematicsError;

/// Number of actuated joints.
pub const NUM_JOINTS: usize = 18;

/// The actuated joints in canonical order; `Joint as usize` is the index into a [`JointVector`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Joint {
    LHipRoll,
    LHipPitch,
    LKneePitch,
    LAnklePitch,
    LAnkleRoll,
    RHipRoll,
    RHipPitch,
    RKneePitch,
    RAnklePitch,
    RAnkleRoll,
    LShoulderPitch,
    LShoulderRoll,
    LElbow,
    RShoulderPitch,
    RShoulderRoll,
    RElbow,
    HeadPan,
    HeadTilt,
}

const NAMES: [&str; NUM_JOINTS] = [
    "l_hip_roll",
    "l_hip_pitch",
    "l_knee_pitch",
    "l_ankle_pitch",
    "l_ankle_roll",
    "r_hip_roll",
    "r_hip_pitch",
    "r_knee_pitch",
    "r_ankle_pitch",
    "r_ankle_roll",
    "l_shoulder_pitch",
    "l_shoulder_roll",
    "l_elbow",
    "r_shoulder_pitch",
    "r_shoulder_roll",
    "r_elbow",
    "head_pan",
    "head_tilt",
];

impl Joint {
    /// Every joint, in canonical order.
    pub const ALL: [Joint; NUM_JOINTS] = [
        Joint::LHipRoll,
        Joint::LHipPitch,
        Joint::LKneePitch,
        Joint::LAnklePitch,
        Joint::LAnkleRoll,
        Joint::RHipRoll,
        Joint::RHipPitch,
        Joint::RKneePitch,
        Joint::RAnklePitch,
        Joint::RAnkleRoll,
        Joint::LShoulderPitch,
        Joint::LShoulderRoll,
        Joint::LElbow,
        Joint::RShoulderPitch,
        Joint::RShoulderRoll,
        Joint::RElbow,
        Joint::HeadPan,
        Joint::HeadTilt,
    ];

    /// Canonical index (0-based; the servo id in the shipped model is `index() + 1`).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The joint's name as in `robot.toml`, e.g. `"l_knee_pitch"`.
    pub const fn name(self) -> &'static str {
        NAMES[self as usize]
    }

    /// The joint called `name`, if it is one of the 18.
    pub fn from_name(name: &str) -> Option<Joint> {
        NAMES.iter().position(|n| *n == name).map(|i| Joint::ALL[i])
    }

    /// The joints of one leg, hip to ankle: hip roll, hip pitch, knee pitch, ankle pitch, ankle roll.
    pub const fn leg(side: Side) -> [Joint; 5] {
        match side {
            Side::Left => [Joint::LHipRoll, Joint::LHipPitch, Joint::LKneePitch, Joint::LAnklePitch, Joint::LAnkleRoll],
            Side::Right => {
                [Joint::RHipRoll, Joint::RHipPitch, Joint::RKneePitch, Joint::RAnklePitch, Joint::RAnkleRoll]
            }
        }
    }

    /// The joints of one arm: shoulder pitch, shoulder roll, elbow.
    pub const fn arm(side: Side) -> [Joint; 3] {
        match side {
            Side::Left => [Joint::LShoulderPitch, Joint::LShoulderRoll, Joint::LElbow],
            Side::Right => [Joint::RShoulderPitch, Joint::RShoulderRoll, Joint::RElbow],
        }
    }
}

impl std::fmt::Display for Joint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Left or right limb.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    /// Both sides, left first.
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    /// `"left"` or `"right"`.
    pub const fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    /// The other side.
    pub const fn other(self) -> Side {
        match self {
            Side::Left => Side::Right,
            Side::Right => Side::Left,
        }
    }

    /// The sole frame of this side's foot: `"l_foot"` or `"r_foot"`.
    pub const fn foot_frame(self) -> &'static str {
        match self {
            Side::Left => "l_foot",
            Side::Right => "r_foot",
        }
    }

    pub(crate) const fn index(self) -> usize {
        self as usize
    }
}

impl std::fmt::Display for Side {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Side {
    type Err = KinematicsError;
    fn from_str(s: &str) -> Result<Side, KinematicsError> {
        match s {
            "left" | "l" => Ok(Side::Left),
            "right" | "r" => Ok(Side::Right),
            _ => Err(KinematicsError::UnknownSide { name: s.to_string() }),
        }
    }
}

/// Joint angles in radians, one per joint in canonical order. `Copy`, no allocation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointVector(pub [f64; NUM_JOINTS]);

impl JointVector {
    /// All joints at zero.
    pub const ZERO: JointVector = JointVector([0.0; NUM_JOINTS]);

    /// Builds a vector from name → angle pairs; joints not named stay at 0. Unknown names and non-finite angles are
    /// errors.
    pub fn from_named<'a, I>(pairs: I) -> Result<JointVector, KinematicsError>
    where
        I: IntoIterator<Item = (&'a str, f64)>,
    {
        let mut q = JointVector::ZERO;
        for (name, value) in pairs {
            let j = Joint::from_name(name).ok_or_else(|| KinematicsError::UnknownJoint { name: name.to_string() })?;
            if !value.is_finite() {
                return Err(KinematicsError::NotFinite { what: j.name().to_string(), value });
            }
            q[j] = value;
        }
        Ok(q)
    }

    /// Name → angle map (for JSON and logs).
    pub fn to_named(&self) -> HashMap<&'static str, f64> {
        Joint::ALL.iter().map(|j| (j.name(), self[*j])).collect()
    }

    /// The five angles of one leg, hip to ankle.
    pub fn leg(&self, side: Side) -> [f64; 5] {
        Joint::leg(side).map(|j| self[j])
    }

    /// Sets the five angles of one leg, hip to ankle.
    pub fn set_leg(&mut self, side: Side, angles: [f64; 5]) {
        for (j, a) in Joint::leg(side).into_iter().zip(angles) {
            self[j] = a;
        }
    }

    /// The point a fraction `s` of the way from `self` to `to` (0 gives `self`, 1 gives `to`), joint by joint.
    pub fn lerp(&self, to: &JointVector, s: f64) -> JointVector {
        JointVector(std::array::from_fn(|i| self.0[i] + (to.0[i] - self.0[i]) * s))
    }

    /// The underlying array.
    pub fn as_array(&self) -> &[f64; NUM_JOINTS] {
        &self.0
    }
}

impl Index<Joint> for JointVector {
    type Output = f64;
    fn index(&self, j: Joint) -> &f64 {
        &self.0[j as usize]
    }
}

impl IndexMut<Joint> for JointVector {
    fn index_mut(&mut self, j: Joint) -> &mut f64 {
        &mut self.0[j as usize]
    }
}

impl From<[f64; NUM_JOINTS]> for JointVector {
    fn from(a: [f64; NUM_JOINTS]) -> JointVector {
        JointVector(a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_in_canonical_order() {
        for (i, j) in Joint::ALL.iter().enumerate() {
            assert_eq!(j.index(), i);
            assert_eq!(Joint::from_name(j.name()), Some(*j));
        }
        assert_eq!(Joint::from_name("l_hip_yaw"), None);
        assert_eq!(Joint::ALL[0].name(), "l_hip_roll");
        assert_eq!(Joint::ALL[17].name(), "head_tilt");
    }

    #[test]
    fn named_vector_rejects_unknown_and_nan() {
        let q = JointVector::from_named([("head_pan", 0.5), ("r_elbow", -1.0)]).unwrap();
        assert_eq!(q[Joint::HeadPan], 0.5);
        assert_eq!(q[Joint::RElbow], -1.0);
        assert_eq!(q[Joint::LHipRoll], 0.0);
        assert!(matches!(
            JointVector::from_named([("neck", 0.1)]),
            Err(KinematicsError::UnknownJoint { name }) if name == "neck"
        ));
        assert!(matches!(JointVector::from_named([("head_pan", f64::NAN)]), Err(KinematicsError::NotFinite { .. })));
    }
}
