//! The STS3215 control table, written once as data (one line per register), with raw <-> SI conversions.
//!
//! Sources: hardware.md (addresses, sizes, units); the vendor's STS memory table for the registers it adds. Speeds are in
//! encoder steps per second and accelerations in 100 steps/s² (= 8.79 °/s²), which is what the STS firmware uses; the
//! "0.732 rpm" unit that some tables print belongs to the older SCS series.

use core::f64::consts::PI;

/// Where a register lives: EEPROM survives power-off and is written only while `lock` = 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Area {
    Eeprom,
    Sram,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    ReadOnly,
    ReadWrite,
}

/// How the raw bytes map to a signed integer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Unsigned,
    /// Magnitude in the bits below `sign_bit`, sign in `sign_bit` (the STS convention for directions).
    SignMagnitude {
        sign_bit: u8,
    },
}

/// Physical unit of one raw count, and the SI unit it converts to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unit {
    /// A code, flag or count with no physical unit.
    None,
    /// Encoder steps (4096 a turn) -> rad.
    Steps,
    /// Steps per second -> rad/s.
    StepsPerSecond,
    /// 100 steps/s² -> rad/s².
    Acceleration,
    /// 0.1 % of maximum torque -> fraction (1.0 = 100 %).
    Permille,
    /// 0.1 V -> V.
    Decivolt,
    /// °C.
    Celsius,
    /// 6.5 mA -> A.
    Current,
    /// 2 µs -> s.
    ReturnDelay,
    /// ms -> s.
    Millisecond,
}

/// Radians per encoder step.
pub const RAD_PER_STEP: f64 = 2.0 * PI / 4096.0;
/// Encoder steps per turn.
pub const STEPS_PER_TURN: i32 = 4096;
/// The middle of the encoder range, where `calibrate-middle` puts the present position.
pub const MIDDLE: i32 = 2048;

impl Unit {
    /// SI value of one raw count.
    pub const fn scale(self) -> f64 {
        match self {
            Unit::None | Unit::Celsius => 1.0,
            Unit::Steps | Unit::StepsPerSecond => RAD_PER_STEP,
            Unit::Acceleration => 100.0 * RAD_PER_STEP,
            Unit::Permille => 0.001,
            Unit::Decivolt => 0.1,
            Unit::Current => 0.0065,
            Unit::ReturnDelay => 2e-6,
            Unit::Millisecond => 1e-3,
        }
    }

    /// The SI unit's symbol.
    pub const fn si_symbol(self) -> &'static str {
        match self {
            Unit::None => "",
            Unit::Steps => "rad",
            Unit::StepsPerSecond => "rad/s",
            Unit::Acceleration => "rad/s^2",
            Unit::Permille => "fraction",
            Unit::Decivolt => "V",
            Unit::Celsius => "degC",
            Unit::Current => "A",
            Unit::ReturnDelay | Unit::Millisecond => "s",
        }
    }
}

/// One register of the control table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Register {
    pub name: &'static str,
    pub addr: u8,
    /// 1 or 2 bytes, little-endian.
    pub size: u8,
    pub area: Area,
    pub access: Access,
    pub encoding: Encoding,
    pub unit: Unit,
    /// Smallest and largest raw value accepted for writing.
    pub min: i32,
    pub max: i32,
    /// A factory servo's value.
    pub default: i32,
}

