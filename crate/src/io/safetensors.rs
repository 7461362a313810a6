//! The safetensors container, below what `safetensors` itself checks: the
//! header's length, read before anything else so a truncated or foreign
//! file is named as such.

use crate::error::{Error, Result};

/// Length of the JSON header of a safetensors file, from its first 8 bytes.
pub fn header_len(head: &[u8], name: &str) -> Result<usize> {
    let b: [u8; 8] = head
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(|| Error::format(name, "shorter than a safetensors header; truncated file?"))?;
    let n = u64::from_le_bytes(b);
    if n > 100_000_000 {
        return Err(Error::format(name, format!("header length {n} is implausible; not a safetensors file")));
    }
    Ok(n as usize)
}
