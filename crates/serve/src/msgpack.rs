//! A msgpack decoder with limits, for requests from the network.
//!
//! A general decoder (rmpv's) believes each header: a 16 MiB frame holding one list of ~16 M
//! nils becomes 16 M decoded values (over a gigabyte) before anyone sees that a request must be
//! a map. This one checks before it allocates:
//!
//! - the top level must be a map, read from the first byte before anything is decoded;
//! - containers nest at most [`Limits::max_depth`] deep;
//! - the whole message holds at most [`Limits::max_values`] values, and each container's
//!   declared count is checked against that budget and against the bytes left (every value
//!   takes at least one byte) before its elements are decoded;
//! - strings, binary data and extension values are sized from their header, which must fit in
//!   the bytes left, before their buffer is allocated.
//!
//! So decoding a frame of n bytes allocates at most n bytes of payload plus
//! `max_values` × `size_of::<Value>()`, and takes time linear in n.

use rmpv::{Integer, Utf8String, Value};

/// What a message may hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Deepest nesting of maps and lists (the request map is depth 1).
    pub max_depth: usize,
    /// Values in the whole message, counting every key, element and container.
    pub max_values: usize,
}

/// Limits for a request: a map of observations, each a numpy-array map whose `shape` is a list
/// (depth 3); a few levels more for clients that nest their keys.
pub const REQUEST_LIMITS: Limits = Limits { max_depth: 8, max_values: 100_000 };

/// Decodes one msgpack map that fills `bytes` exactly.
pub fn decode_map(bytes: &[u8], limits: Limits) -> Result<Value, String> {
    let Some(&first) = bytes.first() else {
        return Err("an empty frame is not a msgpack value".into());
    };
    if !matches!(first, 0x80..=0x8f | 0xde | 0xdf) {
        return Err(format!(
            "a request must be a msgpack map of observations, got {}",
            kind_of_marker(first)
        ));
    }
    let mut reader = Reader { bytes, pos: 0, values_left: limits.max_values, max_depth: limits.max_depth };
    let value = reader.value(1).map_err(|e| format!("not a msgpack value: {e}"))?;
    let rest = bytes.len() - reader.pos;
    if rest != 0 {
        return Err(format!("{rest} bytes after the msgpack value"));
    }
    Ok(value)
}

/// What a msgpack value starting with `marker` is, in words.
fn kind_of_marker(marker: u8) -> &'static str {
    match marker {
        0x00..=0x7f | 0xe0..=0xff | 0xcc..=0xd3 => "an integer",
        0x80..=0x8f | 0xde | 0xdf => "a map",
        0x90..=0x9f | 0xdc | 0xdd => "a list",
        0xa0..=0xbf | 0xd9..=0xdb => "a string",
        0xc0 => "nil",
        0xc2 | 0xc3 => "a boolean",
        0xc4..=0xc6 => "binary data",
        0xca | 0xcb => "a float",
        0xc7..=0xc9 | 0xd4..=0xd8 => "an extension value",
        0xc1 => "the reserved byte 0xc1",
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    values_left: usize,
    max_depth: usize,
}

