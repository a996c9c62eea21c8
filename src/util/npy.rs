//! A small reader and writer of NumPy's .npy format (version 1.0), for the 2-D arrays the
//! stages store (keypoints, descriptors, matches, tracks): Python reads them with `np.load`.
//!
//! Layout: the magic `\x93NUMPY`, version 1.0, a little-endian u16 header length, an ASCII
//! dict `{'descr': '<f4', 'fortran_order': False, 'shape': (n, k), }` padded with spaces and a
//! newline to a multiple of 64 bytes, then the data in row-major (C) order.

const MAGIC: &[u8] = b"\x93NUMPY";
const ALIGN: usize = 64;

/// Element types armcal stores.
pub trait NpyElement: Copy + Default {
    const DESCR: &'static str;
    const SIZE: usize;
    fn write_le(self, out: &mut Vec<u8>);
    fn read_le(bytes: &[u8]) -> Self;
}

macro_rules! element {
    ($t:ty, $descr:expr) => {
        impl NpyElement for $t {
            const DESCR: &'static str = $descr;
            const SIZE: usize = std::mem::size_of::<$t>();
            fn write_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn read_le(bytes: &[u8]) -> Self {
                let mut a = [0u8; std::mem::size_of::<$t>()];
                a.copy_from_slice(&bytes[..std::mem::size_of::<$t>()]);
                <$t>::from_le_bytes(a)
            }
        }
    };
}
element!(u8, "|u1");
element!(u32, "<u4");
element!(f32, "<f4");
element!(f64, "<f8");

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NpyError {
    #[error("not a .npy file (bad magic or version)")]
    Magic,
    #[error("unexpected .npy header: {0}")]
    Header(String),
    #[error("the .npy data holds {got} bytes, its header promises {want}")]
    Size { got: usize, want: usize },
}

/// Serialises a row-major `rows x cols` array.
pub fn to_npy<T: NpyElement>(data: &[T], rows: usize, cols: usize) -> Vec<u8> {
    debug_assert_eq!(data.len(), rows * cols);
    let dict = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': ({rows}, {cols}), }}",
        T::DESCR
    );
    let unpadded = MAGIC.len() + 2 + 2 + dict.len() + 1;
    let pad = (ALIGN - unpadded % ALIGN) % ALIGN;
    let header_len = dict.len() + pad + 1;
    let mut out = Vec::with_capacity(unpadded + pad + data.len() * T::SIZE);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header_len as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend(std::iter::repeat_n(b' ', pad));
    out.push(b'\n');
    for &v in data {
        v.write_le(&mut out);
    }
    out
}

/// Parses a 2-D array of element type `T`; returns (data, rows, cols).
pub fn from_npy<T: NpyElement>(bytes: &[u8]) -> Result<(Vec<T>, usize, usize), NpyError> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC || bytes[6] != 1 {
        return Err(NpyError::Magic);
    }
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let start = 10 + header_len;
    let header = std::str::from_utf8(bytes.get(10..start).ok_or(NpyError::Magic)?)
        .map_err(|_| NpyError::Header("not ASCII".into()))?;
    if !header.contains(&format!("'descr': '{}'", T::DESCR))
        || !header.contains("'fortran_order': False")
    {
        return Err(NpyError::Header(format!(
            "want descr {} in C order, got {}",
            T::DESCR,
            header.trim()
        )));
    }
    let shape = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| NpyError::Header("no shape".into()))?;
    let dims: Vec<usize> = shape
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap_or(usize::MAX))
        .collect();
    let (rows, cols) = match dims.as_slice() {
        [r, c] if *r != usize::MAX && *c != usize::MAX => (*r, *c),
        _ => return Err(NpyError::Header(format!("want a 2-D shape, got ({shape})"))),
    };
    let body = &bytes[start..];
    let want = rows
        .checked_mul(cols)
        .and_then(|n| n.checked_mul(T::SIZE))
        .ok_or_else(|| NpyError::Header(format!("shape ({shape}) is too large")))?;
    if body.len() != want {
        return Err(NpyError::Size {
            got: body.len(),
            want,
        });
    }
    Ok((
        body.chunks_exact(T::SIZE).map(T::read_le).collect(),
        rows,
        cols,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_alignment() {
        let data: Vec<f32> = (0..15).map(|v| v as f32 * 0.5).collect();
        let bytes = to_npy(&data, 5, 3);
        assert_eq!((bytes.len() - 15 * 4) % 64, 0);
        assert_eq!(from_npy::<f32>(&bytes).unwrap(), (data, 5, 3));
        assert!(matches!(from_npy::<u8>(&bytes), Err(NpyError::Header(_))));
        assert_eq!(
            from_npy::<f32>(&bytes[..bytes.len() - 1]),
            Err(NpyError::Size { got: 59, want: 60 })
        );
        let empty = to_npy::<u32>(&[], 0, 3);
        assert_eq!(from_npy::<u32>(&empty).unwrap(), (vec![], 0, 3));
    }
}
