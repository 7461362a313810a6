//! Weight files: safetensors whose tensor names are the module paths, with the
//! config that built them and a SHA-256 of the tensor data in the header
//! (written by `train/io/weights.py`). Loaded from bytes, so the browser can hand
//! them over.
//!
//! Format 2 is format 1 with some tensors quantized ([`quantize`], `egopm
//! quantize`): such a tensor is stored as a flat `U8` tensor of candle's
//! GGML blocks (Q8_0: 32 weights in 34 bytes; Q4_0: 32 in 18; F16), its
//! type and shape in the header's `quantized` map, and is dequantized to
//! f32 when loaded; Q8_0 tensors also keep their blocks as stored, which
//! the narration's one-row products read as int8 natively
//! ([`crate::kernels::q8`]). Elsewhere compute stays f32: candle's quantized
//! matmul is slower in wasm than f32 (it quantizes activations per call and
//! wasm has no int8 dot product), so quantization buys the download size.

use std::collections::{BTreeMap, HashMap};

use candle_core::quantized::{ggml_file::qtensor_from_ggml, GgmlDType, QTensor};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use safetensors::SafeTensors;
use super::sha256_hex;

use crate::error::{Error, Result};
use crate::io::safetensors::header_len;
use crate::model::layers::Vars;

/// The weight-file format version written for f32 files.
pub const WEIGHTS_VERSION: &str = "1";
/// The version written for files with quantized tensors (this build reads both).
pub const QUANTIZED_VERSION: &str = "2";

/// How a tensor is stored in a format-2 file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quant {
    Q8_0,
    Q4_0,
    F16,
}

impl Quant {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "q8_0" => Ok(Quant::Q8_0),
            "q4_0" => Ok(Quant::Q4_0),
            "f16" => Ok(Quant::F16),
            _ => Err(Error::Invalid(format!("unknown quantization `{s}`; use q8_0, q4_0 or f16"))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Quant::Q8_0 => "q8_0",
            Quant::Q4_0 => "q4_0",
            Quant::F16 => "f16",
        }
    }

    fn ggml(self) -> GgmlDType {
        match self {
            Quant::Q8_0 => GgmlDType::Q8_0,
            Quant::Q4_0 => GgmlDType::Q4_0,
            Quant::F16 => GgmlDType::F16,
        }
    }
}

/// Tensors with fewer weights than this stay f32 (biases, norms: a few
/// kilobytes in all, and the most sensitive to rounding).
pub const MIN_QUANTIZED: usize = 1024;

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct QuantizedEntry {
    dtype: String,
    shape: Vec<usize>,
}

/// A parsed, checked weight file.
pub struct WeightFile<'a> {
    bytes: &'a [u8],
    config: String,
    kind: String,
    quantized: BTreeMap<String, QuantizedEntry>,
    tokenizer_sha256: Option<String>,
}

impl<'a> WeightFile<'a> {
    /// Checks the header: kind, version and the checksum of the tensor data.
    pub fn parse(bytes: &'a [u8], name: &str, kind: &str) -> Result<Self> {
        Self::parse_with(bytes, name, kind, true)
    }

    /// [`WeightFile::parse`] of a file whose whole SHA-256 the caller has
    /// checked against a manifest (`egopm` writes manifests of checked
    /// files): the tensor data's own checksum is not computed again.
    pub fn parse_verified(bytes: &'a [u8], name: &str, kind: &str) -> Result<Self> {
        Self::parse_with(bytes, name, kind, false)
    }

    fn parse_with(bytes: &'a [u8], name: &str, kind: &str, check_data: bool) -> Result<Self> {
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
        if version != WEIGHTS_VERSION && version != QUANTIZED_VERSION {
            return Err(Error::format(
                name,
                format!("weight format {version}, this egopm reads {WEIGHTS_VERSION} and {QUANTIZED_VERSION}"),
            ));
        }
        let quantized: BTreeMap<String, QuantizedEntry> = match m.get("quantized") {
            Some(q) if version == QUANTIZED_VERSION => serde_json::from_str(q)
                .map_err(|e| Error::format(name, format!("the `quantized` map is not readable: {e}")))?,
            Some(_) => return Err(Error::format(name, format!("format {version} has no quantized tensors, but the header lists some"))),
            None => BTreeMap::new(),
        };
        let want = get("sha256")?;
        let n = header_len(bytes, name)?;
        let got = if check_data { sha256_hex(&bytes[8 + n..]) } else { want.clone() };
        if got != want {
            return Err(Error::format(name, format!("checksum mismatch: tensor data hashes to {got}, the header says {want}; the file is corrupt or was edited")));
        }
        let tokenizer_sha256 = m.get("tokenizer_sha256").cloned();
        Ok(WeightFile { bytes, config: get("config")?, kind: found, quantized, tokenizer_sha256 })
    }

