//! CDR as ROS 2 puts it on the wire and in bags: XCDR1 ("plain CDR"), little-endian, behind the 4-byte
//! encapsulation header `00 01 00 00`, alignment measured from the first byte after it. The body is the
//! `cdr-encoding` crate's (the serde CDR that rustdds and ros2-client use); this module adds the header, the
//! trailing-padding rule and errors that say where a payload went wrong.
//!
//! Measured against the hand-written serializer it replaced (`cargo run --release -p msgs --example cdr_timing`,
//! µs per message, encode / decode, before → after): 640×480 rgb8 Image 19 / 18 → 21 / 20; 20 000-point
//! PointCloud2 5.9 / 5.7 → 7 / 6.5 (one copy of the byte sequence either way); JointState of 18 joints
//! 0.25 / 0.43 → 0.26 / 1.2 (its sequences grow without a size hint); Imu and TFMessage within 0.1. What the crate
//! does not do, this module does: the header, no more than three bytes after the message, a byte sequence longer
//! than a `uint32` length refused. Strings without their NUL are accepted (it logs a warning), as rosbag2's readers
//! accept them.
//!
//! Fields map from serde: structs and tuples are their fields in order, `Vec<T>` is a sequence (`uint32` count),
//! `String` a string (`uint32` length counting the NUL), `[T; N]` (through [`array`]) a fixed array, `Vec<u8>`
//! through [`bytes`] a byte sequence copied in one go (serde's default would write it byte by byte).

use byteorder::LittleEndian;
use cdr_encoding::{CdrDeserializer, CdrSerializer};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// The encapsulation header ROS 2 writes: representation `CDR_LE` (`00 01`), options `00 00`.
pub const ENCAPSULATION_CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// A CDR encoding or decoding failure; offsets count from the first byte after the encapsulation header.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    #[error("payload of {len} bytes is shorter than the 4-byte encapsulation header")]
    NoHeader { len: usize },
    #[error("encapsulation header {found:02x?} is not CDR little-endian (00 01 ..)")]
    Encapsulation { found: [u8; 4] },
    #[error(
        "payload of {len} bytes ends inside the message, after byte {offset} (cut off, or a length field larger than the bytes left)"
    )]
    Truncated { offset: usize, len: usize },
    #[error("{trailing} unread bytes after the message at byte {offset} (at most 3 bytes of padding are allowed)")]
    Trailing { offset: usize, trailing: usize },
    #[error("bool at byte {offset} has value {value} (must be 0 or 1)")]
    BadBool { offset: usize, value: u8 },
    #[error("string ending at byte {offset} is not UTF-8")]
    BadString { offset: usize },
    #[error("length {len} does not fit the CDR uint32 length field")]
    TooLong { len: usize },
    #[error("after byte {offset}: {reason}")]
    Decode { offset: usize, reason: String },
    #[error("{0}")]
    Encode(String),
}

/// Encodes `value` as a complete ROS 2 CDR payload (header included).
pub fn to_vec<T: Serialize + ?Sized>(value: &T) -> Result<Vec<u8>, CdrError> {
    let mut out = Vec::with_capacity(256);
    to_writer(value, &mut out)?;
    Ok(out)
}

/// Encodes `value` into `out` (cleared first), reusing its allocation.
pub fn to_writer<T: Serialize + ?Sized>(value: &T, out: &mut Vec<u8>) -> Result<(), CdrError> {
    out.clear();
    out.extend_from_slice(&ENCAPSULATION_CDR_LE);
    // A serializer of its own counts from 0: alignment is relative to the byte after the header.
    let mut ser = CdrSerializer::<_, LittleEndian>::new(&mut *out);
    value.serialize(&mut ser).map_err(|e| CdrError::Encode(e.to_string()))
}

/// Decodes a complete ROS 2 CDR payload (header included) into `T`.
pub fn from_slice<T: DeserializeOwned>(payload: &[u8]) -> Result<T, CdrError> {
    if payload.len() < 4 {
        return Err(CdrError::NoHeader { len: payload.len() });
    }
    let header = [payload[0], payload[1], payload[2], payload[3]];
    // Representation identifier 0x0001 = CDR_LE (PLAIN_CDR little-endian). Options may carry a padding count.
    if header[0] != 0x00 || header[1] != 0x01 {
        return Err(CdrError::Encapsulation { found: header });
    }
    let body = &payload[4..];
    let mut de = CdrDeserializer::<LittleEndian>::new(body);
    let value = T::deserialize(&mut de).map_err(|e| {
        let offset = de.bytes_consumed();
        match e {
            cdr_encoding::Error::Eof => CdrError::Truncated { offset, len: body.len() },
            cdr_encoding::Error::BadBoolean(value) => CdrError::BadBool { offset: offset.saturating_sub(1), value },
            cdr_encoding::Error::BadUTF8(_) => CdrError::BadString { offset },
            e => CdrError::Decode { offset, reason: e.to_string() },
        }
    })?;
    // Up to three bytes of alignment padding may follow (whether or not the options announce them); no more.
    let offset = de.bytes_consumed();
    let trailing = body.len() - offset;
    if trailing > 3 {
        return Err(CdrError::Trailing { offset, trailing });
    }
    Ok(value)
}

