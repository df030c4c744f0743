#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

// NumPy .npy arrays.
fuzz_target!(|data: &[u8]| {
    let _ = gpcd::io::npy::parse(data, Path::new("fuzz.npy"));
});
