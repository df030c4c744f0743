#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

// Plain-text XYZ clouds.
fuzz_target!(|data: &[u8]| {
    let _ = gpcd::io::xyz::parse(data, Path::new("fuzz.xyz"));
});