/// `#[serde(with = "msgs::cdr::bytes")]` for a `Vec<u8>` that is a ROS `uint8[]`: written and read in one copy
/// instead of element by element (the bytes of a point cloud or an image).
pub mod bytes {
    use serde::de::{self, SeqAccess, Visitor};
    use serde::{Deserializer, Serializer};
    use std::fmt;

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        // cdr-encoding would truncate the length to 32 bits without a word.
        if u32::try_from(v.len()).is_err() {
            return Err(serde::ser::Error::custom(super::CdrError::TooLong { len: v.len() }));
        }
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        d.deserialize_byte_buf(BytesVisitor)
    }

    struct BytesVisitor;

    impl<'de> Visitor<'de> for BytesVisitor {
        type Value = Vec<u8>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a byte sequence")
        }
        fn visit_bytes<E: de::Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
            Ok(v.to_vec())
        }
        fn visit_byte_buf<E: de::Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
            Ok(v)
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<u8>, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 20));
            while let Some(b) = seq.next_element::<u8>()? {
                out.push(b);
            }
            Ok(out)
        }
    }
}

/// `#[serde(with = "msgs::cdr::array")]` for a fixed ROS array `T[N]` of any length (serde's own impls stop at 32,
/// and `float64[36]` covariances are longer).
pub mod array {
    use serde::de::{self, Deserialize, SeqAccess, Visitor};
    use serde::ser::SerializeTuple;
    use serde::{Deserializer, Serialize, Serializer};
    use std::fmt;
    use std::marker::PhantomData;

    pub fn serialize<S: Serializer, T: Serialize, const N: usize>(v: &[T; N], s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(N)?;
        for x in v {
            t.serialize_element(x)?;
        }
        t.end()
    }

    pub fn deserialize<'de, D, T, const N: usize>(d: D) -> Result<[T; N], D::Error>
    where
        D: Deserializer<'de>,
        T: Deserialize<'de> + Copy + Default,
    {
        d.deserialize_tuple(N, ArrayVisitor::<T, N>(PhantomData))
    }

    struct ArrayVisitor<T, const N: usize>(PhantomData<T>);

    impl<'de, T: Deserialize<'de> + Copy + Default, const N: usize> Visitor<'de> for ArrayVisitor<T, N> {
        type Value = [T; N];
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "an array of {N} elements")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<[T; N], A::Error> {
            let mut out = [T::default(); N];
            for (i, slot) in out.iter_mut().enumerate() {
                *slot = seq.next_element()?.ok_or_else(|| de::Error::invalid_length(i, &self))?;
            }
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::{Deserialize, Serialize};

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Mixed {
        a: u8,
        b: f64,
        c: String,
        d: Vec<u16>,
        #[serde(with = "array")]
        e: [f64; 3],
        f: bool,
        g: i32,
        #[serde(with = "bytes")]
        h: Vec<u8>,
    }

    fn sample() -> Mixed {
        Mixed { a: 7, b: 1.5, c: "ab".into(), d: vec![1, 2], e: [1.0, 2.0, 3.0], f: true, g: -2, h: vec![9, 8, 7] }
    }

    #[test]
    fn layout_follows_xcdr1_alignment() {
        let bytes = to_vec(&sample()).expect("encodes");
        let mut want = vec![0x00, 0x01, 0x00, 0x00];
        want.push(7); // a at 0
        want.extend([0; 7]); // pad to 8
        want.extend(1.5f64.to_le_bytes()); // b at 8
        want.extend(3u32.to_le_bytes()); // c length (with NUL) at 16
        want.extend(b"ab\0"); // 20..23
        want.push(0); // pad to 24
        want.extend(2u32.to_le_bytes()); // d count at 24
        want.extend(1u16.to_le_bytes());
        want.extend(2u16.to_le_bytes()); // ends at 32
        for x in [1.0f64, 2.0, 3.0] {
            want.extend(x.to_le_bytes()); // e at 32, no length prefix
        }
        want.push(1); // f at 56
        want.extend([0; 3]);
        want.extend((-2i32).to_le_bytes()); // g at 60
        want.extend(3u32.to_le_bytes()); // h count at 64
        want.extend([9, 8, 7]);
        assert_eq!(bytes, want);
    }

    #[test]
    fn roundtrip_and_padding_tolerance() {
        let mut bytes = to_vec(&sample()).expect("encodes");
        assert_eq!(from_slice::<Mixed>(&bytes).expect("decodes"), sample());
        bytes.push(0); // one byte of padding, as some writers add
        assert_eq!(from_slice::<Mixed>(&bytes).expect("decodes with padding"), sample());
        bytes.extend([0, 0, 0]);
        assert!(matches!(from_slice::<Mixed>(&bytes), Err(CdrError::Trailing { .. })));
    }

    #[test]
    fn rejects_bad_input_with_its_value() {
        let bytes = to_vec(&sample()).expect("encodes");
        let mut be = bytes.clone();
        be[1] = 0x00;
        assert_eq!(from_slice::<Mixed>(&be), Err(CdrError::Encapsulation { found: [0, 0, 0, 0] }));
        for cut in 4..bytes.len() {
            assert!(from_slice::<Mixed>(&bytes[..cut]).is_err(), "truncated at {cut} decoded");
        }
        let mut huge = bytes.clone();
        huge[4 + 16..4 + 20].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(from_slice::<Mixed>(&huge), Err(CdrError::Truncated { offset: 20, .. })));
        let mut bad_bool = bytes.clone();
        bad_bool[4 + 56] = 2;
        assert_eq!(from_slice::<Mixed>(&bad_bool), Err(CdrError::BadBool { offset: 56, value: 2 }));
    }
}
