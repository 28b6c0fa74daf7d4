//! Operations a user asks for, built once on [`ServoBus`] so every backend gets them: registers by name with range
//! checks, scan, torque, EEPROM lock, safe id and baud changes, offset calibration, angle limits, and the control
//! cycle's sync write of goals and sync read of state.
//!
//! Rule: every input is checked before the first byte goes out, so an invalid command moves nothing.

use crate::bus::{ServoBus, ServoResult};
use crate::error::ServoError;
use crate::protocol::MAX_ID;
use crate::status::StatusBits;
use crate::table::{self, MIDDLE, Register, reg};

/// Torque modes of register 0x28.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TorqueMode {
    Off = 0,
    On = 1,
    /// Motor shorted: the joint brakes but does not hold.
    Damped = 2,
}

/// A servo found by a scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanHit {
    pub id: u8,
    pub baud: u32,
    pub model: Option<u16>,
    pub errors: StatusBits,
}

/// One goal of a sync write.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Goal {
    pub id: u8,
    /// Encoder steps, 0..=4095.
    pub position: i32,
    /// Steps/s; `None` leaves the register alone (0 = the servo's maximum).
    pub speed: Option<i32>,
    /// 100 steps/s² units; `None` leaves the register alone (0 = no ramp).
    pub acceleration: Option<u8>,
}

impl Goal {
    pub fn position(id: u8, position: i32) -> Self {
        Self { id, position, speed: None, acceleration: None }
    }
}

/// The state the control loop reads back (present position, speed, load; optionally voltage and temperature).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ServoState {
    pub position: i32,
    pub speed: i32,
    pub load: i32,
    pub voltage: Option<u8>,
    pub temperature: Option<u8>,
}

/// Per-servo states of a sync read, in the order asked.
pub type StateResults = Vec<(u8, Result<ServoState, ServoError>)>;

/// Which registers a state sync read covers, from present position (0x38) on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateFields {
    /// Position, speed, load: 6 bytes, the walking cycle's read.
    Motion,
    /// Motion plus voltage and temperature: 8 bytes, for monitoring.
    Full,
}

impl StateFields {
    pub const fn len(self) -> u8 {
        match self {
            StateFields::Motion => 6,
            StateFields::Full => 8,
        }
    }

    pub const fn is_empty(self) -> bool {
        false
    }
}

impl ServoState {
    /// Decodes bytes read from 0x38 (6 or 8 of them).
    pub fn decode(data: &[u8]) -> Option<Self> {
        if data.len() < 6 {
            return None;
        }
        Some(Self {
            position: reg::PRESENT_POSITION.decode(&data[0..2]).ok()?,
            speed: reg::PRESENT_SPEED.decode(&data[2..4]).ok()?,
            load: reg::PRESENT_LOAD.decode(&data[4..6]).ok()?,
            voltage: data.get(6).copied(),
            temperature: data.get(7).copied(),
        })
    }

    pub fn position_rad(&self) -> f64 {
        reg::PRESENT_POSITION.to_si(self.position)
    }
    pub fn speed_rad_s(&self) -> f64 {
        reg::PRESENT_SPEED.to_si(self.speed)
    }
    /// Fraction of maximum torque, signed.
    pub fn load_fraction(&self) -> f64 {
        reg::PRESENT_LOAD.to_si(self.load)
    }
    pub fn voltage_v(&self) -> Option<f64> {
        self.voltage.map(|v| reg::PRESENT_VOLTAGE.to_si(v as i32))
    }
    pub fn temperature_c(&self) -> Option<f64> {
        self.temperature.map(|t| t as f64)
    }
}

fn check_id(id: u8) -> Result<(), ServoError> {
    if id > MAX_ID {
        return Err(ServoError::Encode(crate::protocol::EncodeError::BadId(id)));
    }
    Ok(())
}

/// High-level operations for every [`ServoBus`].
pub trait ServoOps: ServoBus {
    /// Reads one register's raw (sign-decoded) value.
    fn read_reg(&mut self, id: u8, r: &Register) -> Result<i32, ServoError> {
        let data = self.read(id, r.addr, r.size)?;
        r.decode(&data).map_err(|source| ServoError::Value { id, source })
    }

    /// Writes one register after checking access, range and (for EEPROM) that the servo is unlocked.
    fn write_reg(&mut self, id: u8, r: &Register, value: i64) -> Result<(), ServoError> {
        check_id(id)?;
        if !r.is_writable() {
            return Err(ServoError::ReadOnly { id, register: r.name });
        }
        let bytes = r.encode(value).map_err(|source| ServoError::Value { id, source })?;
        if r.is_eeprom() && r.addr != reg::LOCK.addr && self.read_reg(id, &reg::LOCK)? != 0 {
            return Err(ServoError::EepromLocked { id, register: r.name });
        }
        self.write(id, r.addr, bytes.as_slice())
    }