/// A value that does not fit a register.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ValueError {
    #[error("{register}: value {value} is outside {min}..={max}")]
    OutOfRange { register: &'static str, value: i64, min: i32, max: i32 },
    #[error("{register}: {value} {unit} is not a finite number")]
    NotFinite { register: &'static str, value: f64, unit: &'static str },
    #[error("{register}: expected {expected} bytes, got {got}")]
    Size { register: &'static str, expected: u8, got: usize },
    #[error("{register} is read-only")]
    ReadOnly { register: &'static str },
}

/// Raw bytes of one register value (1 or 2 used).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawBytes {
    bytes: [u8; 2],
    len: u8,
}

impl RawBytes {
    pub fn as_slice(&self) -> &[u8] {
        &self.bytes[..self.len as usize]
    }
}

/// Decodes a sign-magnitude field.
pub const fn sign_magnitude_decode(raw: u16, sign_bit: u8) -> i32 {
    let mag = (raw & ((1u16 << sign_bit) - 1)) as i32;
    if raw & (1u16 << sign_bit) != 0 { -mag } else { mag }
}

/// Encodes a sign-magnitude field; the caller has checked `|value| < 2^sign_bit`.
pub const fn sign_magnitude_encode(value: i32, sign_bit: u8) -> u16 {
    if value < 0 { ((-value) as u16) | (1u16 << sign_bit) } else { value as u16 }
}

fn round(x: f64) -> i64 {
    // core has no f64::round without std; this is round-half-away-from-zero.
    if x >= 0.0 { (x + 0.5) as i64 } else { -((-x + 0.5) as i64) }
}

impl Register {
    pub const fn is_eeprom(&self) -> bool {
        matches!(self.area, Area::Eeprom)
    }

    pub const fn is_writable(&self) -> bool {
        matches!(self.access, Access::ReadWrite)
    }

    /// The register's raw value from its little-endian bytes.
    pub fn decode(&self, bytes: &[u8]) -> Result<i32, ValueError> {
        if bytes.len() != self.size as usize {
            return Err(ValueError::Size { register: self.name, expected: self.size, got: bytes.len() });
        }
        let raw = if self.size == 1 { bytes[0] as u16 } else { u16::from_le_bytes([bytes[0], bytes[1]]) };
        Ok(match self.encoding {
            Encoding::Unsigned => raw as i32,
            Encoding::SignMagnitude { sign_bit } => sign_magnitude_decode(raw, sign_bit),
        })
    }

    /// Checks `value` against the register's range.
    pub fn check(&self, value: i64) -> Result<i32, ValueError> {
        if value < self.min as i64 || value > self.max as i64 {
            return Err(ValueError::OutOfRange { register: self.name, value, min: self.min, max: self.max });
        }
        Ok(value as i32)
    }

    /// Little-endian bytes of a raw value, range-checked.
    pub fn encode(&self, value: i64) -> Result<RawBytes, ValueError> {
        let v = self.check(value)?;
        let raw = match self.encoding {
            Encoding::Unsigned => v as u16,
            Encoding::SignMagnitude { sign_bit } => sign_magnitude_encode(v, sign_bit),
        };
        let le = raw.to_le_bytes();
        Ok(if self.size == 1 { RawBytes { bytes: [le[0], 0], len: 1 } } else { RawBytes { bytes: le, len: 2 } })
    }

    /// Raw value -> SI (see [`Unit`]).
    pub fn to_si(&self, raw: i32) -> f64 {
        raw as f64 * self.unit.scale()
    }

    /// SI -> raw value, rounded to the nearest count and range-checked.
    pub fn from_si(&self, si: f64) -> Result<i32, ValueError> {
        if !si.is_finite() {
            return Err(ValueError::NotFinite { register: self.name, value: si, unit: self.unit.si_symbol() });
        }
        let counts = si / self.unit.scale();
        if counts.abs() > 1e9 {
            return Err(ValueError::OutOfRange {
                register: self.name,
                value: counts as i64,
                min: self.min,
                max: self.max,
            });
        }
        self.check(round(counts))
    }

    /// The last address this register occupies.
    pub const fn end(&self) -> u8 {
        self.addr + self.size - 1
    }
}

macro_rules! registers {
    ($( $konst:ident = $name:literal, $addr:literal, $size:literal, $area:ident, $access:ident, $enc:expr, $unit:ident,
        $min:literal ..= $max:literal, default $def:literal; )*) => {
        /// Each register as a constant, for typed access (`reg::GOAL_POSITION`).
        pub mod reg {
            use super::*;
            $(
                pub const $konst: Register = Register {
                    name: $name, addr: $addr, size: $size, area: Area::$area, access: Access::$access,
                    encoding: $enc, unit: Unit::$unit, min: $min, max: $max, default: $def,
                };
            )*
        }
        /// The whole table, in address order.
        pub static TABLE: &[Register] = &[ $( reg::$konst, )* ];
    };
}

const U: Encoding = Encoding::Unsigned;
const SM15: Encoding = Encoding::SignMagnitude { sign_bit: 15 };
const SM11: Encoding = Encoding::SignMagnitude { sign_bit: 11 };
const SM10: Encoding = Encoding::SignMagnitude { sign_bit: 10 };

registers! {
    FIRMWARE_MAJOR = "firmware_major", 0, 1, Eeprom, ReadOnly, U, None, 0..=255, default 3;
    FIRMWARE_MINOR = "firmware_minor", 1, 1, Eeprom, ReadOnly, U, None, 0..=255, default 10;
    MODEL_NUMBER = "model_number", 3, 2, Eeprom, ReadOnly, U, None, 0..=65535, default 777;
    ID = "id", 5, 1, Eeprom, ReadWrite, U, None, 0..=252, default 1;
    BAUD_RATE = "baud_rate", 6, 1, Eeprom, ReadWrite, U, None, 0..=7, default 0;
    RETURN_DELAY = "return_delay", 7, 1, Eeprom, ReadWrite, U, ReturnDelay, 0..=254, default 250;
    RESPONSE_LEVEL = "response_level", 8, 1, Eeprom, ReadWrite, U, None, 0..=1, default 1;
    MIN_ANGLE_LIMIT = "min_angle_limit", 9, 2, Eeprom, ReadWrite, U, Steps, 0..=4095, default 0;
    MAX_ANGLE_LIMIT = "max_angle_limit", 11, 2, Eeprom, ReadWrite, U, Steps, 0..=4095, default 4095;
    MAX_TEMPERATURE = "max_temperature", 13, 1, Eeprom, ReadWrite, U, Celsius, 0..=100, default 70;
    MAX_VOLTAGE = "max_voltage", 14, 1, Eeprom, ReadWrite, U, Decivolt, 0..=254, default 80;
    MIN_VOLTAGE = "min_voltage", 15, 1, Eeprom, ReadWrite, U, Decivolt, 0..=254, default 40;
    MAX_TORQUE = "max_torque", 16, 2, Eeprom, ReadWrite, U, Permille, 0..=1000, default 1000;
    PHASE = "phase", 18, 1, Eeprom, ReadWrite, U, None, 0..=255, default 12;
    UNLOADING_CONDITION = "unloading_condition", 19, 1, Eeprom, ReadWrite, U, None, 0..=255, default 44;
    LED_ALARM = "led_alarm", 20, 1, Eeprom, ReadWrite, U, None, 0..=255, default 47;
    P_COEFFICIENT = "p_coefficient", 21, 1, Eeprom, ReadWrite, U, None, 0..=254, default 32;
    D_COEFFICIENT = "d_coefficient", 22, 1, Eeprom, ReadWrite, U, None, 0..=254, default 32;
    I_COEFFICIENT = "i_coefficient", 23, 1, Eeprom, ReadWrite, U, None, 0..=254, default 0;
    MIN_STARTUP_FORCE = "min_startup_force", 24, 1, Eeprom, ReadWrite, U, Permille, 0..=254, default 16;
    CW_DEAD_ZONE = "cw_dead_zone", 26, 1, Eeprom, ReadWrite, U, Steps, 0..=32, default 1;
    CCW_DEAD_ZONE = "ccw_dead_zone", 27, 1, Eeprom, ReadWrite, U, Steps, 0..=32, default 1;
    PROTECTION_CURRENT = "protection_current", 28, 2, Eeprom, ReadWrite, U, Current, 0..=511, default 500;
    ANGULAR_RESOLUTION = "angular_resolution", 30, 1, Eeprom, ReadWrite, U, None, 1..=3, default 1;
    HOMING_OFFSET = "homing_offset", 31, 2, Eeprom, ReadWrite, SM11, Steps, -2047..=2047, default 0;
    OPERATING_MODE = "operating_mode", 33, 1, Eeprom, ReadWrite, U, None, 0..=3, default 0;
    PROTECTIVE_TORQUE = "protective_torque", 34, 1, Eeprom, ReadWrite, U, None, 0..=100, default 20;
    PROTECTION_TIME = "protection_time", 35, 1, Eeprom, ReadWrite, U, None, 0..=254, default 200;
    OVERLOAD_TORQUE = "overload_torque", 36, 1, Eeprom, ReadWrite, U, None, 0..=100, default 80;
    TORQUE_ENABLE = "torque_enable", 0x28, 1, Sram, ReadWrite, U, None, 0..=128, default 0;
    ACCELERATION = "acceleration", 0x29, 1, Sram, ReadWrite, U, Acceleration, 0..=254, default 0;
    GOAL_POSITION = "goal_position", 0x2A, 2, Sram, ReadWrite, SM15, Steps, 0..=4095, default 0;
    GOAL_TIME = "goal_time", 0x2C, 2, Sram, ReadWrite, U, Millisecond, 0..=65535, default 0;
    GOAL_SPEED = "goal_speed", 0x2E, 2, Sram, ReadWrite, SM15, StepsPerSecond, -32767..=32767, default 0;
    TORQUE_LIMIT = "torque_limit", 0x30, 2, Sram, ReadWrite, U, Permille, 0..=1000, default 1000;
    LOCK = "lock", 0x37, 1, Sram, ReadWrite, U, None, 0..=1, default 1;
    PRESENT_POSITION = "present_position", 0x38, 2, Sram, ReadOnly, SM15, Steps, -32767..=32767, default 0;
    PRESENT_SPEED = "present_speed", 0x3A, 2, Sram, ReadOnly, SM15, StepsPerSecond, -32767..=32767, default 0;
    PRESENT_LOAD = "present_load", 0x3C, 2, Sram, ReadOnly, SM10, Permille, -1023..=1023, default 0;
    PRESENT_VOLTAGE = "present_voltage", 0x3E, 1, Sram, ReadOnly, U, Decivolt, 0..=255, default 74;
    PRESENT_TEMPERATURE = "present_temperature", 0x3F, 1, Sram, ReadOnly, U, Celsius, 0..=255, default 25;
    STATUS = "status", 0x41, 1, Sram, ReadOnly, U, None, 0..=255, default 0;
    MOVING = "moving", 0x42, 1, Sram, ReadOnly, U, None, 0..=1, default 0;
    PRESENT_CURRENT = "present_current", 0x45, 2, Sram, ReadOnly, SM15, Current, -32767..=32767, default 0;
}

/// Size of the register memory a servo exposes (addresses 0..MEMORY_SIZE).
pub const MEMORY_SIZE: usize = 0x47;

/// Looks a register up by its name (as in [`TABLE`]; `-` and `_` are interchangeable).
pub fn by_name(name: &str) -> Option<&'static Register> {
    TABLE.iter().find(|r| {
        r.name.len() == name.len()
            && r.name
                .bytes()
                .zip(name.bytes())
                .all(|(a, b)| a == b || (a == b'_' && b == b'-') || a == b.to_ascii_lowercase())
    })
}

