//! Streaming frame decoder: bytes in, checked frames out.
//!
//! Resynchronises on `FF FF` after garbage, rejects bad checksums and impossible lengths, and never yields a frame whose
//! checksum is wrong. A rejected frame gives back all but its first byte, so a good frame that starts inside a broken one
//! is still found. Bounded memory, no allocation, no panic on any input.

use heapless::Vec;

use crate::protocol::{HEADER, MAX_LEN, MAX_PACKET, MAX_PARAMS, checksum};
use crate::status::StatusBits;

/// Bytes buffered at most; with at least one whole packet's worth buffered, [`Decoder::next`] always makes progress.
pub const BUFFER: usize = 2 * MAX_PACKET;

/// One checked frame, either direction: `code` is the instruction (request) or the error byte (status).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub id: u8,
    pub code: u8,
    pub params: Vec<u8, MAX_PARAMS>,
}

impl Frame {
    /// The servo's error bits when this is a status packet.
    pub fn status_bits(&self) -> StatusBits {
        StatusBits::from_bits_retain(self.code)
    }

    /// Bytes this frame takes on the wire.
    pub fn wire_len(&self) -> usize {
        crate::protocol::packet_len(self.params.len())
    }

    /// True when this frame is byte for byte the packet `request` — what a half-duplex adapter without echo suppression
    /// hands back before the servo's reply.
    pub fn is_echo_of(&self, request: &[u8]) -> bool {
        request.len() == self.wire_len()
            && request.len() >= 6
            && request[..2] == HEADER
            && request[2] == self.id
            && request[4] == self.code
            && request[5..request.len() - 1] == self.params[..]
    }
}

/// A rejected frame. The decoder has already dropped the offending bytes and goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("bad checksum from id {id}: got 0x{got:02X}, expected 0x{expected:02X}")]
    Checksum { id: u8, got: u8, expected: u8 },
    #[error("impossible length {len} from id {id} (allowed 2..={max})")]
    BadLength { id: u8, len: u8, max: u8 },
}

