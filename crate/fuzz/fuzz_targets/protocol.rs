//! See `egopm_fuzz::protocol`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    egopm_fuzz::protocol(data, std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../assets")))
});
