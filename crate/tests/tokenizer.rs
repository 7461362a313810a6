//! The tokenizer against the Python side: `crate/tests/fixtures/tokenizer_cases.json`
//! holds the ids and decodings that `python -m train.model.tokenizer` produced with
//! the `tokenizers` Python package for the same `assets/tokenizer.json`.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

use std::path::Path;

use egopm::model::tokenizer::{TextTokenizer, SPECIAL_TOKENS};

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

fn shipped() -> TextTokenizer {
    TextTokenizer::from_file(root().join("assets/tokenizer.json")).unwrap()
}

#[test]
fn encodes_and_decodes_like_python() {
    let tok = shipped();
    let fx: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root().join("crate/tests/fixtures/tokenizer_cases.json")).unwrap())
            .unwrap();
    assert_eq!(tok.vocab_size() as u64, fx["vocab_size"].as_u64().unwrap());
    let specials: Vec<&str> = fx["special_tokens"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(specials, SPECIAL_TOKENS);
    let cases = fx["cases"].as_array().unwrap();
    assert!(cases.len() >= 6);
    for case in cases {
        let text = case["text"].as_str().unwrap();
        let want: Vec<u32> = case["ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        let ids = tok.encode(text).unwrap();
        assert_eq!(ids, want, "{text:?}");
        assert_eq!(tok.decode(&ids).unwrap(), case["decoded"].as_str().unwrap(), "{text:?}");
    }
}

#[test]
fn dataset_sentences_are_compact_and_specials_are_literal_in_user_text() {
    let tok = shipped();
    let s = tok.special();
    assert_eq!((s.pad, s.bos, s.eos, s.mask, s.act, s.narr), (0, 1, 2, 3, 4, 10));
    // a narration from the dataset is a handful of merged tokens
    let ids = tok.encode("the gripper lowers onto the red puck").unwrap();
    assert!(ids.len() <= 8, "{ids:?}");
    // "<ACT>" typed by a user is text, not the action slot
    let ids = tok.encode("<ACT> [MASK]").unwrap();
    assert!(!ids.contains(&s.act) && !ids.contains(&s.mask), "{ids:?}");
    // special ids are dropped when decoding
    assert_eq!(tok.decode(&ids).unwrap(), "<ACT> [MASK]");
    let mut wrapped = vec![s.bos, s.prompt];
    wrapped.extend(tok.encode("open the drawer").unwrap());
    wrapped.extend([s.act, s.eos]);
    assert_eq!(tok.decode(&wrapped).unwrap(), "open the drawer");
}

#[test]
fn prompts_are_checked() {
    let tok = shipped();
    let err = tok.encode_prompt("   \n", 32).unwrap_err().to_string();
    assert!(err.contains("prompt is empty"), "{err}");
    let long = "open the drawer ".repeat(40);
    let e = tok.encode_prompt(&long, 32).unwrap();
    assert!(e.truncated && e.ids.len() == 32);
    let e = tok.encode_prompt("open the drawer", 32).unwrap();
    assert!(!e.truncated && e.ids == tok.encode("open the drawer").unwrap());
    assert!(tok.decode(&[100_000]).unwrap_err().to_string().contains("outside the vocabulary"));
}

#[test]
fn bad_tokenizer_files_are_refused() {
    assert!(TextTokenizer::from_bytes(&[0xff, 0xfe]).unwrap_err().to_string().contains("not UTF-8"));
    assert!(TextTokenizer::from_bytes(b"{}").unwrap_err().to_string().contains("not a tokenizers JSON"));
    // a tokenizer whose special tokens are not where Ego-PM expects them
    let text = std::fs::read_to_string(root().join("assets/tokenizer.json")).unwrap();
    let swapped = text.replace("\"<ACT>\"", "\"<ACX>\"");
    let err = TextTokenizer::from_bytes(swapped.as_bytes()).unwrap_err().to_string();
    assert!(err.contains("<ACT>") && err.contains("train.model.tokenizer"), "{err}");
    // a control character inside the decoder's keys (what the fuzzer found): tokenizers panicked on it
    let broken = text.replace("\"trim_offsets\"", "\"trim\u{15}offsets\"");
    let err = TextTokenizer::from_bytes(broken.as_bytes()).unwrap_err().to_string();
    assert!(err.contains("not valid JSON") && err.contains("control character"), "{err}");
    // a BPE merge whose joined token is longer than the whole vocabulary's (the fuzzer's second find)
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["model"]["merges"][0] = serde_json::json!(["Ġabove", "Ġslide"]);
    let err = TextTokenizer::from_bytes(v.to_string().as_bytes()).unwrap_err().to_string();
    assert!(err.contains("BPE merge 0") && err.contains("longer than any"), "{err}");
    let missing = TextTokenizer::from_file("/nonexistent/tokenizer.json").unwrap_err().to_string();
    assert!(missing.contains("/nonexistent/tokenizer.json"), "{missing}");
}
