//! Packet framing and encoding of every STS instruction.
//!
//! Instruction: `FF FF ID LEN INSTR P1..Pn CHK`, status: `FF FF ID LEN ERR P1..Pn CHK`, with `LEN = n + 2` and
//! `CHK = !(ID + LEN + INSTR/ERR + ΣP)`. Both directions share one frame layout, so one encoder and one decoder
//! serve the master (driver) and the slave (simulated firmware).

use heapless::Vec;

/// The two header bytes of every packet.
pub const HEADER: [u8; 2] = [0xFF, 0xFF];
/// Broadcast id: every servo executes, none replies (except to SYNC_READ, in list order).
pub const BROADCAST_ID: u8 = 0xFE;
/// Highest addressable servo id.
pub const MAX_ID: u8 = 252;
/// The LEN byte's largest value.
pub const MAX_LEN: usize = 255;
/// Most parameter bytes one packet can carry (`LEN - 2`).
pub const MAX_PARAMS: usize = MAX_LEN - 2;
/// Largest packet on the wire: header, id, len and `LEN` bytes.
pub const MAX_PACKET: usize = 4 + MAX_LEN;
/// Bytes of framing around the parameters (header 2, id, len, code, checksum).
pub const OVERHEAD: usize = 6;

/// An encoded packet, ready for the wire.
pub type PacketBuf = Vec<u8, MAX_PACKET>;

/// Instruction codes of the STS/SMS protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Instruction {
    Ping = 0x01,
    Read = 0x02,
    Write = 0x03,
    RegWrite = 0x04,
    Action = 0x05,
    /// Factory reset of the control table (the vendor calls it RESET on some series).
    Restore = 0x06,
    Reboot = 0x08,
    /// Reset of the position calibration / state (0x0A).
    Reset = 0x0A,
    SyncRead = 0x82,
    SyncWrite = 0x83,
}

impl Instruction {
    /// Every instruction, for exhaustive tests and tools.
    pub const ALL: [Instruction; 10] = [
        Instruction::Ping,
        Instruction::Read,
        Instruction::Write,
        Instruction::RegWrite,
        Instruction::Action,
        Instruction::Restore,
        Instruction::Reboot,
        Instruction::Reset,
        Instruction::SyncRead,
        Instruction::SyncWrite,
    ];

    pub const fn code(self) -> u8 {
        self as u8
    }

    pub const fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0x01 => Self::Ping,
            0x02 => Self::Read,
            0x03 => Self::Write,
            0x04 => Self::RegWrite,
            0x05 => Self::Action,
            0x06 => Self::Restore,
            0x08 => Self::Reboot,
            0x0A => Self::Reset,
            0x82 => Self::SyncRead,
            0x83 => Self::SyncWrite,
            _ => return None,
        })
    }

    pub const fn name(self) -> &'static str {
        match self {
            Self::Ping => "PING",
            Self::Read => "READ",
            Self::Write => "WRITE",
            Self::RegWrite => "REG_WRITE",
            Self::Action => "ACTION",
            Self::Restore => "RESTORE",
            Self::Reboot => "REBOOT",
            Self::Reset => "RESET",
            Self::SyncRead => "SYNC_READ",
            Self::SyncWrite => "SYNC_WRITE",
        }
    }
}

/// Why a packet could not be encoded. Nothing is put on the wire in that case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("servo id {0} is out of range (0..=252, or 254 for broadcast)")]
    BadId(u8),
    #[error("{instruction} cannot be sent to the broadcast id")]
    BroadcastNotAllowed { instruction: &'static str },
    #[error("packet needs {params} parameter bytes, more than the {max} one LEN byte allows")]
    TooLong { params: usize, max: usize },
    #[error("a read or sync entry of 0 bytes is meaningless")]
    ZeroLength,
    #[error("sync write entry for servo {id} has {got} data bytes, expected {expected}")]
    SyncDataLength { id: u8, expected: usize, got: usize },
    #[error("servo id {0} appears twice in one sync request")]
    DuplicateId(u8),
    #[error("a sync request needs at least one servo")]
    NoServos,
}

/// Checksum of a frame body: `!(id + len + code + Σparams) & 0xFF`.
pub fn checksum(id: u8, len: u8, code: u8, params: &[u8]) -> u8 {
    let mut sum = id.wrapping_add(len).wrapping_add(code);
    for &p in params {
        sum = sum.wrapping_add(p);
    }
    !sum
}

