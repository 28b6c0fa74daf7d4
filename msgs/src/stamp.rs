//! The one timestamp type: integer nanoseconds on the clock of the run (robot, simulator or replay).

use serde::{Deserialize, Serialize};
use std::fmt;
use std::ops::{Add, Sub};

use crate::ros::builtin_interfaces::Time;

/// A point in time: nanoseconds since the epoch of the run's clock (Unix time on the robot and in recordings).
///
/// Arithmetic on stamps is integer and exact; durations in math are `f64` seconds ([`Stamp::secs_since`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Stamp(pub i64);

impl Stamp {
    pub const ZERO: Stamp = Stamp(0);

    pub const fn from_nanos(ns: i64) -> Stamp {
        Stamp(ns)
    }

    pub const fn nanos(self) -> i64 {
        self.0
    }

    /// Rounds to the nearest nanosecond.
    pub fn from_secs_f64(s: f64) -> Stamp {
        Stamp((s * 1e9).round() as i64)
    }

    /// Seconds as `f64` (about 0.2 µs resolution at present-day Unix times: use [`Stamp::secs_since`] for math).
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// `self - earlier` in seconds, exact to the nanosecond before the conversion.
    pub fn secs_since(self, earlier: Stamp) -> f64 {
        (self.0 - earlier.0) as f64 * 1e-9
    }

    /// This stamp moved by `ns` nanoseconds.
    pub const fn add_nanos(self, ns: i64) -> Stamp {
        Stamp(self.0 + ns)
    }

    /// This stamp moved by `s` seconds (rounded to the nanosecond).
    pub fn add_secs(self, s: f64) -> Stamp {
        Stamp(self.0 + (s * 1e9).round() as i64)
    }

    /// As `builtin_interfaces/Time` (`nanosec` in 0..1e9, `sec` floored; saturates outside the `int32` range).
    pub fn to_ros(self) -> Time {
        let sec = self.0.div_euclid(1_000_000_000);
        let nanosec = self.0.rem_euclid(1_000_000_000) as u32;
        match i32::try_from(sec) {
            Ok(sec) => Time { sec, nanosec },
            Err(_) if sec < 0 => Time { sec: i32::MIN, nanosec: 0 },
            Err(_) => Time { sec: i32::MAX, nanosec: 999_999_999 },
        }
    }

    /// From `builtin_interfaces/Time` (a `nanosec` of 1e9 or more simply carries into the seconds).
    pub fn from_ros(t: Time) -> Stamp {
        Stamp(i64::from(t.sec) * 1_000_000_000 + i64::from(t.nanosec))
    }
}

impl Add<i64> for Stamp {
    type Output = Stamp;
    fn add(self, ns: i64) -> Stamp {
        Stamp(self.0 + ns)
    }
}

impl Sub for Stamp {
    type Output = i64;
    /// The difference in nanoseconds.
    fn sub(self, rhs: Stamp) -> i64 {
        self.0 - rhs.0
    }
}

impl fmt::Display for Stamp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = self.to_ros();
        write!(f, "{}.{:09}", t.sec, t.nanosec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ros_time_roundtrips_and_floors() {
        for ns in [0i64, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789, -1, -1_500_000_000] {
            let t = Stamp(ns).to_ros();
            assert!(t.nanosec < 1_000_000_000);
            assert_eq!(Stamp::from_ros(t), Stamp(ns), "{ns}");
        }
        assert_eq!(Stamp(-1).to_ros(), Time { sec: -1, nanosec: 999_999_999 });
        assert_eq!(Stamp(1_500_000_000).to_string(), "1.500000000");
    }

    #[test]
    fn seconds_math_is_exact_between_stamps() {
        let a = Stamp(1_700_000_000_000_000_000);
        let b = a.add_nanos(2_500);
        assert_eq!(b.secs_since(a), 2.5e-6);
        assert_eq!(b - a, 2_500);
        assert_eq!(a.add_secs(0.1), a + 100_000_000);
    }
}
