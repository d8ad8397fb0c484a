//! openpi's msgpack-numpy encoding, byte for byte (`openpi_client/msgpack_numpy.py`): an array is a
//! map whose four keys are msgpack *bin* — `__ndarray__: true`, `data` (the C-order little-endian
//! bytes), `dtype` (numpy's `dtype.str`, a msgpack str such as `"|u1"` or `"<f8"`), `shape` (an
//! array of ints); a numpy scalar is `__npgeneric__`, `data` (the value), `dtype`. Everything else is
//! plain msgpack: str keys, str prompts, ints, floats, maps, arrays.

use rmpv::Value;

/// The numpy element types h2r reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    U8,
    Bool,
    I32,
    I64,
    F32,
    F64,
}

impl Dtype {
    /// numpy's `dtype.str`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Self::U8 => "|u1",
            Self::Bool => "|b1",
            Self::I32 => "<i4",
            Self::I64 => "<i8",
            Self::F32 => "<f4",
            Self::F64 => "<f8",
        }
    }

    /// Bytes per element.
    #[must_use]
    pub fn size(self) -> usize {
        match self {
            Self::U8 | Self::Bool => 1,
            Self::I32 | Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }

    /// The dtype of numpy's `dtype.str` (`"<f4"`, `"|u1"`, …; `"=…"` and a bare `"u1"` too).
    pub fn parse(s: &str) -> Result<Self, String> {
        let body = s.trim_start_matches(['<', '|', '=']);
        match body {
            "u1" => Ok(Self::U8),
            "b1" => Ok(Self::Bool),
            "i4" => Ok(Self::I32),
            "i8" => Ok(Self::I64),
            "f4" => Ok(Self::F32),
            "f8" => Ok(Self::F64),
            _ if s.starts_with('>') => Err(format!("dtype `{s}` is big-endian; send little-endian arrays")),
            _ => Err(format!("dtype `{s}` is not one of |u1, |b1, <i4, <i8, <f4, <f8")),
        }
    }
}

/// A numpy array as it travels: its dtype, shape and raw bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    #[must_use]
    pub fn u8(shape: Vec<usize>, data: Vec<u8>) -> Self {
        Self { dtype: Dtype::U8, shape, data }
    }

    #[must_use]
    pub fn f64(shape: Vec<usize>, values: &[f64]) -> Self {
        Self { dtype: Dtype::F64, shape, data: values.iter().flat_map(|v| v.to_le_bytes()).collect() }
    }

    #[must_use]
    pub fn f32(shape: Vec<usize>, values: &[f32]) -> Self {
        Self { dtype: Dtype::F32, shape, data: values.iter().flat_map(|v| v.to_le_bytes()).collect() }
    }

    /// Elements the shape holds.
    #[must_use]
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The elements as f64 (exact for every dtype here but i64 beyond 2⁵³).
    #[must_use]
    pub fn to_f64(&self) -> Vec<f64> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|c| match self.dtype {
                Dtype::U8 => f64::from(c[0]),
                Dtype::Bool => f64::from(u8::from(c[0] != 0)),
                Dtype::I32 => f64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                #[allow(clippy::cast_precision_loss)]
                Dtype::I64 => i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f64,
                Dtype::F32 => f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                Dtype::F64 => f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]),
            })
            .collect()
    }

    /// The map openpi's `pack_array` writes.
    #[must_use]
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(self.data.clone())),
            (Value::Binary(b"dtype".to_vec()), Value::from(self.dtype.as_str())),
            (Value::Binary(b"shape".to_vec()), Value::Array(self.shape.iter().map(|&d| Value::from(d)).collect())),
        ])
    }

    /// An array from openpi's encoding: `None` when `v` is not an encoded array, an error when it
    /// is one but malformed (`name` says which key it was, for the message). A numpy scalar
    /// (`__npgeneric__`) reads as a 0-dimensional array.
    pub fn from_value(v: &Value, name: &str) -> Result<Option<Self>, String> {
        let Some(map) = v.as_map() else { return Ok(None) };
        // The marker keys are bin, as numpy's encoder writes them; a str-keyed lookalike is a dict.
        let get = |k: &[u8]| map.iter().find(|(key, _)| matches!(key, Value::Binary(b) if b == k)).map(|(_, v)| v);
        let dtype = |what: &str| {
            get(b"dtype")
                .and_then(Value::as_str)
                .ok_or_else(|| format!("{what} without a str `dtype`"))
                .and_then(Dtype::parse)
                .map_err(|e| format!("`{name}`: {e}"))
        };
        if let Some(flag) = get(b"__npgeneric__") {
            if flag.as_bool() != Some(true) {
                return Ok(None);
            }
            let dtype = dtype("a numpy scalar")?;
            let x = get(b"data").ok_or_else(|| format!("`{name}`: a numpy scalar without `data`"))?;
            let f = scalar_f64(x).ok_or_else(|| format!("`{name}`: a numpy scalar whose `data` is not a number"))?;
            let a = match dtype {
                Dtype::F32 => Self::f32(vec![], &[f as f32]),
                _ => Self::f64(vec![], &[f]),
            };
            return Ok(Some(a));
        }
        let Some(flag) = get(b"__ndarray__") else { return Ok(None) };
        if flag.as_bool() != Some(true) {
            return Ok(None);
        }
        let dtype = dtype("an array")?;
        let shape = get(b"shape")
            .and_then(Value::as_array)
            .ok_or_else(|| format!("`{name}`: an array without a `shape` list"))?
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| format!("`{name}`: `shape` holds something other than non-negative ints"))?;
        let data = get(b"data")
            .and_then(Value::as_slice)
            .ok_or_else(|| format!("`{name}`: an array without bin `data`"))?
            .to_vec();
        let want = shape.iter().try_fold(dtype.size(), |a, &d| a.checked_mul(d));
        if want != Some(data.len()) {
            return Err(format!(
                "`{name}`: shape {shape:?} of {} needs {} bytes, `data` has {}",
                dtype.as_str(),
                want.map_or_else(|| "too many".to_string(), |w| w.to_string()),
                data.len()
            ));
        }
        Ok(Some(Self { dtype, shape, data }))
    }
}

