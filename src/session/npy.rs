//! Minimal NumPy `.npy` (format 1.0) reader and writer for little-endian float32 arrays, the
//! format of range data and ground-truth arrays, so that a lab can write them with `numpy.save`.

use std::path::Path;

/// A dense float32 array in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Why a `.npy` file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a .npy file ({why})")]
    Format { path: String, why: String },
    #[error("{path}: dtype {dtype} is not supported (want little-endian float32 '<f4')")]
    Dtype { path: String, dtype: String },
}

const MAGIC: &[u8] = b"\x93NUMPY";

impl Array {
    /// An array of the given shape filled with `value`.
    pub fn filled(shape: &[usize], value: f32) -> Array {
        Array {
            shape: shape.to_vec(),
            data: vec![value; shape.iter().product()],
        }
    }

    /// Serialises as `.npy` version 1.0, dtype `<f4`, C order.
    pub fn to_bytes(&self) -> Vec<u8> {
        let dims: Vec<String> = self.shape.iter().map(|d| d.to_string()).collect();
        let shape = if dims.len() == 1 {
            format!("({},)", dims[0])
        } else {
            format!("({})", dims.join(", "))
        };
        let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
        // Pad so that the data starts on a 64-byte boundary, header ends in '\n'.
        let unpadded = MAGIC.len() + 2 + 2 + header.len() + 1;
        header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
        header.push('\n');
        let mut out = Vec::with_capacity(MAGIC.len() + 4 + header.len() + 4 * self.data.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&[1, 0]);
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        for v in &self.data {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    /// Parses `.npy` bytes (versions 1.0–3.0, dtype `<f4`, C order); `path` names errors.
    pub fn from_bytes(bytes: &[u8], path: &str) -> Result<Array, NpyError> {
        let bad = |why: &str| NpyError::Format {
            path: path.to_string(),
            why: why.to_string(),
        };
        if bytes.len() < 10 || &bytes[..6] != MAGIC {
            return Err(bad("missing magic"));
        }
        let (header_len, start) = match bytes[6] {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
            2 | 3 if bytes.len() >= 12 => (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            ),
            _ => return Err(bad("unknown version")),
        };
        let end = start
            .checked_add(header_len)
            .filter(|e| *e <= bytes.len())
            .ok_or_else(|| bad("header runs past the end"))?;
        let header = std::str::from_utf8(&bytes[start..end]).map_err(|_| bad("header not text"))?;
        let descr = dict_value(header, "descr").ok_or_else(|| bad("no descr"))?;
        let descr = descr.trim_matches(|c| c == '\'' || c == '"');
        if descr != "<f4" {
            return Err(NpyError::Dtype {
                path: path.to_string(),
                dtype: descr.to_string(),
            });
        }
        if dict_value(header, "fortran_order").map(str::trim) != Some("False") {
            return Err(bad("fortran order is not supported"));
        }
        let shape_text = header
            .find("'shape'")
            .and_then(|i| {
                let rest = &header[i..];
                let open = rest.find('(')?;
                let close = rest.find(')')?;
                (open < close).then(|| &rest[open + 1..close])
            })
            .ok_or_else(|| bad("no shape"))?;
        let shape = shape_text
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse::<usize>().map_err(|_| bad("shape is not integers")))
            .collect::<Result<Vec<_>, _>>()?;
        let count = shape
            .iter()
            .try_fold(1usize, |acc, d| acc.checked_mul(*d))
            .ok_or_else(|| bad("shape overflows"))?;
        let data_bytes = &bytes[end..];
        if data_bytes.len() != count * 4 {
            return Err(bad(&format!(
                "shape {shape:?} needs {} data bytes, file has {}",
                count * 4,
                data_bytes.len()
            )));
        }
        let data = data_bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok(Array { shape, data })
    }

    /// Reads a `.npy` file.
    pub fn read(path: &Path) -> Result<Array, NpyError> {
        let name = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
            path: name.clone(),
            source,
        })?;
        Array::from_bytes(&bytes, &name)
    }
}

/// The raw text of `key`'s value in a Python dict literal (up to the next top-level comma).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let quoted = format!("'{key}'");
    let i = header.find(&quoted)? + quoted.len();
    let rest = header[i..].trim_start().strip_prefix(':')?;
    let end = rest.find(',').unwrap_or(rest.len());
    Some(rest[..end].trim())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_2d_and_3d() {
        for shape in [vec![3, 4], vec![2, 3, 5], vec![7]] {
            let n: usize = shape.iter().product();
            let a = Array {
                shape: shape.clone(),
                data: (0..n).map(|i| i as f32 * 0.5 - 3.0).collect(),
            };
            let bytes = a.to_bytes();
            assert_eq!(
                (bytes.len() - 4 * n) % 64,
                0,
                "data must be 64-byte aligned"
            );
            assert_eq!(Array::from_bytes(&bytes, "x").unwrap(), a);
        }
    }

    #[test]
    fn reads_numpy_written_header() {
        // Header exactly as numpy 1.26 writes it for np.zeros((2, 3), dtype='<f4').
        let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";
        let mut h = header.to_string();
        h.push_str(&" ".repeat(118 - h.len() - 1));
        h.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
        bytes.extend_from_slice(h.as_bytes());
        bytes.extend_from_slice(&[0u8; 24]);
        let a = Array::from_bytes(&bytes, "z.npy").unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.data, vec![0.0; 6]);
    }

    #[test]
    fn rejects_wrong_dtype_and_truncation_naming_the_file() {
        let a = Array::filled(&[2, 2], 1.0);
        let mut bytes = a.to_bytes();
        bytes.truncate(bytes.len() - 1);
        let err = Array::from_bytes(&bytes, "range.npy")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("range.npy") && err.contains("data bytes"),
            "{err}"
        );
        let mut f8 = a.to_bytes();
        let at = f8.windows(3).position(|w| w == b"<f4").unwrap();
        f8[at + 2] = b'8';
        let err = Array::from_bytes(&f8, "r.npy").unwrap_err();
        assert!(matches!(err, NpyError::Dtype { .. }), "{err}");
        assert!(Array::from_bytes(b"garbage", "g.npy").is_err());
    }
}
