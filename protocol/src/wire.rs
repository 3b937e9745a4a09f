//! The byte-level reader and writer behind [`crate::Message`]. Written by hand
//! (not serde + bincode) so that the layout is fixed by this file and the README,
//! readable from any language with a few lines of struct unpacking.

use crate::header::{Kind, MAGIC, MAX_BLOB, MAX_STRING, VERSION};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("message too short: needed {needed} more bytes at offset {offset}")]
    Truncated { offset: usize, needed: usize },
    #[error("not a Tether message (magic {0:02x?})")]
    BadMagic([u8; 4]),
    #[error("protocol version {found}, this build speaks {VERSION}")]
    Version { found: u16 },
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    #[error("expected a {expected:?} message, got {got:?}")]
    WrongKind { expected: Kind, got: Kind },
    #[error("{field} has {len} elements, at most {max} allowed")]
    TooLarge {
        field: &'static str,
        len: usize,
        max: usize,
    },
    #[error("{field} holds a non-finite value")]
    NonFinite { field: &'static str },
    #[error("{field} is not valid UTF-8")]
    Utf8 { field: &'static str },
    #[error("{0} trailing bytes after the message")]
    Trailing(usize),
    #[error("invalid message: {0}")]
    Invalid(String),
}

pub struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    pub fn new(kind: Kind) -> Writer {
        let mut buf = Vec::with_capacity(64);
        buf.extend_from_slice(&MAGIC);
        buf.extend_from_slice(&VERSION.to_le_bytes());
        buf.push(kind as u8);
        buf.push(0);
        Writer { buf }
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn u16(&mut self, v: u16) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32x2(&mut self, v: [f32; 2]) {
        self.f32(v[0]);
        self.f32(v[1]);
    }
    /// u32 count, then the values.
    pub fn f32s(&mut self, v: &[f32]) {
        self.u32(v.len() as u32);
        self.raw_f32s(v);
    }
    pub fn raw_f32s(&mut self, v: &[f32]) {
        for x in v {
            self.f32(*x);
        }
    }
    /// u16 byte length, then UTF-8 (truncated at MAX_STRING bytes on a char boundary).
    pub fn string(&mut self, s: &str) {
        let mut end = s.len().min(MAX_STRING);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.u16(end as u16);
        self.buf.extend_from_slice(&s.as_bytes()[..end]);
    }
    /// u32 byte length, then the bytes.
    pub fn blob(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
    }
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// Check the header; returns the kind and a reader positioned at the body.
    pub fn open(buf: &'a [u8]) -> Result<(Kind, Reader<'a>), DecodeError> {
        let mut r = Reader { buf, pos: 0 };
        let magic: [u8; 4] = r.take(4)?.try_into().expect("4 bytes");
        if magic != MAGIC {
            return Err(DecodeError::BadMagic(magic));
        }
        let found = r.u16()?;
        if found != VERSION {
            return Err(DecodeError::Version { found });
        }
        let k = r.u8()?;
        let kind = Kind::from_u8(k).ok_or(DecodeError::UnknownKind(k))?;
        let flags = r.u8()?;
        if flags != 0 {
            return Err(DecodeError::Invalid(format!("header flags {flags}")));
        }
        Ok((kind, r))
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        if self.buf.len() - self.pos < n {
            return Err(DecodeError::Truncated {
                offset: self.pos,
                needed: n - (self.buf.len() - self.pos),
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub fn expect_remaining(&self, n: usize) -> Result<(), DecodeError> {
        let left = self.buf.len() - self.pos;
        if left < n {
            return Err(DecodeError::Truncated {
                offset: self.pos,
                needed: n - left,
            });
        }
        Ok(())
    }

    pub fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take(1)?[0])
    }
    pub fn u16(&mut self) -> Result<u16, DecodeError> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().expect("2")))
    }
    pub fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4")))
    }
    pub fn u64(&mut self) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8")))
    }
    pub fn f32(&mut self) -> Result<f32, DecodeError> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into().expect("4")))
    }
    pub fn f64(&mut self) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().expect("8")))
    }
    pub fn f32_finite(&mut self, field: &'static str) -> Result<f32, DecodeError> {
        let v = self.f32()?;
        if !v.is_finite() {
            return Err(DecodeError::NonFinite { field });
        }
        Ok(v)
    }
    pub fn f64_finite(&mut self, field: &'static str) -> Result<f64, DecodeError> {
        let v = self.f64()?;
        if !v.is_finite() {
            return Err(DecodeError::NonFinite { field });
        }
        Ok(v)
    }
    pub fn f32x2(&mut self, field: &'static str) -> Result<[f32; 2], DecodeError> {
        Ok([self.f32_finite(field)?, self.f32_finite(field)?])
    }
    /// A u32 length, checked against `max`.
    pub fn len_u32(&mut self, field: &'static str, max: usize) -> Result<usize, DecodeError> {
        let n = self.u32()? as usize;
        if n > max {
            return Err(DecodeError::TooLarge { field, len: n, max });
        }
        Ok(n)
    }
    pub fn f32s(&mut self, field: &'static str, max: usize) -> Result<Vec<f32>, DecodeError> {
        let n = self.len_u32(field, max)?;
        self.raw_f32s(field, n)
    }
    pub fn raw_f32s(&mut self, field: &'static str, n: usize) -> Result<Vec<f32>, DecodeError> {
        let bytes = self.take(4 * n)?;
        let v: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
            .collect();
        if v.iter().any(|x| !x.is_finite()) {
            return Err(DecodeError::NonFinite { field });
        }
        Ok(v)
    }
    pub fn string(&mut self, field: &'static str) -> Result<String, DecodeError> {
        let n = self.u16()? as usize;
        if n > MAX_STRING {
            return Err(DecodeError::TooLarge {
                field,
                len: n,
                max: MAX_STRING,
            });
        }
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| DecodeError::Utf8 { field })
    }
    pub fn blob(&mut self, field: &'static str) -> Result<Vec<u8>, DecodeError> {
        let n = self.len_u32(field, MAX_BLOB)?;
        Ok(self.take(n)?.to_vec())
    }
    pub fn finish(self) -> Result<(), DecodeError> {
        let left = self.buf.len() - self.pos;
        if left != 0 {
            return Err(DecodeError::Trailing(left));
        }
        Ok(())
    }
}
