#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

// OFF meshes.
fuzz_target!(|data: &[u8]| {
    let _ = gpcd::io::off::parse(data, Path::new("fuzz.off"));
});
