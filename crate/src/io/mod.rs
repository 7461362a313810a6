//! Reading what a user hands over: weight files ([`weights`], with their
//! quantized tensors), the safetensors container ([`safetensors`]) and
//! frames in image formats ([`frames`]), the model manifest ([`manifest`]).

pub mod frames;
pub mod manifest;
pub mod safetensors;
pub mod weights;

/// Hex SHA-256 of bytes (what the model manifest lists for each file, and
/// the weight files' headers hold).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// At most this many bytes of an image file (a 20-megapixel PNG is far below).
pub const MAX_FRAME_BYTES: u64 = 256 << 20;
/// At most this many bytes of a weight file.
pub const MAX_WEIGHT_BYTES: u64 = 1 << 30;
/// At most this many bytes of a tokenizer, a manifest or another small file.
pub const MAX_SMALL_BYTES: u64 = 16 << 20;

/// Reads a file of at most `limit` bytes: a longer one (or a device that
/// never ends, such as /dev/zero) is refused after `limit + 1` bytes, so an
/// untrusted path cannot exhaust memory. `what` names the file's role.
#[cfg(not(target_arch = "wasm32"))]
pub fn read_capped(path: &std::path::Path, limit: u64, what: &str) -> crate::error::Result<Vec<u8>> {
    use std::io::Read;
    let f = std::fs::File::open(path).map_err(|e| crate::error::Error::io(path, e))?;
    let mut out = Vec::new();
    f.take(limit + 1).read_to_end(&mut out).map_err(|e| crate::error::Error::io(path, e))?;
    if out.len() as u64 > limit {
        return Err(crate::error::Error::Invalid(format!(
            "{}: more than {} MB; {what} files are at most that (is it the right file?)",
            path.display(),
            limit >> 20
        )));
    }
    Ok(out)
}
