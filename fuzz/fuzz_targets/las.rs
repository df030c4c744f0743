#![no_main]
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

// LAS/LAZ: header, VLRs, chunk table and every record, through a whole `clean_file` with a
// 24 MiB budget (the decoders take paths, so each input goes through a file).
fuzz_target!(|data: &[u8]| {
    static DIR: OnceLock<std::path::PathBuf> = OnceLock::new();
    let dir = DIR.get_or_init(|| {
        let d = std::env::temp_dir().join(format!(
            "gpcd-fuzz-las-{}",
            gpcd::util::unique::random_suffix()
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    });
    // LAS or LAZ is read from the header's point format, not the name.
    let input = dir.join("in.las");
    let output = dir.join("out.las");
    std::fs::write(&input, data).unwrap();
    let method = gpcd::model::registry::build(&gpcd::denoise::MethodSpec::named("laplacian"))
        .unwrap();
    let opts = gpcd::las::CleanOptions {
        memory_budget: 24 << 20,
        temp_dir: Some(dir.clone()),
        ..Default::default()
    };
    let r = gpcd::las::clean_file(&input, &output, method.as_ref(), None, &opts);
    assert_eq!(output.exists(), r.is_ok());
    let _ = std::fs::remove_file(&output);
});