    /// A register by name (`goal_position`, `goal-position`).
    fn register(&self, id: u8, name: &str) -> Result<&'static Register, ServoError> {
        table::by_name(name).ok_or_else(|| ServoError::UnknownRegister { id, name: name.to_string() })
    }

    /// Pings every id in `ids` at the current baud rate. `progress` sees each id before it is pinged.
    fn scan(
        &mut self,
        ids: std::ops::RangeInclusive<u8>,
        progress: &mut dyn FnMut(u8),
    ) -> Result<Vec<ScanHit>, ServoError> {
        let mut hits = Vec::new();
        let baud = self.baud();
        for id in ids {
            if id > MAX_ID {
                break;
            }
            progress(id);
            match self.ping(id) {
                Ok(errors) => {
                    let model = self.read_reg(id, &reg::MODEL_NUMBER).ok().map(|m| m as u16);
                    hits.push(ScanHit { id, baud, model, errors });
                }
                Err(ServoError::Timeout { .. }) => {}
                // A garbled answer means something is there: two servos sharing the id, or noise. Report it.
                Err(e @ (ServoError::Corrupt { .. } | ServoError::DuplicateId { .. })) => return Err(e),
                Err(ServoError::Truncated { .. }) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(hits)
    }

    fn torque(&mut self, id: u8, mode: TorqueMode) -> Result<(), ServoError> {
        self.write_reg(id, &reg::TORQUE_ENABLE, mode as i64)
    }

    fn unlock_eeprom(&mut self, id: u8) -> Result<(), ServoError> {
        self.write_reg(id, &reg::LOCK, 0)
    }

    fn lock_eeprom(&mut self, id: u8) -> Result<(), ServoError> {
        self.write_reg(id, &reg::LOCK, 1)
    }

    /// Writes EEPROM registers between an unlock and a re-lock; re-locks even when a write fails.
    fn with_unlocked(&mut self, id: u8, writes: &[(&Register, i64)]) -> Result<(), ServoError> {
        for (r, v) in writes {
            r.encode(*v).map_err(|source| ServoError::Value { id, source })?;
        }
        self.unlock_eeprom(id)?;
        let result = writes.iter().try_for_each(|(r, v)| self.write_reg(id, r, *v));
        let relock = self.lock_eeprom(id);
        result.and(relock)
    }

    /// Changes a servo's id: checks the new id is free, writes it unlocked, verifies at the new id, re-locks.
    fn change_id(&mut self, old: u8, new: u8) -> Result<(), ServoError> {
        check_id(old)?;
        reg::ID.encode(new as i64).map_err(|source| ServoError::Value { id: old, source })?;
        if old == new {
            return Ok(());
        }
        self.ping(old)?;
        match self.ping(new) {
            Err(ServoError::Timeout { .. }) => {}
            Ok(_) | Err(ServoError::Corrupt { .. }) | Err(ServoError::DuplicateId { .. }) => {
                return Err(ServoError::IdInUse { id: new });
            }
            Err(e) => return Err(e),
        }
        self.unlock_eeprom(old)?;
        // The reply to this write still comes from the old id; the new id is in force after it.
        if let Err(e) = self.write_reg(old, &reg::ID, new as i64) {
            let _ = self.lock_eeprom(old);
            return Err(e);
        }
        let read = self.read_reg(new, &reg::ID);
        let relock = self.lock_eeprom(new);
        match read {
            Ok(v) if v == new as i32 => relock,
            Ok(v) => Err(ServoError::Verify { id: new, register: reg::ID.name, wrote: new as i32, read: v }),
            Err(e) => Err(e),
        }
    }

    /// Changes one servo's baud rate, follows it with the host, verifies, re-locks. Falls back to the old rate if the
    /// servo cannot be reached at the new one.
    fn change_baud(&mut self, id: u8, baud: u32) -> Result<(), ServoError> {
        check_id(id)?;
        let code = table::baud_code(baud).ok_or(ServoError::BadBaud(baud))?;
        let old = self.baud();
        self.ping(id)?;
        self.unlock_eeprom(id)?;
        if let Err(e) = self.write_reg(id, &reg::BAUD_RATE, code as i64) {
            let _ = self.lock_eeprom(id);
            return Err(e);
        }
        self.set_baud(baud)?;
        let verify = self.read_reg(id, &reg::BAUD_RATE);
        match verify {
            Ok(v) if v == code as i32 => self.lock_eeprom(id),
            Ok(v) => Err(ServoError::Verify { id, register: reg::BAUD_RATE.name, wrote: code as i32, read: v }),
            Err(e) => {
                self.set_baud(old)?;
                Err(e)
            }
        }
    }

    /// Makes the present position read 2048 (the middle) by writing the homing offset; checks the offset's range first.
    fn calibrate_middle(&mut self, id: u8) -> Result<i32, ServoError> {
        let present = self.read_reg(id, &reg::PRESENT_POSITION)?;
        let offset = self.read_reg(id, &reg::HOMING_OFFSET)?;
        // present = (raw - offset) mod 4096, so raw = present + offset.
        let raw = (present + offset).rem_euclid(table::STEPS_PER_TURN);
        let new_offset = raw - MIDDLE;
        if reg::HOMING_OFFSET.check(new_offset as i64).is_err() {
            return Err(ServoError::OffsetRange { id, position: raw });
        }
        self.with_unlocked(id, &[(&reg::HOMING_OFFSET, new_offset as i64)])?;
        let now = self.read_reg(id, &reg::PRESENT_POSITION)?;
        if (now - MIDDLE).abs() > 2 {
            return Err(ServoError::Verify { id, register: reg::PRESENT_POSITION.name, wrote: MIDDLE, read: now });
        }
        Ok(new_offset)
    }

    /// Sets the EEPROM angle limits (steps); `min < max`, both in 0..=4095.
    fn set_angle_limits(&mut self, id: u8, min: i32, max: i32) -> Result<(), ServoError> {
        if min >= max {
            return Err(ServoError::Value {
                id,
                source: table::ValueError::OutOfRange {
                    register: reg::MIN_ANGLE_LIMIT.name,
                    value: min as i64,
                    min: 0,
                    max: max - 1,
                },
            });
        }
        self.with_unlocked(id, &[(&reg::MIN_ANGLE_LIMIT, min as i64), (&reg::MAX_ANGLE_LIMIT, max as i64)])
    }

    /// One SYNC_WRITE of goal positions (with speed and acceleration when every goal has them). Every goal is checked
    /// before anything is sent.
    fn sync_write_goals(&mut self, goals: &[Goal]) -> Result<(), ServoError> {
        let packet = GoalPacket::encode(goals)?;
        self.sync_write(packet.addr, packet.len(), &packet.entries())
    }

    /// One SYNC_READ of present state; a result per servo, in the order asked.
    fn sync_read_state(&mut self, ids: &[u8], fields: StateFields) -> Result<StateResults, ServoError> {
        let results = self.sync_read(reg::PRESENT_POSITION.addr, fields.len(), ids)?;
        Ok(results.into_iter().map(|(id, r)| (id, decode_state(id, r))).collect())
    }
}

/// The checked bytes of one goal SYNC_WRITE, shared by the blocking and the async driver.
pub(crate) struct GoalPacket {
    pub addr: u8,
    range: std::ops::Range<usize>,
    data: Vec<(u8, [u8; 7])>,
}

impl GoalPacket {
    pub fn encode(goals: &[Goal]) -> Result<Self, ServoError> {
        let with_speed = goals.iter().all(|g| g.speed.is_some());
        let with_acc = with_speed && goals.iter().all(|g| g.acceleration.is_some());
        let mut data = Vec::with_capacity(goals.len());
        for g in goals {
            check_id(g.id)?;
            let val = |r: &Register, v: i64| r.encode(v).map_err(|source| ServoError::Value { id: g.id, source });
            let p = val(&reg::GOAL_POSITION, g.position as i64)?;
            let s = val(&reg::GOAL_SPEED, g.speed.unwrap_or(0) as i64)?;
            let a = val(&reg::ACCELERATION, g.acceleration.unwrap_or(0) as i64)?;
            let (p, s) = (p.as_slice(), s.as_slice());
            // Layout from 0x29: acceleration, goal position (2), goal time (2, 0 = unused), goal speed (2).
            data.push((g.id, [a.as_slice()[0], p[0], p[1], 0, 0, s[0], s[1]]));
        }
        let (addr, range) = if with_acc {
            (reg::ACCELERATION.addr, 0..7)
        } else if with_speed {
            (reg::GOAL_POSITION.addr, 1..7)
        } else {
            (reg::GOAL_POSITION.addr, 1..3)
        };
        Ok(Self { addr, range, data })
    }

    pub fn len(&self) -> u8 {
        self.range.len() as u8
    }

    pub fn entries(&self) -> Vec<(u8, &[u8])> {
        self.data.iter().map(|(id, d)| (*id, &d[self.range.clone()])).collect()
    }
}

pub(crate) fn decode_state(id: u8, r: ServoResult) -> Result<ServoState, ServoError> {
    let data = r?;
    ServoState::decode(&data).ok_or_else(|| ServoError::Protocol {
        id,
        op: "SYNC_READ",
        detail: format!("{} bytes of state, expected at least 6", data.len()),
    })
}

impl<B: ServoBus + ?Sized> ServoOps for B {}
