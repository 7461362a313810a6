//! See `egopm_fuzz::weights`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| egopm_fuzz::weights(data));
