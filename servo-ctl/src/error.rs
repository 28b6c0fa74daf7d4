//! The driver's typed errors: each names the servo, the operation and what went wrong.

use std::time::Duration;

use crate::decoder::DecodeError;
use crate::protocol::EncodeError;
use crate::status::StatusBits;
use crate::table::ValueError;

fn early_hint(early: u32) -> String {
    if early == 0 {
        return String::new();
    }
    format!(
        " ({early} repl{} came sooner than the configured return delay allows: a late reply of an earlier request, or \
         servos whose return delay (register 7) is shorter than the driver was told: --return-delay-us, \
         [bus] return_delay_us)",
        if early == 1 { "y" } else { "ies" }
    )
}

/// Everything a bus operation can report. Per-servo variants carry the servo id; nothing is ever returned as data that
/// did not arrive in this transaction.
#[derive(Debug, thiserror::Error)]
pub enum ServoError {
    /// `early`: replies in the same transaction that came sooner than the wire allows (named in the message: the
    /// usual cause is servos set to a shorter return delay than the driver was told).
    #[error("servo {id}: no reply to {op} within {:.2} ms{}", timeout.as_secs_f64() * 1e3, early_hint(*early))]
    Timeout { id: u8, op: &'static str, timeout: Duration, early: u32 },
    #[error("servo {id}: reply to {op} truncated ({got} bytes of a frame arrived before the deadline)")]
    Truncated { id: u8, op: &'static str, got: usize },
    #[error("servo {id}: corrupted reply to {op} ({source}); noise on the bus, or two servos sharing id {id}")]
    Corrupt { id: u8, op: &'static str, source: DecodeError },
    #[error("servo {id}: {op}: servo reports {bits}")]
    Fault { id: u8, op: &'static str, bits: StatusBits, data: Vec<u8> },
    #[error("servo {id}: unexpected reply to {op}: {detail}")]
    Protocol { id: u8, op: &'static str, detail: String },
    #[error("servo {id}: two replies to one {op}: two servos share id {id}, or a late reply of an earlier request")]
    DuplicateId { id: u8, op: &'static str },
    #[error("invalid request, nothing sent: {0}")]
    Encode(#[from] EncodeError),
    #[error("servo {id}: invalid value, nothing sent: {source}")]
    Value { id: u8, source: ValueError },
    #[error("servo {id}: unknown register '{name}' (see `humanoid servo read --help` for the table)")]
    UnknownRegister { id: u8, name: String },
    #[error("servo {id}: {register} is read-only")]
    ReadOnly { id: u8, register: &'static str },
    #[error("servo {id}: {register} is in EEPROM and the servo is locked; unlock it first (lock = 0)")]
    EepromLocked { id: u8, register: &'static str },
    #[error("servo {id}: verify failed: {register} reads {read} after writing {wrote}")]
    Verify { id: u8, register: &'static str, wrote: i32, read: i32 },
    #[error("id {id} is already used by a servo on this bus")]
    IdInUse { id: u8 },
    #[error(
        "servo {id}: present position {position} is too far from the middle for the homing offset (|offset| <= 2047)"
    )]
    OffsetRange { id: u8, position: i32 },
    #[error(
        "baud rate {0} is not one the STS3215 supports (1000000, 500000, 250000, 128000, 115200, 76800, 57600, 38400)"
    )]
    BadBaud(u32),
    #[error("{port}: {detail}")]
    Port { port: String, detail: String },
    #[error("{port}: I/O error: {source}")]
    Io { port: String, source: std::io::Error },
    #[error("{backend} backend: {detail}")]
    Backend { backend: &'static str, detail: String },
    #[error("{backend} backend does not support {op}")]
    Unsupported { backend: &'static str, op: &'static str },
}

impl ServoError {
    /// The servo this error is about, if it is about one.
    pub fn servo_id(&self) -> Option<u8> {
        use ServoError::*;
        match self {
            Timeout { id, .. }
            | Truncated { id, .. }
            | Corrupt { id, .. }
            | Fault { id, .. }
            | Protocol { id, .. }
            | DuplicateId { id, .. }
            | Value { id, .. }
            | UnknownRegister { id, .. }
            | ReadOnly { id, .. }
            | EepromLocked { id, .. }
            | Verify { id, .. }
            | IdInUse { id }
            | OffsetRange { id, .. } => Some(*id),
            _ => None,
        }
    }

    /// True for errors of the link (nothing or garbage arrived), where a retry may help.
    pub fn is_transient(&self) -> bool {
        matches!(self, ServoError::Timeout { .. } | ServoError::Truncated { .. } | ServoError::Corrupt { .. })
    }
}