/// Length on the wire of a packet with `params` parameter bytes.
pub const fn packet_len(params: usize) -> usize {
    OVERHEAD + params
}

fn check_id(id: u8) -> Result<(), EncodeError> {
    if id <= MAX_ID || id == BROADCAST_ID { Ok(()) } else { Err(EncodeError::BadId(id)) }
}

fn check_unicast(id: u8, instruction: Instruction) -> Result<(), EncodeError> {
    check_id(id)?;
    if id == BROADCAST_ID {
        return Err(EncodeError::BroadcastNotAllowed { instruction: instruction.name() });
    }
    Ok(())
}

/// Encodes a frame from its parts. `code` is an instruction (master) or an error byte (slave).
///
/// Parameters arrive as several slices so callers never need a scratch buffer.
pub fn encode_parts(id: u8, code: u8, parts: &[&[u8]]) -> Result<PacketBuf, EncodeError> {
    check_id(id)?;
    let n: usize = parts.iter().map(|p| p.len()).sum();
    if n > MAX_PARAMS {
        return Err(EncodeError::TooLong { params: n, max: MAX_PARAMS });
    }
    let len = (n + 2) as u8;
    let mut out = PacketBuf::new();
    // Capacity is MAX_PACKET and n <= MAX_PARAMS, so these pushes cannot fail; ignore the Results without panicking.
    let _ = out.extend_from_slice(&HEADER);
    let _ = out.push(id);
    let _ = out.push(len);
    let _ = out.push(code);
    let mut sum = id.wrapping_add(len).wrapping_add(code);
    for part in parts {
        let _ = out.extend_from_slice(part);
        for &b in *part {
            sum = sum.wrapping_add(b);
        }
    }
    let _ = out.push(!sum);
    Ok(out)
}

/// Encodes a frame with one parameter slice.
pub fn encode(id: u8, code: u8, params: &[u8]) -> Result<PacketBuf, EncodeError> {
    encode_parts(id, code, &[params])
}

/// PING: answered by a status packet with no parameters.
pub fn ping(id: u8) -> Result<PacketBuf, EncodeError> {
    check_id(id)?;
    encode(id, Instruction::Ping.code(), &[])
}

/// READ `len` bytes from `addr`.
pub fn read(id: u8, addr: u8, len: u8) -> Result<PacketBuf, EncodeError> {
    check_unicast(id, Instruction::Read)?;
    if len == 0 {
        return Err(EncodeError::ZeroLength);
    }
    encode(id, Instruction::Read.code(), &[addr, len])
}

/// WRITE `data` at `addr`, executed at once.
pub fn write(id: u8, addr: u8, data: &[u8]) -> Result<PacketBuf, EncodeError> {
    if data.is_empty() {
        return Err(EncodeError::ZeroLength);
    }
    encode_parts(id, Instruction::Write.code(), &[&[addr], data])
}

/// REG_WRITE: stage `data` at `addr` until ACTION.
pub fn reg_write(id: u8, addr: u8, data: &[u8]) -> Result<PacketBuf, EncodeError> {
    if data.is_empty() {
        return Err(EncodeError::ZeroLength);
    }
    encode_parts(id, Instruction::RegWrite.code(), &[&[addr], data])
}

/// ACTION: execute staged REG_WRITEs (usually broadcast).
pub fn action(id: u8) -> Result<PacketBuf, EncodeError> {
    encode(id, Instruction::Action.code(), &[])
}

/// RESTORE: factory defaults of the control table.
pub fn restore(id: u8) -> Result<PacketBuf, EncodeError> {
    encode(id, Instruction::Restore.code(), &[])
}

/// REBOOT the servo's firmware.
pub fn reboot(id: u8) -> Result<PacketBuf, EncodeError> {
    encode(id, Instruction::Reboot.code(), &[])
}

/// RESET (0x0A).
pub fn reset(id: u8) -> Result<PacketBuf, EncodeError> {
    encode(id, Instruction::Reset.code(), &[])
}

fn check_ids(ids: &[u8]) -> Result<(), EncodeError> {
    if ids.is_empty() {
        return Err(EncodeError::NoServos);
    }
    for (i, &id) in ids.iter().enumerate() {
        if id > MAX_ID {
            return Err(EncodeError::BadId(id));
        }
        if ids[..i].contains(&id) {
            return Err(EncodeError::DuplicateId(id));
        }
    }
    Ok(())
}