/// Streaming decoder. Feed with [`push`](Self::push), drain with [`next`](Self::next) until it returns `None`.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: Vec<u8, BUFFER>,
    max_len: u8,
    skipped: usize,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    pub const fn new() -> Self {
        Self { buf: Vec::new(), max_len: MAX_LEN as u8, skipped: 0 }
    }

    /// Sets the largest LEN byte accepted. A master that knows the reply size rejects a corrupted length at once instead
    /// of waiting for bytes that will never come (and swallowing the next servo's reply into it).
    pub fn set_max_len(&mut self, max_len: u8) {
        self.max_len = max_len.max(2);
    }

    pub fn max_len(&self) -> u8 {
        self.max_len
    }

    /// Accepts as many bytes as fit and returns how many it took. Call [`next`](Self::next) until `None`, then push the
    /// rest.
    pub fn push(&mut self, bytes: &[u8]) -> usize {
        let n = bytes.len().min(BUFFER - self.buf.len());
        let _ = self.buf.extend_from_slice(&bytes[..n]);
        n
    }

    /// Bytes buffered but not yet part of a complete frame (a truncated packet at a timeout shows here).
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Garbage bytes skipped while hunting for a header since creation.
    pub fn skipped(&self) -> usize {
        self.skipped
    }

    /// Drops everything buffered.
    pub fn clear(&mut self) {
        self.buf.clear();
    }

    fn drop_front(&mut self, n: usize) {
        let n = n.min(self.buf.len());
        self.buf.copy_within(n.., 0);
        self.buf.truncate(self.buf.len() - n);
    }

    /// The next complete frame or rejection, or `None` when more bytes are needed.
    #[allow(clippy::should_implement_trait)] // not an Iterator: `None` means "feed me", not "finished"
    pub fn next(&mut self) -> Option<Result<Frame, DecodeError>> {
        loop {
            // Hunt for the header.
            let start = self.buf.windows(2).position(|w| w == HEADER);
            match start {
                None => {
                    // Keep a trailing 0xFF: it may be the first header byte.
                    let keep = usize::from(self.buf.last() == Some(&0xFF));
                    let drop = self.buf.len() - keep;
                    self.skipped += drop;
                    self.drop_front(drop);
                    return None;
                }
                Some(i) if i > 0 => {
                    self.skipped += i;
                    self.drop_front(i);
                }
                Some(_) => {}
            }
            if self.buf.len() < 4 {
                return None;
            }
            let id = self.buf[2];
            if id == 0xFF {
                // `FF FF FF`: the header is one byte later.
                self.skipped += 1;
                self.drop_front(1);
                continue;
            }
            let len = self.buf[3];
            if len < 2 || len > self.max_len {
                self.skipped += 2;
                self.drop_front(2);
                return Some(Err(DecodeError::BadLength { id, len, max: self.max_len }));
            }
            let total = 4 + len as usize;
            if self.buf.len() < total {
                return None;
            }
            let code = self.buf[4];
            let params = &self.buf[5..total - 1];
            let got = self.buf[total - 1];
            let expected = checksum(id, len, code, params);
            if got != expected {
                self.skipped += 1;
                self.drop_front(1);
                return Some(Err(DecodeError::Checksum { id, got, expected }));
            }
            let mut p = Vec::new();
            let _ = p.extend_from_slice(params);
            self.drop_front(total);
            return Some(Ok(Frame { id, code, params: p }));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol;

    fn decode_all(bytes: &[u8]) -> (std::vec::Vec<Frame>, std::vec::Vec<DecodeError>) {
        let mut d = Decoder::new();
        let (mut frames, mut errs) = (std::vec::Vec::new(), std::vec::Vec::new());
        let mut rest = bytes;
        loop {
            let n = d.push(rest);
            rest = &rest[n..];
            while let Some(ev) = d.next() {
                match ev {
                    Ok(f) => frames.push(f),
                    Err(e) => errs.push(e),
                }
            }
            if rest.is_empty() {
                break;
            }
        }
        (frames, errs)
    }

    #[test]
    fn hardware_md_reply() {
        let (f, e) = decode_all(&[0xFF, 0xFF, 0x01, 0x04, 0x00, 0x18, 0x05, 0xDD]);
        assert!(e.is_empty());
        assert_eq!(f[0].id, 1);
        assert_eq!(u16::from_le_bytes([f[0].params[0], f[0].params[1]]), 0x0518);
    }

    #[test]
    fn resync_after_garbage_and_ff_runs() {
        let mut s = std::vec![0x00, 0x13, 0xFF, 0x42, 0xFF, 0xFF, 0xFF];
        s.extend_from_slice(&protocol::ping(7).unwrap());
        let (f, e) = decode_all(&s);
        assert!(e.is_empty(), "{e:?}");
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].id, 7);
    }

    #[test]
    fn bad_checksum_rejected_and_next_frame_found() {
        let mut a = protocol::read(1, 0x38, 2).unwrap();
        let last = a.len() - 1;
        a[last] ^= 0x55;
        let mut s = std::vec::Vec::from(a.as_slice());
        s.extend_from_slice(&protocol::ping(2).unwrap());
        let (f, e) = decode_all(&s);
        assert_eq!(e.len(), 1);
        assert!(matches!(e[0], DecodeError::Checksum { id: 1, .. }));
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].id, 2);
    }

    #[test]
    fn frame_inside_a_broken_frame_is_found() {
        // A header with a huge (corrupt) length, immediately followed by a real frame.
        let mut s = std::vec![0xFF, 0xFF, 0x05, 0x30];
        s.extend_from_slice(&protocol::status(3, 0, &[1, 2]).unwrap());
        let mut d = Decoder::new();
        d.set_max_len(4);
        d.push(&s);
        assert!(matches!(d.next(), Some(Err(DecodeError::BadLength { len: 0x30, .. }))));
        let f = d.next().unwrap().unwrap();
        assert_eq!(f.id, 3);
    }

    #[test]
    fn impossible_lengths() {
        let (f, e) = decode_all(&[0xFF, 0xFF, 0x01, 0x01, 0x00, 0xFD]);
        assert!(f.is_empty());
        assert!(matches!(e[0], DecodeError::BadLength { len: 1, .. }));
    }

    #[test]
    fn echo_is_recognised() {
        let req = protocol::read(1, 0x38, 2).unwrap();
        let (f, _) = decode_all(&req);
        assert!(f[0].is_echo_of(&req));
        let reply = protocol::status(1, 0, &[0x38, 0x02]).unwrap();
        let (g, _) = decode_all(&reply);
        assert!(!g[0].is_echo_of(&req));
    }

    #[test]
    fn byte_at_a_time() {
        let p = protocol::sync_read(0x38, 6, &[1, 2, 3]).unwrap();
        let mut d = Decoder::new();
        for (i, b) in p.iter().enumerate() {
            d.push(&[*b]);
            let r = d.next();
            if i + 1 < p.len() {
                assert!(r.is_none());
            } else {
                assert_eq!(r.unwrap().unwrap().code, 0x82);
            }
        }
    }
}
