//! See `egopm_fuzz::manifest`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| egopm_fuzz::manifest(data));
