//! Plain CDR (XCDR1), the serialisation ROS 2 uses on the wire and in recordings.
//!
//! A message starts with a 4-byte encapsulation header: `00 00` (big endian) or `00 01` (little
//! endian), then two option bytes. Every primitive is aligned to its own size (8 at most),
//! counted from the byte after the header. Strings are a `u32` length that includes the
//! terminating NUL, then the bytes; sequences are a `u32` element count, then the elements.
//!
//! [`CdrReader`] checks every read against the buffer and never panics; a sequence count that
//! cannot fit in the bytes left is refused before anything is allocated. [`CdrWriter`] writes
//! little-endian CDR.

/// Why a CDR buffer could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    /// The buffer is shorter than the 4-byte encapsulation header.
    #[error("CDR message of {len} bytes is shorter than its 4-byte encapsulation header")]
    NoHeader {
        /// Length of the buffer.
        len: usize,
    },
    /// The encapsulation kind is not plain CDR (e.g. parameter-list CDR or XCDR2).
    #[error(
        "unsupported CDR encapsulation {0:#04x} {1:#04x} (only plain CDR, 00 00 big endian or 00 01 little endian, is read)"
    )]
    Encapsulation(u8, u8),
    /// A read ran past the end of the buffer.
    #[error("CDR message ends at byte {len} while reading {what} at byte {at} ({need} bytes)")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Offset (after the header) where the read started.
        at: usize,
        /// Bytes needed.
        need: usize,
        /// Bytes in the message body (after the header).
        len: usize,
    },
    /// A sequence or string length larger than what is left in the buffer.
    #[error(
        "CDR {what} at byte {at} claims {count} elements of at least {elem_size} bytes, but only {left} bytes are left"
    )]
    LengthTooLarge {
        /// What was being read.
        what: &'static str,
        /// Offset (after the header) of the length.
        at: usize,
        /// The count read.
        count: u64,
        /// The smallest size of one element.
        elem_size: usize,
        /// Bytes left after the count.
        left: usize,
    },
    /// A string that is not UTF-8.
    #[error("CDR string at byte {at} is not UTF-8")]
    NotUtf8 {
        /// Offset (after the header) of the string's length.
        at: usize,
    },
    /// A value that the message definition does not allow.
    #[error("CDR {what}: {message}")]
    BadValue {
        /// The field.
        what: &'static str,
        /// What is wrong.
        message: String,
    },
}

/// Result of CDR decoding.
pub type CdrResult<T> = std::result::Result<T, CdrError>;

/// Reads plain CDR from a borrowed buffer, with bounds checks on every read.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    big_endian: bool,
}

macro_rules! read_prim {
    ($name:ident, $t:ty, $what:literal) => {
        #[doc = concat!("Reads an aligned `", stringify!($t), "`.")]
        pub fn $name(&mut self) -> CdrResult<$t> {
            const N: usize = std::mem::size_of::<$t>();
            let b: [u8; N] = self.take_aligned::<N>($what)?;
            Ok(if self.big_endian {
                <$t>::from_be_bytes(b)
            } else {
                <$t>::from_le_bytes(b)
            })
        }
    };
}

impl<'a> CdrReader<'a> {
    /// Reads the encapsulation header of `bytes` and positions the reader after it.
    pub fn new(bytes: &'a [u8]) -> CdrResult<Self> {
        let (head, body) = match bytes.split_first_chunk::<4>() {
            Some(x) => x,
            None => return Err(CdrError::NoHeader { len: bytes.len() }),
        };
        let big_endian = match (head[0], head[1]) {
            (0x00, 0x00) => true,
            (0x00, 0x01) => false,
            (a, b) => return Err(CdrError::Encapsulation(a, b)),
        };
        Ok(Self {
            body,
            pos: 0,
            big_endian,
        })
    }

    /// True when the message is big endian.
    pub fn is_big_endian(&self) -> bool {
        self.big_endian
    }

    /// Offset of the next read, counted from the byte after the header.
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Bytes left after the current position.
    pub fn remaining(&self) -> usize {
        self.body.len().saturating_sub(self.pos)
    }

    fn align(&mut self, n: usize, what: &'static str) -> CdrResult<()> {
        let pad = (n - self.pos % n) % n;
        if pad > self.remaining() {
            return Err(self.truncated(what, pad));
        }
        self.pos += pad;
        Ok(())
    }

    fn truncated(&self, what: &'static str, need: usize) -> CdrError {
        CdrError::Truncated {
            what,
            at: self.pos,
            need,
            len: self.body.len(),
        }
    }

