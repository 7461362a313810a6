//! Stage I text tokenizer (paper, Method, "Stage I: Explicit Action
//! Modeling"): byte-level BPE over the dataset's instructions and
//! narrations, with the special tokens Ego-PM's sequences need — `<ACT>`
//! where an action embedding stands, `[MASK]` for CoSMo's empty t = 0 state,
//! and the image / state / prompt / narration boundaries.
//!
//! Trained by `python -m train.model.tokenizer` (its Python mirror) and loaded here
//! from the same `assets/tokenizer.json`, as bytes so the browser can hand it
//! over. User text is encoded with special-token strings taken literally: a
//! prompt that says "<ACT>" gets the bytes of "<ACT>", never the action slot.

use crate::error::{Error, Result};

/// The special tokens, in id order (ids `0..SPECIAL_TOKENS.len()`), as
/// `train/model/tokenizer.py` defines them.
pub const SPECIAL_TOKENS: [&str; 11] =
    ["[PAD]", "[BOS]", "[EOS]", "[MASK]", "<ACT>", "<IMG>", "</IMG>", "<STATE>", "</STATE>", "<PROMPT>", "<NARR>"];

/// Ids of the special tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpecialIds {
    pub pad: u32,
    pub bos: u32,
    pub eos: u32,
    pub mask: u32,
    pub act: u32,
    pub img_start: u32,
    pub img_end: u32,
    pub state_start: u32,
    pub state_end: u32,
    pub prompt: u32,
    pub narr: u32,
}

/// A prompt's ids, and whether it was cut to fit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Encoded {
    pub ids: Vec<u32>,
    /// True when the text had more tokens than allowed and was truncated.
    pub truncated: bool,
}

/// The tokenizer with its special ids checked.
#[derive(Clone)]
pub struct TextTokenizer {
    inner: tokenizers::Tokenizer,
    special: SpecialIds,
}

impl std::fmt::Debug for TextTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TextTokenizer").field("vocab_size", &self.vocab_size()).finish()
    }
}

/// The file parsed once, with what `tokenizers` 0.23 panics on rather than
/// refusing (both found by fuzzing) refused first: a JSON syntax error
/// inside the file's "decoder" (a syntax error anywhere stops here), and a
/// BPE merge whose joined token is longer than every vocabulary entry (it
/// copies the pair into a buffer of that length).
fn checked_json(text: &str) -> Result<serde_json::Value> {
    let v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| Error::format("tokenizer.json", format!("not valid JSON ({e}); is this a tokenizer.json?")))?;
    let model = &v["model"];
    let (Some(vocab), Some(merges)) = (model["vocab"].as_object(), model["merges"].as_array()) else { return Ok(v) };
    let prefix = model["continuing_subword_prefix"].as_str().unwrap_or("").len();
    let longest = vocab.keys().map(|k| k.len()).max().unwrap_or(0);
    for (i, m) in merges.iter().enumerate() {
        let pair = match m {
            serde_json::Value::String(s) => s.split_once(' '),
            serde_json::Value::Array(p) if p.len() == 2 => p[0].as_str().zip(p[1].as_str()),
            _ => None,
        };
        let Some((a, b)) = pair else { continue }; // tokenizers refuses these itself
        if a.len() + b.len().saturating_sub(prefix) > longest {
            return Err(Error::format(
                "tokenizer.json",
                format!("BPE merge {i} ({a:?} + {b:?}) makes a token longer than any in the vocabulary"),
            ));
        }
    }
    Ok(v)
}

impl TextTokenizer {
    /// Loads a `tokenizer.json` from its bytes and checks its special tokens.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let text = std::str::from_utf8(bytes)
            .map_err(|_| Error::format("tokenizer.json", "not UTF-8 text; is this a tokenizer.json?"))?;
        let mut inner: tokenizers::Tokenizer = serde_json::from_value(checked_json(text)?)
            .map_err(|e| Error::format("tokenizer.json", format!("not a tokenizers JSON file: {e}")))?;
        inner.set_encode_special_tokens(true);
        let id = |i: usize| -> Result<u32> {
            let name = SPECIAL_TOKENS[i];
            match inner.token_to_id(name) {
                Some(id) if id as usize == i => Ok(id),
                found => Err(Error::format(
                    "tokenizer.json",
                    format!(
                        "special token {name} has id {found:?}, expected {i}; retrain it with `python -m train.model.tokenizer`"
                    ),
                )),
            }
        };
        let special = SpecialIds {
            pad: id(0)?,
            bos: id(1)?,
            eos: id(2)?,
            mask: id(3)?,
            act: id(4)?,
            img_start: id(5)?,
            img_end: id(6)?,
            state_start: id(7)?,
            state_end: id(8)?,
            prompt: id(9)?,
            narr: id(10)?,
        };
        Ok(TextTokenizer { inner, special })
    }

    /// Loads `tokenizer.json` from a file.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn from_file(path: impl AsRef<std::path::Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = crate::io::read_capped(path, crate::io::MAX_SMALL_BYTES, "tokenizer")?;
        Self::from_bytes(&bytes).map_err(|e| match e {
            Error::Format { msg, .. } => Error::format(path.display().to_string(), msg),
            e => e,
        })
    }

    /// Number of ids (special tokens included).
    /// The id of a token of the vocabulary, if it has one.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// The special ids.
    pub fn special(&self) -> SpecialIds {
        self.special
    }

    /// Ids of `text`, no special tokens added.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| Error::Invalid(format!("cannot tokenize {text:?}: {e}")))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Ids of a user prompt: refused when empty (or only whitespace), cut to
    /// `max_tokens` and flagged when longer.
    pub fn encode_prompt(&self, text: &str, max_tokens: usize) -> Result<Encoded> {
        if text.trim().is_empty() {
            return Err(Error::Invalid("the prompt is empty; say what the hand should do, e.g. \"open the drawer\"".into()));
        }
        let mut ids = self.encode(text)?;
        let truncated = ids.len() > max_tokens;
        ids.truncate(max_tokens);
        Ok(Encoded { ids, truncated })
    }

    /// Text of `ids`, special tokens dropped and the byte-level prefix space trimmed.
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        if let Some(bad) = ids.iter().find(|&&i| i as usize >= self.vocab_size()) {
            return Err(Error::Invalid(format!("token id {bad} is outside the vocabulary ({} ids)", self.vocab_size())));
        }
        let text = self.inner.decode(ids, true).map_err(|e| Error::Invalid(format!("cannot decode: {e}")))?;
        Ok(text.trim().to_string())
    }
}
