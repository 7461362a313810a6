//! Weight files: safetensors whose tensor names are the module paths, with the
//! config that built them and a SHA-256 of the tensor data in the header
//! (written by `train/weights.py`). Loaded from bytes, so the browser can hand
//! them over.

use candle_core::Device;
use candle_nn::VarBuilder;
use safetensors::SafeTensors;
use sha2::{Digest, Sha256};

use crate::data::shard::header_len;
use crate::error::{Error, Result};

/// The weight-file format version this build reads.
pub const WEIGHTS_VERSION: &str = "1";

/// A parsed, checked weight file.
pub struct WeightFile<'a> {
    bytes: &'a [u8],
    config: String,
}

impl<'a> WeightFile<'a> {
    /// Checks the header: kind, version and the checksum of the tensor data.
    pub fn parse(bytes: &'a [u8], name: &str, kind: &str) -> Result<Self> {
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::format(name, format!("not a readable safetensors file ({e}); truncated or corrupt?")))?;
        let m = meta.metadata().clone().unwrap_or_default();
        let get = |k: &str| {
            m.get(k).cloned().ok_or_else(|| Error::format(name, format!("no `{k}` in the header; not an egopm weight file")))
        };
        let found = get("egopm_kind")?;
        if found != kind {
            return Err(Error::format(name, format!("holds `{found}` weights, expected `{kind}`")));
        }
        let version = get("format_version")?;
        if version != WEIGHTS_VERSION {
            return Err(Error::format(name, format!("weight format {version}, this egopm reads {WEIGHTS_VERSION}")));
        }
        let want = get("sha256")?;
        let n = header_len(bytes, name)?;
        let got = hex(&Sha256::digest(&bytes[8 + n..]));
        if got != want {
            return Err(Error::format(name, format!("checksum mismatch: tensor data hashes to {got}, the header says {want}; the file is corrupt or was edited")));
        }
        Ok(WeightFile { bytes, config: get("config")? })
    }

    /// The config that built the weights.
    pub fn config<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<T> {
        serde_json::from_str(&self.config)
            .map_err(|e| Error::format(name, format!("config does not match this egopm's schema: {e}")))
    }

    /// A VarBuilder over the tensors, in f32.
    pub fn var_builder(&self, device: &Device) -> Result<VarBuilder<'static>> {
        let tensors = candle_core::safetensors::load_buffer(self.bytes, device)?;
        Ok(VarBuilder::from_tensors(tensors, candle_core::DType::F32, device))
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}