    fn take(&mut self, n: usize, what: &'static str) -> CdrResult<&'a [u8]> {
        if n > self.remaining() {
            return Err(self.truncated(what, n));
        }
        let s = &self.body[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn take_aligned<const N: usize>(&mut self, what: &'static str) -> CdrResult<[u8; N]> {
        self.align(N, what)?;
        let s = self.take(N, what)?;
        let mut b = [0u8; N];
        b.copy_from_slice(s);
        Ok(b)
    }

    read_prim!(read_u8, u8, "uint8");
    read_prim!(read_i8, i8, "int8");
    read_prim!(read_u16, u16, "uint16");
    read_prim!(read_i16, i16, "int16");
    read_prim!(read_u32, u32, "uint32");
    read_prim!(read_i32, i32, "int32");
    read_prim!(read_u64, u64, "uint64");
    read_prim!(read_i64, i64, "int64");
    read_prim!(read_f32, f32, "float32");
    read_prim!(read_f64, f64, "float64");

    /// Reads a `bool` (one byte; any non-zero value is true).
    pub fn read_bool(&mut self) -> CdrResult<bool> {
        Ok(self.read_u8()? != 0)
    }

    /// Reads a sequence count and checks that `count * min_elem_size` bytes are left.
    pub fn read_len(&mut self, what: &'static str, min_elem_size: usize) -> CdrResult<usize> {
        let at = self.pos;
        let count = self.read_u32()?;
        let left = self.remaining();
        let need = (count as u64).saturating_mul(min_elem_size as u64);
        if need > left as u64 {
            return Err(CdrError::LengthTooLarge {
                what,
                at,
                count: count as u64,
                elem_size: min_elem_size,
                left,
            });
        }
        Ok(count as usize)
    }

    /// Reads a string (its length includes the NUL terminator; a length of 0 reads as empty).
    pub fn read_string(&mut self) -> CdrResult<String> {
        let at = self.pos;
        let n = self.read_len("string", 1)?;
        let raw = self.take(n, "string")?;
        let raw = raw.strip_suffix(&[0]).unwrap_or(raw);
        std::str::from_utf8(raw)
            .map(str::to_owned)
            .map_err(|_| CdrError::NotUtf8 { at })
    }

    /// Reads a `uint8[]` sequence, borrowed from the buffer.
    pub fn read_byte_seq(&mut self) -> CdrResult<&'a [u8]> {
        let n = self.read_len("uint8[] sequence", 1)?;
        self.take(n, "uint8[] sequence")
    }

    /// Reads a fixed array of `N` `float64`.
    pub fn read_f64_array<const N: usize>(&mut self) -> CdrResult<[f64; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.read_f64()?;
        }
        Ok(out)
    }
}

/// Writes little-endian plain CDR, header included.
#[derive(Debug, Clone)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

macro_rules! write_prim {
    ($name:ident, $t:ty) => {
        #[doc = concat!("Writes an aligned `", stringify!($t), "`.")]
        pub fn $name(&mut self, v: $t) {
            self.align(std::mem::size_of::<$t>());
            self.buf.extend_from_slice(&v.to_le_bytes());
        }
    };
}

impl CdrWriter {
    /// A writer holding the little-endian encapsulation header.
    pub fn new() -> Self {
        Self::with_capacity(64)
    }

