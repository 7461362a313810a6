//! See `egopm_fuzz::tokenizer`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| egopm_fuzz::tokenizer(data));
