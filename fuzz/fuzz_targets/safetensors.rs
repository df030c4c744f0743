#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

// Weights files (safetensors).
fuzz_target!(|data: &[u8]| {
    let _ = gpcd::model::weights::WeightFile::from_bytes(Path::new("fuzz.safetensors"), data);
});