/// A msgpack number (int or float) as f64.
#[must_use]
pub fn scalar_f64(v: &Value) -> Option<f64> {
    match v {
        Value::F64(x) => Some(*x),
        Value::F32(x) => Some(f64::from(*x)),
        #[allow(clippy::cast_precision_loss)]
        Value::Integer(i) => i.as_i64().map(|x| x as f64).or_else(|| i.as_u64().map(|x| x as f64)),
        Value::Boolean(b) => Some(f64::from(u8::from(*b))),
        _ => None,
    }
}

/// One message's bytes.
#[must_use]
pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// A message's value; nesting deeper than 64 levels is refused.
pub fn unpack(bytes: &[u8]) -> Result<Value, String> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_with_max_depth(&mut rd, 64).map_err(|e| format!("not msgpack: {e}"))?;
    if !rd.is_empty() {
        return Err(format!("not one msgpack value: {} bytes left over", rd.len()));
    }
    Ok(v)
}

/// A str-keyed map, in the given order.
#[must_use]
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

/// The value under str key `k` of a map (`None` when `v` is not a map or has no such key).
#[must_use]
pub fn get<'a>(v: &'a Value, k: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find(|(key, _)| key.as_str() == Some(k)).map(|(_, v)| v)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn an_array_packs_to_the_bytes_openpi_writes() {
        // openpi_client.msgpack_numpy.packb({"actions": np.arange(6, dtype=np.float32).reshape(2, 3)})
        let a = NdArray::f32(vec![2, 3], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        let bytes = pack(&map(vec![("actions", a.to_value())]));
        let mut want = vec![0x81, 0xa7]; // a map of one entry; a str of 7 bytes
        want.extend(b"actions");
        want.extend([0x84, 0xc4, 0x0b]);
        want.extend(b"__ndarray__");
        want.extend([0xc3, 0xc4, 0x04]);
        want.extend(b"data");
        want.extend([0xc4, 0x18]);
        for i in 0..6 {
            want.extend((i as f32).to_le_bytes());
        }
        want.extend([0xc4, 0x05]);
        want.extend(b"dtype");
        want.extend([0xa3]);
        want.extend(b"<f4");
        want.extend([0xc4, 0x05]);
        want.extend(b"shape");
        want.extend([0x92, 0x02, 0x03]);
        assert_eq!(bytes, want);
        let back = unpack(&bytes).unwrap();
        let arr = NdArray::from_value(get(&back, "actions").unwrap(), "actions").unwrap().unwrap();
        assert_eq!(arr, a);
        assert_eq!(arr.to_f64(), vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    }

    #[test]
    fn malformed_arrays_are_named_errors_and_plain_maps_are_not_arrays() {
        let bad = Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(vec![0; 7])),
            (Value::Binary(b"dtype".to_vec()), Value::from("<f8")),
            (Value::Binary(b"shape".to_vec()), Value::Array(vec![Value::from(2)])),
        ]);
        let e = NdArray::from_value(&bad, "actions").unwrap_err();
        assert!(e.contains("`actions`") && e.contains("16 bytes") && e.contains("has 7"), "{e}");
        let e = Dtype::parse(">f8").unwrap_err();
        assert!(e.contains("big-endian"), "{e}");
        assert!(Dtype::parse("<c16").is_err());
        // A str-keyed lookalike is an ordinary dict, as in numpy's decoder.
        let lookalike = map(vec![("__ndarray__", Value::Boolean(true))]);
        assert_eq!(NdArray::from_value(&lookalike, "x").unwrap(), None);
        assert!(unpack(&[0x92, 0x01]).is_err()); // an array of two holding one
        assert!(unpack(&[0x01, 0x02]).unwrap_err().contains("left over"));
    }
}