/// The register starting at `addr`.
pub fn by_addr(addr: u8) -> Option<&'static Register> {
    TABLE.iter().find(|r| r.addr == addr)
}

/// Baud-rate codes 0..=7. Codes 5–7 follow the vendor's SDK (76 800 / 57 600 / 38 400), not the other drivers' values,
/// since the servo's maker defines the firmware's table.
pub const BAUD_RATES: [u32; 8] = [1_000_000, 500_000, 250_000, 128_000, 115_200, 76_800, 57_600, 38_400];

/// The code of a baud rate, if the servo supports it.
pub fn baud_code(baud: u32) -> Option<u8> {
    BAUD_RATES.iter().position(|&b| b == baud).map(|i| i as u8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_sorted_and_disjoint() {
        for w in TABLE.windows(2) {
            assert!(w[0].end() < w[1].addr, "{} overlaps {}", w[0].name, w[1].name);
        }
        assert!(TABLE.iter().all(|r| (r.end() as usize) < MEMORY_SIZE));
        assert!(TABLE.iter().all(|r| r.check(r.default as i64).is_ok() || r.access == Access::ReadOnly));
    }

    #[test]
    fn sign_magnitude() {
        let r = reg::HOMING_OFFSET;
        assert_eq!(r.encode(-5).unwrap().as_slice(), &[5, 0x08]);
        assert_eq!(r.decode(&[5, 0x08]).unwrap(), -5);
        assert!(r.encode(2048).is_err());
        assert_eq!(reg::PRESENT_LOAD.decode(&[0x10, 0x04]).unwrap(), -16);
        assert_eq!(reg::PRESENT_SPEED.decode(&[0x10, 0x80]).unwrap(), -16);
    }

    #[test]
    fn si_conversions() {
        let p = reg::GOAL_POSITION;
        assert!((p.to_si(2048) - PI).abs() < 1e-12);
        assert_eq!(p.from_si(PI).unwrap(), 2048);
        assert!(p.from_si(f64::NAN).is_err());
        assert!(p.from_si(-0.1).is_err());
        assert!((reg::PRESENT_VOLTAGE.to_si(74) - 7.4).abs() < 1e-12);
        assert!((reg::PRESENT_CURRENT.to_si(100) - 0.65).abs() < 1e-12);
        assert!((reg::RETURN_DELAY.to_si(250) - 500e-6).abs() < 1e-12);
        assert_eq!(by_name("goal-position").unwrap().addr, 0x2A);
        assert_eq!(by_addr(0x38).unwrap().name, "present_position");
        assert_eq!(baud_code(115_200), Some(4));
    }
}
