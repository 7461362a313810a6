//! The model manifest (`assets/model.json`): for each file of one model
//! (`stage1`, `tokenizer`, optionally `stage2` and `ood`, the out-of-domain
//! statistics), its path relative to the
//! manifest, its size and its SHA-256. `egopm manifest` writes it; the
//! page's worker and the Python bindings read it.

use serde::Deserialize;
use std::collections::BTreeMap;

use super::sha256_hex;
use crate::error::{Error, Result};

/// The manifest of `files`: (name, path relative to the manifest, bytes).
pub fn manifest(files: &[(&str, &str, &[u8])]) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for (name, path, bytes) in files {
        m.insert(
            name.to_string(),
            serde_json::json!({"path": path, "bytes": bytes.len(), "sha256": sha256_hex(bytes)}),
        );
    }
    serde_json::json!({"format": "egopm-model", "version": 1, "files": m})
}

#[derive(Deserialize)]
struct Entry {
    path: String,
    bytes: u64,
    sha256: String,
}

#[derive(Deserialize)]
struct Manifest {
    format: String,
    version: u32,
    files: BTreeMap<String, Entry>,
}

/// A model's files, read and checked against their manifest.
#[derive(Debug, Clone)]
pub struct ModelFiles {
    pub stage1: Vec<u8>,
    pub tokenizer: Vec<u8>,
    pub stage2: Option<Vec<u8>>,
    pub ood: Option<Vec<u8>>,
}

/// One listed file: its path relative to the manifest, size and SHA-256.
#[derive(Debug, Clone, PartialEq)]
pub struct Listed {
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
}

/// Parses a manifest's bytes (`name` for messages): the files it lists by
/// role. Refuses other formats, absolute paths and paths leaving the
/// manifest's directory, and a manifest without `stage1` or `tokenizer`.
pub fn parse(text: &[u8], name: &str) -> Result<BTreeMap<String, Listed>> {
    let m: Manifest = serde_json::from_slice(text).map_err(|e| Error::Invalid(format!("{name}: not a model manifest ({e})")))?;
    if m.format != "egopm-model" || m.version != 1 {
        return Err(Error::Invalid(format!(
            "{name}: format {:?} version {}; this build reads \"egopm-model\" version 1",
            m.format, m.version
        )));
    }
    for need in ["stage1", "tokenizer"] {
        if !m.files.contains_key(need) {
            return Err(Error::Invalid(format!("{name}: no {need:?} file listed")));
        }
    }
    let mut out = BTreeMap::new();
    for (role, e) in m.files {
        let p = std::path::Path::new(&e.path);
        if e.path.is_empty() || p.is_absolute() || p.components().any(|c| !matches!(c, std::path::Component::Normal(_))) {
            return Err(Error::Invalid(format!(
                "{name}: {role}'s path {:?} must be relative and stay in the manifest's directory",
                e.path
            )));
        }
        if e.sha256.len() != 64 || !e.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(Error::Invalid(format!("{name}: {role}'s sha256 {:?} is not 64 hex digits", e.sha256)));
        }
        out.insert(role, Listed { path: e.path, bytes: e.bytes, sha256: e.sha256.to_ascii_lowercase() });
    }
    Ok(out)
}

/// Reads a manifest and the files it names (relative to it), each checked
/// for its size and SHA-256.
#[cfg(not(target_arch = "wasm32"))]
pub fn read(path: &std::path::Path) -> Result<ModelFiles> {
    let text = super::read_capped(path, super::MAX_SMALL_BYTES, "manifest")?;
    let files = parse(&text, &path.display().to_string())?;
    let dir = path.parent().unwrap_or(std::path::Path::new("."));
    let file = |name: &str| -> Result<Option<Vec<u8>>> {
        let Some(e) = files.get(name) else { return Ok(None) };
        let p = dir.join(&e.path);
        let bytes = super::read_capped(&p, super::MAX_WEIGHT_BYTES, name)?;
        if bytes.len() as u64 != e.bytes || sha256_hex(&bytes) != e.sha256 {
            return Err(Error::Invalid(format!(
                "{}: {} bytes with SHA-256 {}, but {} lists {} bytes with SHA-256 {} (a file changed since the manifest was written: run `egopm manifest`)",
                p.display(),
                bytes.len(),
                sha256_hex(&bytes),
                path.display(),
                e.bytes,
                e.sha256
            )));
        }
        Ok(Some(bytes))
    };
    let need = |name: &str| -> Result<Vec<u8>> {
        file(name)?.ok_or_else(|| Error::Invalid(format!("{}: no {name:?} file listed", path.display())))
    };
    Ok(ModelFiles { stage1: need("stage1")?, tokenizer: need("tokenizer")?, stage2: file("stage2")?, ood: file("ood")? })
}
