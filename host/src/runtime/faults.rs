//! Faults injected into the simulated robot at a simulated time (`--fault`): the servo bus's (a silent servo, error
//! bits, late replies), the camera bracket's (a knock bends it), the IMU's (an impact spike). Only simulation plants
//! and the simulated sensors apply them; the runtime sees their effects the way it would on the robot.

use anyhow::{Context, Result, bail};
use hil_sim::ServoFaults;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use servo_ctl::StatusBits;

/// A fault at a time [s of run time].
#[derive(Debug, Clone, PartialEq)]
pub struct FaultAt {
    pub t: f64,
    pub target: FaultTarget,
}

#[derive(Debug, Clone, PartialEq)]
pub enum FaultTarget {
    Servo {
        id: u8,
        kind: ServoFault,
    },
    /// The camera bracket `T_head_camera` turns by `deg` about `axis` (head frame) and stays so.
    CameraBend {
        deg: f64,
        axis: Vector3<f64>,
    },
    /// The IMU feels an impact: `g` of extra specific force for 10 ms.
    ImuImpact {
        g: f64,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub enum ServoFault {
    NoReply,
    Bits(StatusBits),
    Late(f64),
    Clear,
}

/// The axis a `bend` turns about unless the spec names one (mostly pitch, some roll and yaw: a knock from the front).
pub const DEFAULT_BEND_AXIS: [f64; 3] = [0.3, 1.0, 0.2];

/// How long an impact spike lasts [s].
pub const IMPACT_S: f64 = 0.01;

const USAGE: &str = "ID:no-reply|overload|overheat|voltage|late=S|clear, camera:bend=DEG[deg][,axis=X/Y/Z], \
                     imu:impact=G[g]";

impl FaultAt {
    /// `WHAT:KIND[@T]` (T in seconds after the start, default 0): a servo `ID:no-reply`, `ID:overload`,
    /// `ID:overheat`, `ID:voltage`, `ID:late=SECONDS`, `ID:clear`; `camera:bend=1.0deg[,axis=0.3/1/0.2]`;
    /// `imu:impact=6g`.
    pub fn parse(s: &str) -> Result<FaultAt> {
        let (spec, t) = match s.rsplit_once('@') {
            Some((a, t)) => (a, t.trim().parse::<f64>().with_context(|| format!("--fault '{s}': bad time '{t}'"))?),
            None => (s, 0.0),
        };
        if !(t.is_finite() && t >= 0.0) {
            bail!("--fault '{s}': time {t} must be ≥ 0");
        }
        let (what, kind) = spec.split_once(':').with_context(|| format!("--fault '{s}': expected {USAGE}"))?;
        let number = |v: &str, unit: &str| -> Result<f64> {
            let v = v.trim();
            let v = v.strip_suffix(unit).unwrap_or(v);
            let x: f64 = v.trim().parse().with_context(|| format!("--fault '{s}': bad number '{v}'"))?;
            if !x.is_finite() {
                bail!("--fault '{s}': {x} is not finite");
            }
            Ok(x)
        };
        let target = match what {
            "camera" => {
                let mut parts = kind.split(',');
                let bend = parts.next().unwrap_or("");
                let Some(deg) = bend.strip_prefix("bend=") else {
                    bail!("--fault '{s}': the camera fault is bend=DEG (e.g. camera:bend=1.0deg@6)");
                };
                let deg = number(deg, "deg")?;
                if !(0.0..=20.0).contains(&deg.abs()) || deg == 0.0 {
                    bail!("--fault '{s}': a bend of {deg}° (0 < |bend| ≤ 20°)");
                }
                let mut axis = Vector3::from(DEFAULT_BEND_AXIS);
                for p in parts {
                    let Some(a) = p.strip_prefix("axis=") else { bail!("--fault '{s}': unknown camera option '{p}'") };
                    let v: Vec<f64> = a.split('/').map(|x| number(x, "")).collect::<Result<_>>()?;
                    if v.len() != 3 || v.iter().all(|x| *x == 0.0) {
                        bail!("--fault '{s}': axis=X/Y/Z with three numbers, not all 0");
                    }
                    axis = Vector3::new(v[0], v[1], v[2]);
                }
                FaultTarget::CameraBend { deg, axis: axis.normalize() }
            }
            "imu" => {
                let Some(g) = kind.strip_prefix("impact=") else {
                    bail!("--fault '{s}': the IMU fault is impact=G (e.g. imu:impact=6g@6)");
                };
                let g = number(g, "g")?;
                if !(0.5..=100.0).contains(&g) {
                    bail!("--fault '{s}': an impact of {g} g (0.5..=100)");
                }
                FaultTarget::ImuImpact { g }
            }
            id => {
                let id: u8 =
                    id.parse().with_context(|| format!("--fault '{s}': '{id}' is not camera, imu or a servo id"))?;
                if !(1..=18).contains(&id) {
                    bail!("--fault '{s}': servo id {id} is not one of the robot's 1..=18");
                }
                let kind = match kind.split_once('=') {
                    Some(("late", v)) => {
                        let v = number(v, "s")?;
                        if v < 0.0 {
                            bail!("--fault '{s}': delay must be ≥ 0");
                        }
                        ServoFault::Late(v)
                    }
                    Some((k, _)) => bail!("--fault '{s}': unknown fault '{k}' ({USAGE})"),
                    None => match kind {
                        "no-reply" => ServoFault::NoReply,
                        "overload" => ServoFault::Bits(StatusBits::OVERLOAD),
                        "overheat" => ServoFault::Bits(StatusBits::OVERHEAT),
                        "voltage" => ServoFault::Bits(StatusBits::VOLTAGE),
                        "clear" => ServoFault::Clear,
                        k => bail!("--fault '{s}': unknown fault '{k}' ({USAGE})"),
                    },
                };
                FaultTarget::Servo { id, kind }
            }
        };
        Ok(FaultAt { t, target })
    }

    /// Applies a servo fault to the simulated bus (other faults are the sensors').
    pub fn apply_to_bus(&self, b: &mut hil_sim::SimBus) {
        let FaultTarget::Servo { id, kind } = &self.target else { return };
        match kind {
            ServoFault::NoReply => b.set_faults(*id, ServoFaults { no_reply: true, ..Default::default() }),
            ServoFault::Late(s) => b.set_faults(*id, ServoFaults { late_s: *s, ..Default::default() }),
            ServoFault::Bits(bits) => b.force_error_bits(*id, *bits),
            ServoFault::Clear => {
                b.set_faults(*id, ServoFaults::default());
                b.force_error_bits(*id, StatusBits::empty());
            }
        }
    }

    pub fn is_servo(&self) -> bool {
        matches!(self.target, FaultTarget::Servo { .. })
    }
}

impl std::fmt::Display for FaultAt {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.target {
            FaultTarget::Servo { id, kind } => write!(f, "servo {id}: {kind:?} at {:.2} s", self.t),
            FaultTarget::CameraBend { deg, axis } => {
                write!(
                    f,
                    "camera bracket bent {deg}° about ({:.2}, {:.2}, {:.2}) at {:.2} s",
                    axis.x, axis.y, axis.z, self.t
                )
            }
            FaultTarget::ImuImpact { g } => write!(f, "IMU impact of {g} g at {:.2} s", self.t),
        }
    }
}

/// The true camera bracket at run time `t` after the bends in `faults`: `T_head_camera` times each bend so far.
pub fn bent_bracket(t_head_camera: &Isometry3<f64>, faults: &[FaultAt], t: f64) -> Isometry3<f64> {
    let mut out = *t_head_camera;
    for f in faults {
        if let FaultTarget::CameraBend { deg, axis } = &f.target
            && t >= f.t
        {
            let r = UnitQuaternion::from_scaled_axis(axis * deg.to_radians());
            out *= Isometry3::from_parts(Translation3::identity(), r);
        }
    }
    out
}

/// The extra specific force an impact in `faults` adds at run time `t` (IMU frame; a fixed direction, mostly up).
pub fn impact_accel(faults: &[FaultAt], t: f64) -> Vector3<f64> {
    let mut out = Vector3::zeros();
    for f in faults {
        if let FaultTarget::ImuImpact { g } = &f.target
            && (f.t..f.t + IMPACT_S).contains(&t)
        {
            out += Vector3::new(0.6, -0.35, 0.72).normalize() * (g * 9.80665);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_kind_and_names_what_is_wrong() {
        let f = FaultAt::parse("5:no-reply@4").unwrap();
        assert_eq!((f.t, f.target), (4.0, FaultTarget::Servo { id: 5, kind: ServoFault::NoReply }));
        assert!(matches!(
            FaultAt::parse("3:late=0.01").unwrap().target,
            FaultTarget::Servo { kind: ServoFault::Late(_), .. }
        ));
        let b = FaultAt::parse("camera:bend=1.0deg@6").unwrap();
        match b.target {
            FaultTarget::CameraBend { deg, axis } => {
                assert_eq!(deg, 1.0);
                assert!((axis.norm() - 1.0).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(b.t, 6.0);
        let b = FaultAt::parse("camera:bend=0.5,axis=1/0/0@2").unwrap();
        assert_eq!(b.target, FaultTarget::CameraBend { deg: 0.5, axis: Vector3::x() });
        assert_eq!(FaultAt::parse("imu:impact=6g@3").unwrap().target, FaultTarget::ImuImpact { g: 6.0 });
        for (bad, needle) in [
            ("19:no-reply", "1..=18"),
            ("x:no-reply", "not camera, imu or a servo id"),
            ("camera:tilt=1", "bend=DEG"),
            ("camera:bend=abc", "bad number"),
            ("camera:bend=1,axis=0/0/0", "not all 0"),
            ("imu:impact=500g", "0.5..=100"),
            ("4:melt", "unknown fault"),
            ("4:no-reply@-1", "≥ 0"),
        ] {
            let e = FaultAt::parse(bad).unwrap_err().to_string();
            assert!(e.contains(needle), "{bad}: {e}");
        }
    }

    #[test]
    fn a_bend_turns_the_bracket_from_its_time_on() {
        let t0 = Isometry3::identity();
        let faults = vec![FaultAt::parse("camera:bend=1deg@6").unwrap()];
        assert_eq!(bent_bracket(&t0, &faults, 5.99), t0);
        let bent = bent_bracket(&t0, &faults, 6.0);
        assert!((bent.rotation.angle().to_degrees() - 1.0).abs() < 1e-9);
        assert!(impact_accel(&[FaultAt::parse("imu:impact=6g@1").unwrap()], 1.005).norm() > 50.0);
        assert_eq!(impact_accel(&[FaultAt::parse("imu:impact=6g@1").unwrap()], 1.02).norm(), 0.0);
    }
}