/// SYNC_READ `len` bytes at `addr` from each of `ids`; each servo answers with its own status packet, in list order.
pub fn sync_read(addr: u8, len: u8, ids: &[u8]) -> Result<PacketBuf, EncodeError> {
    if len == 0 {
        return Err(EncodeError::ZeroLength);
    }
    check_ids(ids)?;
    encode_parts(BROADCAST_ID, Instruction::SyncRead.code(), &[&[addr, len], ids])
}

/// SYNC_WRITE `len` bytes at `addr` to each servo of `entries` (`(id, data)`, `data.len() == len`). No replies.
pub fn sync_write(addr: u8, len: u8, entries: &[(u8, &[u8])]) -> Result<PacketBuf, EncodeError> {
    if len == 0 {
        return Err(EncodeError::ZeroLength);
    }
    if entries.is_empty() {
        return Err(EncodeError::NoServos);
    }
    let n = 2 + entries.len() * (len as usize + 1);
    if n > MAX_PARAMS {
        return Err(EncodeError::TooLong { params: n, max: MAX_PARAMS });
    }
    for (i, (id, data)) in entries.iter().enumerate() {
        if *id > MAX_ID {
            return Err(EncodeError::BadId(*id));
        }
        if entries[..i].iter().any(|(other, _)| other == id) {
            return Err(EncodeError::DuplicateId(*id));
        }
        if data.len() != len as usize {
            return Err(EncodeError::SyncDataLength { id: *id, expected: len as usize, got: data.len() });
        }
    }
    let mut params: Vec<u8, MAX_PARAMS> = Vec::new();
    let _ = params.extend_from_slice(&[addr, len]);
    for (id, data) in entries {
        let _ = params.push(*id);
        let _ = params.extend_from_slice(data);
    }
    encode(BROADCAST_ID, Instruction::SyncWrite.code(), &params)
}

/// A status packet (the slave's answer): error byte and parameters.
pub fn status(id: u8, error: u8, params: &[u8]) -> Result<PacketBuf, EncodeError> {
    check_unicast(id, Instruction::Ping)?;
    encode(id, error, params)
}

