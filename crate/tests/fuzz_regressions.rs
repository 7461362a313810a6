//! The fuzz targets (`crate/fuzz`, run by `bash scripts/fuzz.sh` on the
//! nightly toolchain) replayed on stable: every committed seed
//! (`crate/fuzz/seeds/TARGET`; for weights, the tiny model fixtures) and every input that once crashed a target
//! (`crate/fuzz/regressions/TARGET`, kept when it was fixed) must pass
//! through its parser without a panic.

#[path = "../fuzz/src/lib.rs"]
mod targets;

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The weights target's seeds are model fixtures the other tests use.
const WEIGHT_FIXTURES: [&str; 3] = ["stage1_tiny_cosmo", "stage2_tiny_composite", "blind_tiny"];

fn inputs(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    if target == "weights" {
        for f in WEIGHT_FIXTURES {
            let p = root().join(format!("crate/tests/fixtures/{f}.safetensors"));
            out.push((p.clone(), std::fs::read(&p).unwrap()));
        }
    }
    for dir in ["seeds", "regressions"] {
        let d = root().join("crate/fuzz").join(dir).join(target);
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.flatten() {
            let p = e.path();
            out.push((p.clone(), std::fs::read(&p).unwrap()));
        }
    }
    assert!(!out.is_empty(), "no seeds for {target}");
    out
}

fn replay(target: &str, f: impl Fn(&[u8])) {
    for (p, data) in inputs(target) {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&data)));
        assert!(r.is_ok(), "{}: {target} panicked on it", p.display());
        // and a few cut and flipped variants of each (what a fuzzer tries first)
        for cut in [data.len() / 2, data.len().saturating_sub(1)] {
            f(&data[..cut]);
        }
        let mut flipped = data.clone();
        for i in (0..flipped.len()).step_by(97) {
            flipped[i] ^= 0x5a;
        }
        f(&flipped);
    }
}

#[test]
fn frames() {
    replay("frames", targets::frames);
}

#[test]
fn weights() {
    replay("weights", targets::weights);
}

#[test]
fn manifest() {
    replay("manifest", targets::manifest);
}

#[test]
fn tokenizer() {
    replay("tokenizer", targets::tokenizer);
}

#[test]
fn protocol() {
    let assets = root().join("assets");
    replay("protocol", |d| targets::protocol(d, &assets));
}
