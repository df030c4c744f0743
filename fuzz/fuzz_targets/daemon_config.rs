#![no_main]
use libfuzzer_sys::fuzz_target;

// daemon.toml: parse and validate.
fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data)
        && let Ok(c) = gpcd::daemon::DaemonConfig::from_toml(text, &[])
    {
        let _ = c.validate();
    }
});
