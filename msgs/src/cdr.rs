//! CDR as ROS 2 puts it on the wire and in bags: XCDR1 ("plain CDR"), little-endian, behind the 4-byte
//! encapsulation header `00 01 00 00`.
//!
//! Rules (OMG CDR, as rmw_fastrtps / rmw_cyclonedds and rosbag2 write it):
//! - every primitive is aligned to its own size (1, 2, 4 or 8 bytes), measured from the first byte after the
//!   encapsulation header; padding bytes are zero;
//! - `bool`, `byte`, `char`, `int8`, `uint8`: one byte;
//! - `string`: `uint32` length counting the terminating NUL, the bytes, the NUL;
//! - unbounded sequence `T[]`: `uint32` element count, then the elements; fixed array `T[N]`: the N elements only;
//! - nested messages: their fields in order (a struct adds no alignment of its own).
//!
//! The serializer writes no trailing padding (the header's options stay `00 00`); the deserializer accepts the up to
//! three padding bytes other writers append, and rejects big-endian or XCDR2 payloads with the header it found.
//!
//! Fields map from serde: structs and tuples are their fields in order, `Vec<T>` is a sequence, `[T; N]` (through
//! [`array`]) a fixed array, `Vec<u8>` through [`bytes`] a byte sequence copied in one go.

use serde::de::{self, DeserializeOwned, DeserializeSeed, SeqAccess, Visitor};
use serde::ser::{self, Serialize};
use std::fmt;

/// The encapsulation header ROS 2 writes: representation `CDR_LE` (`00 01`), options `00 00`.
pub const ENCAPSULATION_CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// A CDR encoding or decoding failure, with the byte offset (after the encapsulation header) where it happened.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    #[error("payload of {len} bytes is shorter than the 4-byte encapsulation header")]
    NoHeader { len: usize },
    #[error("encapsulation header {found:02x?} is not CDR little-endian (00 01 ..)")]
    Encapsulation { found: [u8; 4] },
    #[error("payload ends at byte {offset}: {wanted} more bytes needed for {what}")]
    Truncated { offset: usize, wanted: usize, what: &'static str },
    #[error("{trailing} unread bytes after the message at byte {offset} (at most 3 bytes of padding are allowed)")]
    Trailing { offset: usize, trailing: usize },
    #[error("string at byte {offset} is not UTF-8 or lacks its NUL terminator")]
    BadString { offset: usize },
    #[error("bool at byte {offset} has value {value} (must be 0 or 1)")]
    BadBool { offset: usize, value: u8 },
    #[error("sequence length {len} at byte {offset} exceeds the {remaining} bytes left")]
    BadLength { offset: usize, len: usize, remaining: usize },
    #[error("length {len} does not fit the CDR uint32 length field")]
    TooLong { len: usize },
    #[error("{0} cannot be expressed in CDR")]
    Unsupported(&'static str),
    #[error("{0}")]
    Custom(String),
}

impl ser::Error for CdrError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        CdrError::Custom(msg.to_string())
    }
}

impl de::Error for CdrError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        CdrError::Custom(msg.to_string())
    }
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
    let mut ser = Serializer { buf: out };
    value.serialize(&mut ser)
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
    let mut de = Deserializer { data: &payload[4..], pos: 0 };
    let value = T::deserialize(&mut de)?;
    // Up to three bytes of alignment padding may follow (whether or not the options announce them); no more.
    let trailing = de.data.len() - de.pos;
    if trailing > 3 {
        return Err(CdrError::Trailing { offset: de.pos, trailing });
    }
    Ok(value)
}

struct Serializer<'a> {
    buf: &'a mut Vec<u8>,
}

impl Serializer<'_> {
    #[inline]
    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    #[inline]
    fn put<const N: usize>(&mut self, bytes: [u8; N]) {
        self.align(N);
        self.buf.extend_from_slice(&bytes);
    }

    fn put_len(&mut self, len: usize) -> Result<(), CdrError> {
        let len = u32::try_from(len).map_err(|_| CdrError::TooLong { len })?;
        self.put(len.to_le_bytes());
        Ok(())
    }
}