    /// The SHA-256 of the tokenizer file the weights go with, where the
    /// file names one (`egopm quantize --tokenizer`).
    pub fn tokenizer_sha256(&self) -> Option<&str> {
        self.tokenizer_sha256.as_deref()
    }

    /// Refuses a tokenizer other than the one the header names (if it names one).
    pub fn check_tokenizer(&self, tokenizer: &[u8], name: &str) -> Result<()> {
        match &self.tokenizer_sha256 {
            Some(want) if *want != sha256_hex(tokenizer) => Err(Error::format(
                name,
                format!("these weights go with the tokenizer whose SHA-256 is {want}, not the one given; use the tokenizer.json shipped with them"),
            )),
            _ => Ok(()),
        }
    }

    /// The config's JSON text.
    pub fn config_json(&self) -> &str {
        &self.config
    }

    /// Whether any tensor is stored quantized.
    pub fn is_quantized(&self) -> bool {
        !self.quantized.is_empty()
    }

    /// Every tensor as f32 (quantized ones dequantized), by name.
    pub fn tensors(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        let mut tensors = candle_core::safetensors::load_buffer(self.bytes, device)?;
        for (name, q) in &self.quantized {
            let raw = tensors.remove(name).ok_or_else(|| {
                Error::format(&self.kind, format!("the header lists a quantized `{name}` that the file lacks"))
            })?;
            let (t, _) = dequantize(&raw, q, name)?;
            tensors.insert(name.clone(), t);
        }
        Ok(tensors)
    }

    /// The config that built the weights.
    pub fn config<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<T> {
        serde_json::from_str(&self.config)
            .map_err(|e| Error::format(name, format!("config does not match this egopm's schema: {e}")))
    }

    /// The weights a model is built from, on the CPU: every tensor as f32
    /// and, for tensors stored as Q8_0, their blocks as stored (the layers
    /// that run one-row products read those).
    pub fn vars(&self) -> Result<Vars> {
        let device = Device::Cpu;
        let tensors = candle_core::safetensors::load_buffer(self.bytes, &device)?;
        let mut q8 = HashMap::new();
        let mut all = HashMap::new();
        for (name, t) in tensors {
            match self.quantized.get(&name) {
                Some(q) => {
                    let (dequantized, blocks) = dequantize(&t, q, &name)?;
                    if q.dtype == Quant::Q8_0.name() {
                        q8.insert(name.clone(), blocks);
                    }
                    all.insert(name, dequantized);
                }
                None => {
                    all.insert(name, t);
                }
            }
        }
        if let Some(name) = self.quantized.keys().find(|n| !all.contains_key(*n)) {
            return Err(Error::format(&self.kind, format!("the header lists a quantized `{name}` that the file lacks")));
        }
        Ok(Vars::new(VarBuilder::from_tensors(all, DType::F32, &device), q8))
    }
}

/// A stored quantized tensor -> f32 (its header shape) and its raw blocks.
fn dequantize(raw: &Tensor, q: &QuantizedEntry, name: &str) -> Result<(Tensor, Vec<u8>)> {
    let bad = |m: String| Error::format(name, m);
    let quant = Quant::parse(&q.dtype).map_err(|e| bad(e.to_string()))?;
    let n: usize = q.shape.iter().product();
    let g = quant.ggml();
    if n == 0 || n % g.block_size() != 0 {
        return Err(bad(format!("quantized shape {:?} is not whole {}-weight blocks", q.shape, g.block_size())));
    }
    let want = n / g.block_size() * g.type_size();
    let bytes = raw.to_dtype(DType::U8)?.flatten_all()?.to_vec1::<u8>()?;
    if raw.dtype() != DType::U8 || bytes.len() != want {
        return Err(bad(format!("{} holds {} bytes of {:?}, expected {want} bytes of U8", q.dtype, bytes.len(), raw.dtype())));
    }
    // candle reads the blocks in place: hand it an 8-byte-aligned copy
    let mut aligned = vec![0u64; want.div_ceil(8)];
    let view = unsafe { std::slice::from_raw_parts_mut(aligned.as_mut_ptr() as *mut u8, want) };
    view.copy_from_slice(&bytes);
    let qt = qtensor_from_ggml(g, view, vec![n], &Device::Cpu)?;
    Ok((qt.dequantize(&Device::Cpu)?.reshape(q.shape.as_slice())?, bytes))
}