    /// Like [`CdrWriter::new`], reserving `capacity` bytes.
    pub fn with_capacity(capacity: usize) -> Self {
        let mut buf = Vec::with_capacity(capacity.saturating_add(4));
        buf.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
        Self { buf }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    write_prim!(write_u8, u8);
    write_prim!(write_i8, i8);
    write_prim!(write_u16, u16);
    write_prim!(write_i16, i16);
    write_prim!(write_u32, u32);
    write_prim!(write_i32, i32);
    write_prim!(write_u64, u64);
    write_prim!(write_i64, i64);
    write_prim!(write_f32, f32);
    write_prim!(write_f64, f64);

    /// Writes a `bool` as one byte.
    pub fn write_bool(&mut self, v: bool) {
        self.write_u8(u8::from(v));
    }

    /// Writes a sequence count.
    ///
    /// Counts above `u32::MAX` cannot be represented; callers keep their sequences smaller (the
    /// count is saturated, which a reader then refuses).
    pub fn write_len(&mut self, n: usize) {
        self.write_u32(u32::try_from(n).unwrap_or(u32::MAX));
    }

    /// Writes a string with its NUL terminator.
    pub fn write_string(&mut self, s: &str) {
        self.write_len(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// Writes a `uint8[]` sequence.
    pub fn write_byte_seq(&mut self, b: &[u8]) {
        self.write_len(b.len());
        self.buf.extend_from_slice(b);
    }

    /// Writes a fixed array of `float64`.
    pub fn write_f64_array(&mut self, v: &[f64]) {
        for &x in v {
            self.write_f64(x);
        }
    }

    /// The encoded message, header included.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_alignment() {
        let mut w = CdrWriter::new();
        w.write_u8(7);
        w.write_f64(1.5);
        w.write_string("map");
        w.write_i16(-3);
        w.write_u32(9);
        w.write_byte_seq(&[1, 2, 3]);
        w.write_bool(true);
        w.write_f32(2.25);
        let b = w.finish();
        // u8 at 0, f64 at 8, string len at 16, "map\0" 20..24, i16 at 24, u32 at 28
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        assert_eq!(b[4 + 8..4 + 16], 1.5f64.to_le_bytes());
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.read_u8().unwrap(), 7);
        assert_eq!(r.read_f64().unwrap(), 1.5);
        assert_eq!(r.read_string().unwrap(), "map");
        assert_eq!(r.read_i16().unwrap(), -3);
        assert_eq!(r.read_u32().unwrap(), 9);
        assert_eq!(r.read_byte_seq().unwrap(), &[1, 2, 3]);
        assert!(r.read_bool().unwrap());
        assert_eq!(r.read_f32().unwrap(), 2.25);
        assert_eq!(r.remaining(), 0);
        assert!(r.read_u8().is_err());
    }

    #[test]
    fn big_endian() {
        let mut b = vec![0, 0, 0, 0];
        b.extend_from_slice(&0x0102_0304u32.to_be_bytes());
        b.extend_from_slice(&[0, 0, 0, 0]);
        b.extend_from_slice(&(-2.5f64).to_be_bytes());
        let mut r = CdrReader::new(&b).unwrap();
        assert!(r.is_big_endian());
        assert_eq!(r.read_u32().unwrap(), 0x0102_0304);
        assert_eq!(r.read_f64().unwrap(), -2.5);
    }

    #[test]
    fn rejects_unknown_encapsulation_and_short_buffers() {
        for h in [[0u8, 2, 0, 0], [0, 3, 0, 0], [0, 7, 0, 0], [1, 0, 0, 0]] {
            let e = CdrReader::new(&h).unwrap_err();
            assert!(matches!(e, CdrError::Encapsulation(..)), "{e}");
            assert!(e.to_string().contains("unsupported CDR encapsulation"));
        }
        assert!(matches!(
            CdrReader::new(&[0, 1]).unwrap_err(),
            CdrError::NoHeader { len: 2 }
        ));
        let mut r = CdrReader::new(&[0, 1, 0, 0, 1, 2]).unwrap();
        assert!(matches!(r.read_u32(), Err(CdrError::Truncated { .. })));
    }

    #[test]
    fn hostile_sequence_count_is_refused_without_allocating() {
        let mut b = vec![0, 1, 0, 0];
        b.extend_from_slice(&(1u32 << 31).to_le_bytes());
        b.extend_from_slice(&[0; 16]);
        let e = CdrReader::new(&b).unwrap().read_byte_seq().unwrap_err();
        assert!(
            matches!(e, CdrError::LengthTooLarge { count, .. } if count == 1 << 31),
            "{e}"
        );
        let e = CdrReader::new(&b).unwrap().read_string().unwrap_err();
        assert!(matches!(e, CdrError::LengthTooLarge { .. }), "{e}");
        let e = CdrReader::new(&b)
            .unwrap()
            .read_len("fields", 16)
            .unwrap_err();
        assert!(e.to_string().contains("2147483648"), "{e}");
    }

    #[test]
    fn strings_empty_and_invalid() {
        let mut b = vec![0, 1, 0, 0];
        b.extend_from_slice(&0u32.to_le_bytes());
        assert_eq!(CdrReader::new(&b).unwrap().read_string().unwrap(), "");
        let mut b = vec![0, 1, 0, 0];
        b.extend_from_slice(&3u32.to_le_bytes());
        b.extend_from_slice(&[0xff, 0xfe, 0]);
        assert!(matches!(
            CdrReader::new(&b).unwrap().read_string(),
            Err(CdrError::NotUtf8 { .. })
        ));
    }
}
