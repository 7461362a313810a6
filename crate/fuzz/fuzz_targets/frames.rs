//! See `egopm_fuzz::frames`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| egopm_fuzz::frames(data));
