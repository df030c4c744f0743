#![no_main]
use libfuzzer_sys::fuzz_target;

// sensor_msgs/PointCloud2 in CDR, and rmw_zenoh's attachment.
fuzz_target!(|data: &[u8]| {
    let peek = gpcd::io::frame::ros2::declared_points(data);
    if let Ok(f) = gpcd::io::frame::ros2::decode(data) {
        assert_eq!(peek.ok(), Some(f.height as u64 * f.width as u64));
        let _ = f.xyz();
    }
    let _ = gpcd::io::frame::ros2::Attachment::decode(data);
});
