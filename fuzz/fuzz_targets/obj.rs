#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

// Wavefront OBJ meshes.
fuzz_target!(|data: &[u8]| {
    let _ = gpcd::io::obj::parse(data, Path::new("fuzz.obj"));
});
