#![no_main]
use libfuzzer_sys::fuzz_target;

// gpcd's native wire frame: the header peek must agree with a successful decode.
fuzz_target!(|data: &[u8]| {
    let peek = gpcd::io::frame::native::declared_points(data);
    if let Ok(f) = gpcd::io::frame::native::decode(data) {
        assert_eq!(peek.ok(), Some(f.height as u64 * f.width as u64));
        let _ = f.xyz();
    }
});