/// A weight file of whatever kind its header names.
fn parse_any<'a>(bytes: &'a [u8], name: &str) -> Result<WeightFile<'a>> {
    let (_, meta) = SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::format(name, format!("not a readable safetensors file ({e}); truncated or corrupt?")))?;
    let kind = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("egopm_kind").cloned())
        .ok_or_else(|| Error::format(name, "no `egopm_kind` in the header; not an egopm weight file"))?;
    WeightFile::parse(bytes, name, &kind)
}

/// The file of `tensors` with the header `meta` and, in it, the SHA-256 of
/// the tensor data.
fn serialize_checked(tensors: &[(String, Tensor)], mut meta: HashMap<String, String>, name: &str) -> Result<Vec<u8>> {
    meta.insert("sha256".into(), "0".repeat(64));
    let ser = |meta: &HashMap<String, String>| {
        safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(meta.clone()))
            .map_err(|e| Error::Invalid(format!("writing {name}: {e}")))
    };
    let draft = ser(&meta)?;
    let n = header_len(&draft, name)?;
    meta.insert("sha256".into(), sha256_hex(&draft[8 + n..]));
    let data = ser(&meta)?;
    debug_assert_eq!(header_len(&data, name)?, n);
    Ok(data)
}

/// Rewrites an f32 weight file (format 1) with every tensor of at least
/// [`MIN_QUANTIZED`] weights (and a whole number of blocks) stored as
/// `quant` (format 2); kind, config and checksum semantics unchanged. With
/// `tokenizer`, the header names its SHA-256 and loaders check it.
/// -> the new file's bytes and how many tensors were quantized.
pub fn quantize(bytes: &[u8], name: &str, quant: Quant, tokenizer: Option<&[u8]>) -> Result<(Vec<u8>, usize)> {
    let wf = parse_any(bytes, name)?;
    if wf.is_quantized() {
        return Err(Error::Invalid(format!("{name} is already quantized; quantize the f32 file it came from")));
    }
    let g = quant.ggml();
    let mut out: Vec<(String, Tensor)> = Vec::new();
    let mut entries = BTreeMap::new();
    let mut names: Vec<_> = wf.tensors(&Device::Cpu)?.into_iter().collect();
    names.sort_by(|a, b| a.0.cmp(&b.0));
    for (k, t) in names {
        let n = t.elem_count();
        if t.dtype() == DType::F32 && n >= MIN_QUANTIZED && n % g.block_size() == 0 {
            let qt = QTensor::quantize(&t.flatten_all()?, g)?;
            let data = qt.data()?.to_vec();
            let len = data.len();
            out.push((k.clone(), Tensor::from_vec(data, len, &Device::Cpu)?));
            entries.insert(k, QuantizedEntry { dtype: quant.name().into(), shape: t.dims().to_vec() });
        } else {
            out.push((k, t));
        }
    }
    let quantized = serde_json::to_string(&entries).map_err(|e| Error::Invalid(e.to_string()))?;
    let mut meta: HashMap<String, String> = HashMap::from([
        ("egopm_kind".into(), wf.kind.clone()),
        ("format_version".into(), QUANTIZED_VERSION.into()),
        ("config".into(), wf.config.clone()),
        ("quantized".into(), quantized),
    ]);
    if let Some(t) = tokenizer {
        meta.insert("tokenizer_sha256".into(), sha256_hex(t));
    }
    Ok((serialize_checked(&out, meta, name)?, entries.len()))
}

/// Rewrites a quantized weight file (format 2) as f32 (format 1): every
/// tensor dequantized, kind and config unchanged, a new checksum (the
/// tokenizer reference kept). What the training side reads, so a shipped
/// quantized model can be fine-tuned or inspected in PyTorch.
/// -> the new file's bytes and how many tensors were dequantized.
pub fn dequantize_file(bytes: &[u8], name: &str) -> Result<(Vec<u8>, usize)> {
    let wf = parse_any(bytes, name)?;
    if !wf.is_quantized() {
        return Err(Error::Invalid(format!("{name} holds no quantized tensors; it is already f32")));
    }
    let mut tensors: Vec<_> = wf.tensors(&Device::Cpu)?.into_iter().collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let mut meta: HashMap<String, String> = HashMap::from([
        ("egopm_kind".into(), wf.kind.clone()),
        ("format_version".into(), WEIGHTS_VERSION.into()),
        ("config".into(), wf.config.clone()),
    ]);
    if let Some(t) = &wf.tokenizer_sha256 {
        meta.insert("tokenizer_sha256".into(), t.clone());
    }
    Ok((serialize_checked(&tensors, meta, name)?, wf.quantized.len()))
}

