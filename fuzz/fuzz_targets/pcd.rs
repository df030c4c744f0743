#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

// PCD: ascii, binary and binary_compressed (LZF).
fuzz_target!(|data: &[u8]| {
    let _ = gpcd::io::pcd::parse(data, Path::new("fuzz.pcd"));
});
