//! Folder mode of `gpcd clean`: every .las/.laz inside, `--jobs` files in parallel, a failing
//! file reported without stopping the others.

mod las_support;

use gpcd::las::synth::{SynthSpec, write_street_scan};
use std::process::Command;

#[test]
fn folder_mode_cleans_every_file_in_parallel_and_reports_failures() {
    let dir = las_support::scratch("las-folder");
    let input = dir.join("in");
    let output = dir.join("out");
    std::fs::create_dir_all(&input).unwrap();
    let files = [
        ("a.las", 1u8, 2u8, false),
        ("b.laz", 6, 4, true),
        ("c.LAS", 3, 2, false),
    ];
    for (k, (name, fmt, minor, laz)) in files.iter().enumerate() {
        write_street_scan(
            &input.join(name),
            &SynthSpec {
                points: 8000 + 1000 * k as u64,
                format: *fmt,
                minor: *minor,
                compress: *laz,
                seed: k as u64,
                ..SynthSpec::default()
            },
        )
        .unwrap();
    }
    std::fs::write(input.join("notes.txt"), b"not a point cloud").unwrap();
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_gpcd"))
            .arg("clean")
            .arg(&input)
            .arg("-o")
            .arg(&output)
            .args([
                "--jobs",
                "2",
                "--max-memory",
                "200MiB",
                "--method",
                "laplacian",
            ])
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&[]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("3 of 3 files cleaned"), "{stdout}");
    for (name, ..) in files {
        las_support::check_roundtrip(&input.join(name), &output.join(name), false);
    }
    assert!(!output.join("notes.txt").exists());

    // --format laz converts every output; a broken file fails alone.
    std::fs::write(input.join("broken.las"), b"LASF but not really").unwrap();
    let out2 = dir.join("out2");
    let o = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .arg("clean")
        .arg(&input)
        .arg("-o")
        .arg(&out2)
        .args(["--jobs", "3", "--max-memory", "300MiB", "--format", "laz"])
        .args(["--method", "laplacian"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("broken.las") && stderr.contains("1 of 4 files failed"),
        "{stderr}"
    );
    for (name, ..) in files {
        let mut p = out2.join(name);
        p.set_extension("laz");
        las_support::check_roundtrip(&input.join(name), &p, false);
        assert!(gpcd::las::LasLayout::open(&p).unwrap().compressed);
    }
    assert!(!out2.join("broken.laz").exists());
}