/// A request as the slave sees it: the structure of an instruction packet checked, nothing executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request<'a> {
    Ping,
    Read { addr: u8, len: u8 },
    Write { addr: u8, data: &'a [u8] },
    RegWrite { addr: u8, data: &'a [u8] },
    Action,
    Restore,
    Reboot,
    Reset,
    SyncRead { addr: u8, len: u8, ids: &'a [u8] },
    SyncWrite { addr: u8, len: u8, data: &'a [u8] },
}

/// Why a well-framed packet is not a valid request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    #[error("unknown instruction 0x{0:02X}")]
    UnknownInstruction(u8),
    #[error("{instruction} with {got} parameter bytes is malformed")]
    BadParams { instruction: &'static str, got: usize },
}

impl<'a> Request<'a> {
    /// Parses the parameters of an instruction packet.
    pub fn parse(code: u8, params: &'a [u8]) -> Result<Self, RequestError> {
        let instr = Instruction::from_code(code).ok_or(RequestError::UnknownInstruction(code))?;
        let bad = || RequestError::BadParams { instruction: instr.name(), got: params.len() };
        Ok(match instr {
            Instruction::Ping
            | Instruction::Action
            | Instruction::Restore
            | Instruction::Reboot
            | Instruction::Reset => {
                if !params.is_empty() {
                    return Err(bad());
                }
                match instr {
                    Instruction::Ping => Request::Ping,
                    Instruction::Action => Request::Action,
                    Instruction::Restore => Request::Restore,
                    Instruction::Reboot => Request::Reboot,
                    _ => Request::Reset,
                }
            }
            Instruction::Read => match params {
                [addr, len] if *len > 0 => Request::Read { addr: *addr, len: *len },
                _ => return Err(bad()),
            },
            Instruction::Write | Instruction::RegWrite => match params {
                [addr, data @ ..] if !data.is_empty() => {
                    if instr == Instruction::Write {
                        Request::Write { addr: *addr, data }
                    } else {
                        Request::RegWrite { addr: *addr, data }
                    }
                }
                _ => return Err(bad()),
            },
            Instruction::SyncRead => match params {
                [addr, len, ids @ ..] if *len > 0 && !ids.is_empty() => {
                    Request::SyncRead { addr: *addr, len: *len, ids }
                }
                _ => return Err(bad()),
            },
            Instruction::SyncWrite => match params {
                [addr, len, data @ ..] if *len > 0 && !data.is_empty() && data.len() % (*len as usize + 1) == 0 => {
                    Request::SyncWrite { addr: *addr, len: *len, data }
                }
                _ => return Err(bad()),
            },
        })
    }

    /// For SYNC_WRITE: the data addressed to `id`, if the packet has an entry for it.
    pub fn sync_write_entry(&self, id: u8) -> Option<&'a [u8]> {
        match *self {
            Request::SyncWrite { len, data, .. } => {
                data.chunks_exact(len as usize + 1).find(|c| c[0] == id).map(|c| &c[1..])
            }
            _ => None,
        }
    }

    /// For SYNC_READ: the position of `id` in the list (its reply slot).
    pub fn sync_read_slot(&self, id: u8) -> Option<usize> {
        match *self {
            Request::SyncRead { ids, .. } => ids.iter().position(|&i| i == id),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hardware_md_vectors() {
        assert_eq!(ping(1).unwrap().as_slice(), &[0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFB]);
        assert_eq!(read(1, 0x38, 2).unwrap().as_slice(), &[0xFF, 0xFF, 0x01, 0x04, 0x02, 0x38, 0x02, 0xBE]);
        // The status reply of the same vector: position 0x0518.
        assert_eq!(status(1, 0, &[0x18, 0x05]).unwrap().as_slice(), &[0xFF, 0xFF, 0x01, 0x04, 0x00, 0x18, 0x05, 0xDD]);
    }

    #[test]
    fn sync_write_layout() {
        let p = sync_write(0x2A, 2, &[(1, &[0x00, 0x08]), (2, &[0xFF, 0x07])]).unwrap();
        // LEN = (L+1)*N + 4
        assert_eq!(p[3] as usize, 3 * 2 + 4);
        assert_eq!(&p[..7], &[0xFF, 0xFF, 0xFE, 10, 0x83, 0x2A, 2]);
        assert_eq!(p.len(), packet_len(2 + 6));
    }

    #[test]
    fn eighteen_servo_sync_write_fits_only_up_to_l12() {
        let ids: [u8; 18] = core::array::from_fn(|i| i as u8 + 1);
        let data = [0u8; 13];
        let entries12: heapless::Vec<(u8, &[u8]), 18> = ids.iter().map(|&i| (i, &data[..12])).collect();
        assert!(sync_write(0x2A, 12, &entries12).is_ok());
        let entries13: heapless::Vec<(u8, &[u8]), 18> = ids.iter().map(|&i| (i, &data[..13])).collect();
        assert!(matches!(sync_write(0x2A, 13, &entries13), Err(EncodeError::TooLong { .. })));
    }

    #[test]
    fn invalid_inputs_are_errors() {
        assert_eq!(read(253, 0, 1), Err(EncodeError::BadId(253)));
        assert!(matches!(read(BROADCAST_ID, 0, 1), Err(EncodeError::BroadcastNotAllowed { .. })));
        assert_eq!(read(1, 0, 0), Err(EncodeError::ZeroLength));
        assert_eq!(sync_read(0x38, 2, &[1, 2, 1]), Err(EncodeError::DuplicateId(1)));
        assert_eq!(sync_read(0x38, 2, &[]), Err(EncodeError::NoServos));
        assert!(matches!(sync_write(0x2A, 2, &[(1, &[1])]), Err(EncodeError::SyncDataLength { .. })));
        assert!(matches!(write(1, 0, &[0; 253]), Err(EncodeError::TooLong { .. })));
    }

    #[test]
    fn request_parse_roundtrip() {
        let p = sync_read(0x38, 6, &[3, 1, 2]).unwrap();
        let r = Request::parse(p[4], &p[5..p.len() - 1]).unwrap();
        assert_eq!(r, Request::SyncRead { addr: 0x38, len: 6, ids: &[3, 1, 2] });
        assert_eq!(r.sync_read_slot(2), Some(2));
        let p = sync_write(0x2A, 2, &[(4, &[1, 2]), (5, &[3, 4])]).unwrap();
        let r = Request::parse(p[4], &p[5..p.len() - 1]).unwrap();
        assert_eq!(r.sync_write_entry(5), Some(&[3u8, 4][..]));
        assert_eq!(r.sync_write_entry(6), None);
        assert!(Request::parse(0x03, &[0x2A]).is_err());
        assert!(Request::parse(0x99, &[]).is_err());
    }
}
