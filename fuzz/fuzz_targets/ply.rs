#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

// PLY clouds and meshes, every encoding.
fuzz_target!(|data: &[u8]| {
    let _ = gpcd::io::ply::parse_cloud(data, Path::new("fuzz.ply"));
    let _ = gpcd::io::ply::parse_mesh(data, Path::new("fuzz.ply"));
});
