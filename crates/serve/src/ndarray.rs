//! numpy arrays on the wire, as openpi's `msgpack_numpy` packs them: a msgpack map with binary
//! keys `{b"__ndarray__": true, b"data": <C-order bytes>, b"dtype": "<f4", b"shape": [..]}`;
//! numpy scalars as `{b"__npgeneric__": true, b"data": value, b"dtype": ".."}`.

use rmpv::Value;

/// Element types the server reads and writes (little-endian, as numpy's `dtype.str` names them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    Bool,
    U8,
    U16,
    I32,
    I64,
    F32,
    F64,
}

impl Dtype {
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "|b1" => Self::Bool,
            "|u1" => Self::U8,
            "<u2" => Self::U16,
            "<i4" => Self::I32,
            "<i8" => Self::I64,
            "<f4" => Self::F32,
            "<f8" => Self::F64,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "|b1",
            Self::U8 => "|u1",
            Self::U16 => "<u2",
            Self::I32 => "<i4",
            Self::I64 => "<i8",
            Self::F32 => "<f4",
            Self::F64 => "<f8",
        }
    }

    pub fn item_size(self) -> usize {
        match self {
            Self::Bool | Self::U8 => 1,
            Self::U16 => 2,
            Self::I32 | Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, Self::F32 | Self::F64)
    }
}

/// One array: its element type, shape and C-order little-endian bytes (length checked).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

fn key_is(k: &Value, name: &str) -> bool {
    match k {
        Value::Binary(b) => b == name.as_bytes(),
        Value::String(s) => s.as_str() == Some(name),
        _ => false,
    }
}

/// The value under `name` in a msgpack map with binary (or string) keys.
pub fn field<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v)
}

impl NdArray {
    /// An f32 array.
    pub fn from_f32(shape: &[usize], values: &[f32]) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self { dtype: Dtype::F32, shape: shape.to_vec(), data }
    }

    /// The array a msgpack value packs; `Ok(None)` when the value is not an ndarray map.
    pub fn from_value(value: &Value) -> Result<Option<Self>, String> {
        let Value::Map(map) = value else { return Ok(None) };
        if field(map, "__ndarray__").is_none() {
            return Ok(None);
        }
        let dtype_name = match field(map, "dtype") {
            Some(Value::String(s)) => s.as_str().unwrap_or_default().to_string(),
            Some(Value::Binary(b)) => String::from_utf8_lossy(b).into_owned(),
            _ => return Err("ndarray without a `dtype` string".into()),
        };
        let dtype = Dtype::parse(&dtype_name).ok_or_else(|| {
            format!(
                "ndarray dtype `{dtype_name}` is not supported (use one of |b1 |u1 <u2 <i4 <i8 <f4 <f8: \
                 little-endian bool, uint8, uint16, int32, int64, float32, float64)"
            )
        })?;
        let shape = match field(map, "shape") {
            Some(Value::Array(dims)) => dims
                .iter()
                .map(|d| {
                    d.as_u64()
                        .map(|d| d as usize)
                        .ok_or_else(|| format!("ndarray shape entry {d} is not a size"))
                })
                .collect::<Result<Vec<_>, _>>()?,
            _ => return Err("ndarray without a `shape` list".into()),
        };
        let data = match field(map, "data") {
            Some(Value::Binary(b)) => b.clone(),
            _ => return Err("ndarray without binary `data`".into()),
        };
        let expected = shape
            .iter()
            .try_fold(dtype.item_size(), |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| format!("ndarray shape {shape:?} is too large"))?;
        if data.len() != expected {
            return Err(format!(
                "ndarray of shape {shape:?} and dtype {} needs {expected} bytes of data, has {}",
                dtype.name(),
                data.len()
            ));
        }
        Ok(Some(Self { dtype, shape, data }))
    }

    /// The msgpack value that openpi's `msgpack_numpy.unpackb` turns into this numpy array.
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(self.data.clone())),
            (Value::Binary(b"dtype".to_vec()), Value::String(self.dtype.name().into())),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(self.shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The elements as f32 (integers converted, booleans as 0/1). A finite f64 beyond f32's
    /// range saturates at ±f32::MAX rather than becoming infinite, so that range checks see a
    /// corrupted value, not a depth sensor's "no return" (+inf).
    pub fn to_f32(&self) -> Vec<f32> {
        let n = self.dtype.item_size();
        self.data
            .chunks_exact(n)
            .map(|b| match self.dtype {
                Dtype::Bool | Dtype::U8 => b[0] as f32,
                Dtype::U16 => u16::from_le_bytes([b[0], b[1]]) as f32,
                Dtype::I32 => i32::from_le_bytes(b.try_into().expect("4 bytes")) as f32,
                Dtype::I64 => i64::from_le_bytes(b.try_into().expect("8 bytes")) as f32,
                Dtype::F32 => f32::from_le_bytes(b.try_into().expect("4 bytes")),
                Dtype::F64 => {
                    let v = f64::from_le_bytes(b.try_into().expect("8 bytes"));
                    if v.is_finite() {
                        v.clamp(-f32::MAX as f64, f32::MAX as f64) as f32
                    } else {
                        v as f32
                    }
                }
            })
            .collect()
    }
}

/// The number a numpy scalar (`__npgeneric__`) or a plain msgpack number holds.
pub fn scalar(value: &Value) -> Option<f64> {
    match value {
        Value::Map(map) if field(map, "__npgeneric__").is_some() => field(map, "data").and_then(scalar),
        Value::F32(v) => Some(*v as f64),
        Value::F64(v) => Some(*v),
        Value::Integer(i) => i.as_f64(),
        Value::Boolean(b) => Some(if *b { 1.0 } else { 0.0 }),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_and_lengths_are_checked() {
        let a = NdArray::from_f32(&[2, 3], &[0.0, 1.0, 2.0, 3.0, 4.0, -5.5]);
        let back = NdArray::from_value(&a.to_value()).unwrap().unwrap();
        assert_eq!(back, a);
        assert_eq!(back.to_f32(), vec![0.0, 1.0, 2.0, 3.0, 4.0, -5.5]);
        assert_eq!(NdArray::from_value(&Value::from("text")).unwrap(), None);

        let Value::Map(mut map) = a.to_value() else { unreachable!() };
        map[1].1 = Value::Binary(vec![0; 7]);
        let err = NdArray::from_value(&Value::Map(map.clone())).unwrap_err();
        assert!(err.contains("needs 24 bytes of data, has 7"), "{err}");
        map[2].1 = Value::from(">f4");
        assert!(NdArray::from_value(&Value::Map(map.clone())).unwrap_err().contains("not supported"));
        map[2].1 = Value::from("<f4");
        map[3].1 = Value::Array(vec![Value::from(u64::MAX), Value::from(u64::MAX)]);
        assert!(NdArray::from_value(&Value::Map(map)).unwrap_err().contains("too large"));
    }

    #[test]
    fn integer_and_scalar_values_convert() {
        let u16s = NdArray { dtype: Dtype::U16, shape: vec![2], data: vec![0xe8, 0x03, 0x01, 0x00] };
        assert_eq!(u16s.to_f32(), vec![1000.0, 1.0]);
        let generic = Value::Map(vec![
            (Value::Binary(b"__npgeneric__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::F64(0.25)),
            (Value::Binary(b"dtype".to_vec()), Value::from("<f8")),
        ]);
        assert_eq!(scalar(&generic), Some(0.25));
        assert_eq!(scalar(&Value::from(3)), Some(3.0));
    }
}
