//! The fuzz targets' bodies: one function per parser of untrusted bytes.
//! `fuzz_targets/*.rs` hand them libFuzzer's inputs (`bash scripts/fuzz.sh`);
//! `crate/tests/fuzz_regressions.rs` replays the committed seeds and every
//! input that once crashed through them on the stable toolchain.

use egopm::io::weights::WeightFile;
use egopm::model::{stage1::StageOne, stage2::StageTwo, tokenizer::TextTokenizer};
use egopm::web::protocol::Request;
use egopm::web::session::Session;
use std::path::Path;
use std::sync::Mutex;

/// Frame decoding: image files (PNG, JPEG, whatever `image` recognizes) and
/// raw pixel buffers of fuzzed sizes, as the CLI, the worker and the Python
/// bindings hand them over.
pub fn frames(data: &[u8]) {
    let _ = egopm::io::frames::decode_frame(data, "fuzz", 64);
    if data.len() >= 3 {
        let (w, h, c) = (data[0] as u32 % 40 + 1, data[1] as u32 % 40 + 1, 3 + data[2] as u32 % 2);
        let _ = egopm::io::frames::from_pixels(data[3..].to_vec(), w, h, c, "fuzz", 16);
    }
}

/// Weight files: the safetensors header, the egopm metadata (kind, format,
/// config, SHA-256), Q8_0 blocks, and building each model from the tensors.
pub fn weights(data: &[u8]) {
    let _ = StageOne::from_bytes(data, "fuzz");
    let _ = StageTwo::from_bytes(data, "fuzz");
    if let Ok(wf) = WeightFile::parse(data, "fuzz", StageOne::KIND) {
        let _ = wf.vars();
    }
    let _ = egopm::io::weights::dequantize_file(data, "fuzz");
}

/// The model manifest (`assets/model.json`).
pub fn manifest(data: &[u8]) {
    let _ = egopm::io::manifest::parse(data, "fuzz");
}

/// The tokenizer file, then encoding prompts and decoding ids with it.
pub fn tokenizer(data: &[u8]) {
    if let Ok(t) = TextTokenizer::from_bytes(data) {
        let _ = t.encode("open the drawer");
        let _ = t.encode_prompt("pick up the cup and put it on the shelf", 16);
        let _ = t.decode(&[0, 1, 2, 3, 1000, u32::MAX]);
    }
}

type Clock = fn() -> f64;
static SESSION: Mutex<Option<Session<Clock>>> = Mutex::new(None);

fn clock() -> f64 {
    0.0
}

/// The worker's protocol: a message's JSON, then the session handling it
/// with the shipped student (from `assets`) loaded: frames decoded, options
/// checked, Stage I started, a few units of work, and a cancel.
pub fn protocol(data: &[u8], assets: &Path) {
    let Ok(req) = serde_json::from_slice::<Request>(data) else { return };
    let mut guard = SESSION.lock().unwrap_or_else(|e| e.into_inner());
    let s = guard.get_or_insert_with(|| {
        let mut s = Session::new(clock as Clock);
        let read = |p: &str| std::fs::read(assets.join(p)).unwrap_or_default();
        s.load(&read("student/stage1.safetensors"), &read("tokenizer.json"), Some(&read("student/stage2.safetensors")));
        s
    });
    assert!(s.models().is_some(), "the shipped model did not load from {}", assets.display());
    let id = match &req {
        Request::Predict { id, .. } | Request::Reimagine { id, .. } | Request::Export { id, .. } | Request::Cancel { id } => Some(*id),
        Request::Load { .. } => None,
    };
    let _ = s.handle(req);
    for _ in 0..3 {
        if !s.busy() {
            break;
        }
        let _ = s.next();
    }
    if let Some(id) = id {
        let _ = s.handle(Request::Cancel { id });
    }
}