impl ser::Serializer for &mut Serializer<'_> {
    type Ok = ();
    type Error = CdrError;
    type SerializeSeq = Self;
    type SerializeTuple = Self;
    type SerializeTupleStruct = Self;
    type SerializeTupleVariant = ser::Impossible<(), CdrError>;
    type SerializeMap = ser::Impossible<(), CdrError>;
    type SerializeStruct = Self;
    type SerializeStructVariant = ser::Impossible<(), CdrError>;

    fn serialize_bool(self, v: bool) -> Result<(), CdrError> {
        self.buf.push(u8::from(v));
        Ok(())
    }
    fn serialize_i8(self, v: i8) -> Result<(), CdrError> {
        self.buf.push(v as u8);
        Ok(())
    }
    fn serialize_u8(self, v: u8) -> Result<(), CdrError> {
        self.buf.push(v);
        Ok(())
    }
    fn serialize_i16(self, v: i16) -> Result<(), CdrError> {
        self.put(v.to_le_bytes());
        Ok(())
    }
    fn serialize_u16(self, v: u16) -> Result<(), CdrError> {
        self.put(v.to_le_bytes());
        Ok(())
    }
    fn serialize_i32(self, v: i32) -> Result<(), CdrError> {
        self.put(v.to_le_bytes());
        Ok(())
    }
    fn serialize_u32(self, v: u32) -> Result<(), CdrError> {
        self.put(v.to_le_bytes());
        Ok(())
    }
    fn serialize_i64(self, v: i64) -> Result<(), CdrError> {
        self.put(v.to_le_bytes());
        Ok(())
    }
    fn serialize_u64(self, v: u64) -> Result<(), CdrError> {
        self.put(v.to_le_bytes());
        Ok(())
    }
    fn serialize_f32(self, v: f32) -> Result<(), CdrError> {
        self.put(v.to_le_bytes());
        Ok(())
    }
    fn serialize_f64(self, v: f64) -> Result<(), CdrError> {
        self.put(v.to_le_bytes());
        Ok(())
    }
    fn serialize_char(self, _v: char) -> Result<(), CdrError> {
        Err(CdrError::Unsupported("a Unicode char (ROS `char` is uint8)"))
    }
    fn serialize_str(self, v: &str) -> Result<(), CdrError> {
        self.put_len(v.len() + 1)?;
        self.buf.extend_from_slice(v.as_bytes());
        self.buf.push(0);
        Ok(())
    }
    fn serialize_bytes(self, v: &[u8]) -> Result<(), CdrError> {
        self.put_len(v.len())?;
        self.buf.extend_from_slice(v);
        Ok(())
    }
    fn serialize_none(self) -> Result<(), CdrError> {
        Err(CdrError::Unsupported("an Option"))
    }
    fn serialize_some<T: Serialize + ?Sized>(self, _value: &T) -> Result<(), CdrError> {
        Err(CdrError::Unsupported("an Option"))
    }
    fn serialize_unit(self) -> Result<(), CdrError> {
        Ok(())
    }
    fn serialize_unit_struct(self, _name: &'static str) -> Result<(), CdrError> {
        Ok(())
    }
    fn serialize_unit_variant(self, _n: &'static str, _i: u32, _v: &'static str) -> Result<(), CdrError> {
        Err(CdrError::Unsupported("an enum"))
    }
    fn serialize_newtype_struct<T: Serialize + ?Sized>(self, _name: &'static str, value: &T) -> Result<(), CdrError> {
        value.serialize(self)
    }
    fn serialize_newtype_variant<T: Serialize + ?Sized>(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _value: &T,
    ) -> Result<(), CdrError> {
        Err(CdrError::Unsupported("an enum"))
    }
    fn serialize_seq(self, len: Option<usize>) -> Result<Self, CdrError> {
        let len = len.ok_or(CdrError::Unsupported("a sequence of unknown length"))?;
        self.put_len(len)?;
        Ok(self)
    }
    fn serialize_tuple(self, _len: usize) -> Result<Self, CdrError> {
        Ok(self)
    }
    fn serialize_tuple_struct(self, _name: &'static str, _len: usize) -> Result<Self, CdrError> {
        Ok(self)
    }
    fn serialize_tuple_variant(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _len: usize,
    ) -> Result<Self::SerializeTupleVariant, CdrError> {
        Err(CdrError::Unsupported("an enum"))
    }
    fn serialize_map(self, _len: Option<usize>) -> Result<Self::SerializeMap, CdrError> {
        Err(CdrError::Unsupported("a map"))
    }
    fn serialize_struct(self, _name: &'static str, _len: usize) -> Result<Self, CdrError> {
        Ok(self)
    }
    fn serialize_struct_variant(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _len: usize,
    ) -> Result<Self::SerializeStructVariant, CdrError> {
        Err(CdrError::Unsupported("an enum"))
    }
    fn is_human_readable(&self) -> bool {
        false
    }
}