impl Reader<'_> {
    fn left(&self) -> usize {
        self.bytes.len() - self.pos
    }

    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if n > self.left() {
            return Err(format!("truncated: {n} bytes needed at offset {}, {} left", self.pos, self.left()));
        }
        let out = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    fn byte(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }

    fn be<const N: usize>(&mut self) -> Result<[u8; N], String> {
        Ok(self.take(N)?.try_into().expect("take returns N bytes"))
    }

    /// A length of `n` header bytes (big-endian).
    fn length(&mut self, n: usize) -> Result<usize, String> {
        Ok(match n {
            1 => self.byte()? as usize,
            2 => u16::from_be_bytes(self.be()?) as usize,
            _ => u32::from_be_bytes(self.be()?) as usize,
        })
    }

    /// Counts one value against the budget.
    fn count(&mut self) -> Result<(), String> {
        self.values_left = self
            .values_left
            .checked_sub(1)
            .ok_or_else(|| "more values than a request may hold".to_string())?;
        Ok(())
    }

    /// Checks that `n` values (`per` of them per element) can follow before any is decoded.
    fn reserve(&self, n: usize, per: usize, what: &str) -> Result<(), String> {
        let values = n.saturating_mul(per);
        if values > self.values_left {
            return Err(format!(
                "a {what} of {n} entries exceeds the {} values a request may still hold",
                self.values_left
            ));
        }
        if values > self.left() {
            return Err(format!("a {what} of {n} entries cannot fit in the {} bytes left", self.left()));
        }
        Ok(())
    }

    fn payload(&mut self, n: usize) -> Result<Vec<u8>, String> {
        Ok(self.take(n)?.to_vec())
    }

    /// A string of `n` bytes whose marker began at `start`.
    fn string(&mut self, n: usize, start: usize) -> Result<Value, String> {
        match String::from_utf8(self.payload(n)?) {
            Ok(s) => Ok(Value::String(Utf8String::from(s))),
            // Kept as rmpv keeps it, a string whose bytes are not UTF-8 (callers say so): its
            // header and length are checked, so rmpv decodes exactly these bytes.
            Err(_) => rmpv::decode::read_value(&mut &self.bytes[start..self.pos]).map_err(|e| e.to_string()),
        }
    }

    fn ext(&mut self, n: usize) -> Result<Value, String> {
        let tag = self.byte()? as i8;
        Ok(Value::Ext(tag, self.payload(n)?))
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value, String> {
        self.nest(depth)?;
        self.reserve(n, 1, "list")?;
        let mut items = Vec::with_capacity(n);
        for _ in 0..n {
            items.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(items))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value, String> {
        self.nest(depth)?;
        self.reserve(n, 2, "map")?;
        let mut entries = Vec::with_capacity(n);
        for _ in 0..n {
            let key = self.value(depth + 1)?;
            let value = self.value(depth + 1)?;
            entries.push((key, value));
        }
        Ok(Value::Map(entries))
    }

    fn nest(&self, depth: usize) -> Result<(), String> {
        if depth > self.max_depth {
            return Err(format!("containers nested deeper than {} levels", self.max_depth));
        }
        Ok(())
    }

    fn value(&mut self, depth: usize) -> Result<Value, String> {
        self.count()?;
        let start = self.pos;
        let marker = self.byte()?;
        Ok(match marker {
            0x00..=0x7f => Value::from(marker),
            0x80..=0x8f => return self.map((marker & 0x0f) as usize, depth),
            0x90..=0x9f => return self.array((marker & 0x0f) as usize, depth),
            0xa0..=0xbf => return self.string((marker & 0x1f) as usize, start),
            0xc0 => Value::Nil,
            0xc1 => return Err(format!("reserved byte 0xc1 at offset {}", self.pos - 1)),
            0xc2 => Value::Boolean(false),
            0xc3 => Value::Boolean(true),
            0xc4..=0xc6 => {
                let n = self.length(1 << (marker - 0xc4))?;
                Value::Binary(self.payload(n)?)
            }
            0xc7..=0xc9 => {
                let n = self.length(1 << (marker - 0xc7))?;
                return self.ext(n);
            }
            0xca => Value::F32(f32::from_be_bytes(self.be()?)),
            0xcb => Value::F64(f64::from_be_bytes(self.be()?)),
            0xcc => Value::from(self.byte()?),
            0xcd => Value::from(u16::from_be_bytes(self.be()?)),
            0xce => Value::from(u32::from_be_bytes(self.be()?)),
            0xcf => Value::Integer(Integer::from(u64::from_be_bytes(self.be()?))),
            0xd0 => Value::from(self.byte()? as i8),
            0xd1 => Value::from(i16::from_be_bytes(self.be()?)),
            0xd2 => Value::from(i32::from_be_bytes(self.be()?)),
            0xd3 => Value::Integer(Integer::from(i64::from_be_bytes(self.be()?))),
            0xd4..=0xd8 => return self.ext(1 << (marker - 0xd4)),
            0xd9..=0xdb => {
                let n = self.length(1 << (marker - 0xd9))?;
                return self.string(n, start);
            }
            0xdc | 0xdd => {
                let n = self.length(if marker == 0xdc { 2 } else { 4 })?;
                return self.array(n, depth);
            }
            0xde | 0xdf => {
                let n = self.length(if marker == 0xde { 2 } else { 4 })?;
                return self.map(n, depth);
            }
            0xe0..=0xff => Value::from(marker as i8),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn packed(v: &Value) -> Vec<u8> {
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, v).unwrap();
        out
    }

    #[test]
    fn every_kind_of_value_decodes_as_rmpv_encodes_it() {
        let nested = Value::Map(vec![
            (Value::from("nil"), Value::Nil),
            (Value::from("bools"), Value::Array(vec![Value::Boolean(true), Value::Boolean(false)])),
            (
                Value::from("ints"),
                Value::Array(
                    [0i64, 1, 127, 128, 255, 256, 65535, 65536, u32::MAX as i64, -1, -32, -33, -128, -129]
                        .into_iter()
                        .chain([-32768, -32769, i32::MIN as i64, i32::MIN as i64 - 1, i64::MIN, i64::MAX])
                        .map(Value::from)
                        .chain([Value::from(u64::MAX)])
                        .collect(),
                ),
            ),
            (Value::from("floats"), Value::Array(vec![Value::F32(1.5), Value::F64(-2.25)])),
            (Value::from("s".repeat(40)), Value::from("t".repeat(300))),
            (Value::from("long"), Value::from("u".repeat(70_000))),
            (Value::Binary(b"bin".to_vec()), Value::Binary(vec![7; 300])),
            (Value::from("big bin"), Value::Binary(vec![1; 70_000])),
            (
                Value::from("ext"),
                Value::Array(
                    [1usize, 2, 4, 8, 16, 3, 300, 70_000]
                        .into_iter()
                        .map(|n| Value::Ext(-1, vec![9; n]))
                        .collect(),
                ),
            ),
            (Value::from("list16"), Value::Array((0..20).map(Value::from).collect())),
            (Value::from("map16"), Value::Map((0..20).map(|i| (Value::from(i), Value::Nil)).collect())),
            (Value::from("list32"), Value::Array((0..70_000).map(|_| Value::Nil).collect())),
        ]);
        let bytes = packed(&nested);
        assert_eq!(decode_map(&bytes, Limits { max_depth: 4, max_values: 200_000 }).unwrap(), nested);
    }

    #[test]
    fn a_non_map_is_refused_before_it_is_decoded() {
        // 16 M nils in a list32: refused from its first byte.
        let mut frame = vec![0xdd, 0x01, 0x00, 0x00, 0x00];
        frame.resize(5 + (16 << 20), 0xc0);
        let err = decode_map(&frame, REQUEST_LIMITS).unwrap_err();
        assert!(err.contains("must be a msgpack map") && err.contains("a list"), "{err}");
        assert!(decode_map(&packed(&Value::from(3)), REQUEST_LIMITS).unwrap_err().contains("an integer"));
        assert!(decode_map(&[], REQUEST_LIMITS).unwrap_err().contains("empty frame"));
    }

    #[test]
    fn counts_and_lengths_are_checked_before_allocation() {
        // A map holding a list that claims 4 G entries in a few bytes.
        let err =
            decode_map(&[0x81, 0xa1, b'k', 0xdd, 0xff, 0xff, 0xff, 0xff, 0xc0], REQUEST_LIMITS).unwrap_err();
        assert!(err.contains("exceeds the") || err.contains("cannot fit"), "{err}");
        // A list of 200 000 nils fits in its bytes but not in the value budget.
        let mut frame = vec![0x81, 0xa1, b'k', 0xdd, 0x00, 0x03, 0x0d, 0x40];
        frame.resize(frame.len() + 200_000, 0xc0);
        assert!(decode_map(&frame, REQUEST_LIMITS).unwrap_err().contains("exceeds the 99997 values"));
        // A map claiming 1000 entries in 3 bytes.
        let err = decode_map(&[0xde, 0x03, 0xe8, 0xc0, 0xc0, 0xc0], REQUEST_LIMITS).unwrap_err();
        assert!(err.contains("cannot fit in the 3 bytes left"), "{err}");
        // Binary data, strings and extensions claiming 4 GiB.
        for marker in [0xc6u8, 0xdb, 0xc9] {
            let err = decode_map(&[0x81, 0xa1, b'k', marker, 0xff, 0xff, 0xff, 0xff, 1], REQUEST_LIMITS)
                .unwrap_err();
            assert!(err.contains("truncated: 4294967295 bytes needed"), "{marker:#x}: {err}");
        }
    }

    #[test]
    fn nesting_and_trailing_bytes_are_limited() {
        let mut deep = Value::Nil;
        for _ in 0..9 {
            deep = Value::Array(vec![deep]);
        }
        let frame = packed(&Value::Map(vec![(Value::from("k"), deep)]));
        assert!(decode_map(&frame, REQUEST_LIMITS).unwrap_err().contains("deeper than 8 levels"));
        let mut ok = packed(&Value::Map(vec![(Value::from("k"), Value::from(1))]));
        assert!(decode_map(&ok, REQUEST_LIMITS).is_ok());
        ok.push(0);
        assert_eq!(decode_map(&ok, REQUEST_LIMITS).unwrap_err(), "1 bytes after the msgpack value");
        assert!(decode_map(&[0x85, 0xa1], REQUEST_LIMITS).unwrap_err().contains("not a msgpack value"));
        assert!(decode_map(&[0x81, 0xc1, 0xc0], REQUEST_LIMITS).unwrap_err().contains("reserved byte"));
        // A string that is not UTF-8 decodes as rmpv decodes it (its users say what is wrong).
        let bad = [0x81, 0xa1, b'k', 0xa2, 0xff, 0xfe];
        let Value::Map(m) = decode_map(&bad, REQUEST_LIMITS).unwrap() else { panic!("not a map") };
        assert!(matches!(&m[0].1, Value::String(s) if s.as_str().is_none() && s.as_bytes() == [0xff, 0xfe]));
    }
}