impl ser::SerializeSeq for &mut Serializer<'_> {
    type Ok = ();
    type Error = CdrError;
    fn serialize_element<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), CdrError> {
        value.serialize(&mut **self)
    }
    fn end(self) -> Result<(), CdrError> {
        Ok(())
    }
}

impl ser::SerializeTuple for &mut Serializer<'_> {
    type Ok = ();
    type Error = CdrError;
    fn serialize_element<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), CdrError> {
        value.serialize(&mut **self)
    }
    fn end(self) -> Result<(), CdrError> {
        Ok(())
    }
}

impl ser::SerializeTupleStruct for &mut Serializer<'_> {
    type Ok = ();
    type Error = CdrError;
    fn serialize_field<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), CdrError> {
        value.serialize(&mut **self)
    }
    fn end(self) -> Result<(), CdrError> {
        Ok(())
    }
}

impl ser::SerializeStruct for &mut Serializer<'_> {
    type Ok = ();
    type Error = CdrError;
    fn serialize_field<T: Serialize + ?Sized>(&mut self, _key: &'static str, value: &T) -> Result<(), CdrError> {
        value.serialize(&mut **self)
    }
    fn end(self) -> Result<(), CdrError> {
        Ok(())
    }
}

struct Deserializer<'de> {
    data: &'de [u8],
    pos: usize,
}

impl<'de> Deserializer<'de> {
    #[inline]
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'de [u8], CdrError> {
        if self.data.len() - self.pos < n {
            return Err(CdrError::Truncated { offset: self.pos, wanted: n - (self.data.len() - self.pos), what });
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    #[inline]
    fn get<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], CdrError> {
        let pad = (N - self.pos % N) % N;
        // Padding at the very end of the payload is not there: report the value as missing.
        if self.data.len() - self.pos < pad + N {
            return Err(CdrError::Truncated { offset: self.pos, wanted: pad + N - (self.data.len() - self.pos), what });
        }
        self.pos += pad;
        let mut out = [0u8; N];
        out.copy_from_slice(&self.data[self.pos..self.pos + N]);
        self.pos += N;
        Ok(out)
    }

    fn get_len(&mut self, what: &'static str) -> Result<usize, CdrError> {
        let len = u32::from_le_bytes(self.get::<4>(what)?) as usize;
        let remaining = self.data.len() - self.pos;
        if len > remaining {
            return Err(CdrError::BadLength { offset: self.pos - 4, len, remaining });
        }
        Ok(len)
    }

    fn get_str(&mut self) -> Result<&'de str, CdrError> {
        let start = self.pos;
        let len = self.get_len("string length")?;
        if len == 0 {
            // Some writers encode the empty string without its NUL.
            return Ok("");
        }
        let bytes = self.take(len, "string")?;
        let (body, nul) = bytes.split_at(len - 1);
        if nul[0] != 0 {
            return Err(CdrError::BadString { offset: start });
        }
        std::str::from_utf8(body).map_err(|_| CdrError::BadString { offset: start })
    }
}

macro_rules! de_prim {
    ($fn:ident, $visit:ident, $ty:ty, $n:literal, $what:literal) => {
        fn $fn<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
            visitor.$visit(<$ty>::from_le_bytes(self.get::<$n>($what)?))
        }
    };
}

impl<'de> de::Deserializer<'de> for &mut Deserializer<'de> {
    type Error = CdrError;

    fn deserialize_any<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value, CdrError> {
        Err(CdrError::Unsupported("self-describing decoding (CDR needs the type)"))
    }
    fn deserialize_bool<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        let offset = self.pos;
        match self.take(1, "bool")?[0] {
            0 => visitor.visit_bool(false),
            1 => visitor.visit_bool(true),
            value => Err(CdrError::BadBool { offset, value }),
        }
    }
    fn deserialize_i8<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        visitor.visit_i8(self.take(1, "int8")?[0] as i8)
    }
    fn deserialize_u8<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        visitor.visit_u8(self.take(1, "uint8")?[0])
    }
    de_prim!(deserialize_i16, visit_i16, i16, 2, "int16");
    de_prim!(deserialize_u16, visit_u16, u16, 2, "uint16");
    de_prim!(deserialize_i32, visit_i32, i32, 4, "int32");
    de_prim!(deserialize_u32, visit_u32, u32, 4, "uint32");
    de_prim!(deserialize_i64, visit_i64, i64, 8, "int64");
    de_prim!(deserialize_u64, visit_u64, u64, 8, "uint64");
    de_prim!(deserialize_f32, visit_f32, f32, 4, "float32");
    de_prim!(deserialize_f64, visit_f64, f64, 8, "float64");
    fn deserialize_char<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value, CdrError> {
        Err(CdrError::Unsupported("a Unicode char (ROS `char` is uint8)"))
    }
    fn deserialize_str<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        visitor.visit_borrowed_str(self.get_str()?)
    }
    fn deserialize_string<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        visitor.visit_borrowed_str(self.get_str()?)
    }
    fn deserialize_bytes<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        let len = self.get_len("byte sequence length")?;
        visitor.visit_borrowed_bytes(self.take(len, "byte sequence")?)
    }
    fn deserialize_byte_buf<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        self.deserialize_bytes(visitor)
    }
    fn deserialize_option<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value, CdrError> {
        Err(CdrError::Unsupported("an Option"))
    }
    fn deserialize_unit<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        visitor.visit_unit()
    }
    fn deserialize_unit_struct<V: Visitor<'de>>(self, _name: &'static str, visitor: V) -> Result<V::Value, CdrError> {
        visitor.visit_unit()
    }
    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        visitor: V,
    ) -> Result<V::Value, CdrError> {
        visitor.visit_newtype_struct(self)
    }
    fn deserialize_seq<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, CdrError> {
        let len = self.get_len("sequence length")?;
        visitor.visit_seq(Elements { de: self, left: len })
    }
    fn deserialize_tuple<V: Visitor<'de>>(self, len: usize, visitor: V) -> Result<V::Value, CdrError> {
        visitor.visit_seq(Elements { de: self, left: len })
    }
    fn deserialize_tuple_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        len: usize,
        visitor: V,
    ) -> Result<V::Value, CdrError> {
        visitor.visit_seq(Elements { de: self, left: len })
    }
    fn deserialize_map<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value, CdrError> {
        Err(CdrError::Unsupported("a map"))
    }
    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, CdrError> {
        visitor.visit_seq(Elements { de: self, left: fields.len() })
    }
    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        _visitor: V,
    ) -> Result<V::Value, CdrError> {
        Err(CdrError::Unsupported("an enum"))
    }
    fn deserialize_identifier<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value, CdrError> {
        Err(CdrError::Unsupported("field identifiers"))
    }
    fn deserialize_ignored_any<V: Visitor<'de>>(self, _visitor: V) -> Result<V::Value, CdrError> {
        Err(CdrError::Unsupported("skipping a value"))
    }
    fn is_human_readable(&self) -> bool {
        false
    }
}

struct Elements<'a, 'de> {
    de: &'a mut Deserializer<'de>,
    left: usize,
}

impl<'de> SeqAccess<'de> for Elements<'_, 'de> {
    type Error = CdrError;
    fn next_element_seed<T: DeserializeSeed<'de>>(&mut self, seed: T) -> Result<Option<T::Value>, CdrError> {
        if self.left == 0 {
            return Ok(None);
        }
        self.left -= 1;
        seed.deserialize(&mut *self.de).map(Some)
    }
    fn size_hint(&self) -> Option<usize> {
        // A hint only: serde caps preallocation, and `get_len` already bounded it by the bytes left.
        Some(self.left)
    }
}

/// `#[serde(with = "msgs::cdr::bytes")]` for a `Vec<u8>` that is a ROS `uint8[]`: written and read in one copy
/// instead of element by element (the bytes of a point cloud or an image).
pub mod bytes {
    use serde::de::{self, SeqAccess, Visitor};
    use serde::{Deserializer, Serializer};
    use std::fmt;

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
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
        assert!(matches!(from_slice::<Mixed>(&huge), Err(CdrError::BadLength { .. })));
    }
}
