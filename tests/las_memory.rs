//! A file larger than `--max-memory` is cleaned with the process's peak resident memory
//! (VmHWM, read by the binary from /proc/self/status and reported in its JSON summary) held
//! under the limit.

mod las_support;

use gpcd::las::synth::{SynthSpec, write_street_scan};
use std::process::Command;

const LIMIT_MIB: u64 = 40;

fn run(
    input: &std::path::Path,
    output: &std::path::Path,
    json: &std::path::Path,
) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .arg("clean")
        .arg(input)
        .arg("-o")
        .arg(output)
        .args([
            "--max-memory",
            &format!("{LIMIT_MIB}MiB"),
            "--method",
            "laplacian",
        ])
        .args(["--param", "iterations=1", "--param", "k=4"])
        .arg("--json")
        .arg(json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap();
    v[0].clone()
}

#[test]
fn larger_than_memory_file_is_cleaned_within_the_limit() {
    if gpcd::las::memory::peak_rss().is_none() {
        eprintln!("SKIP larger_than_memory_file_is_cleaned_within_the_limit: no /proc/self/status");
        return;
    }
    let dir = las_support::scratch("las-mem");
    let limit = LIMIT_MIB << 20;
    for (ext, points) in [("las", 1_600_000u64), ("laz", 1_600_000)] {
        let input = dir.join(format!("big.{ext}"));
        write_street_scan(
            &input,
            &SynthSpec {
                points,
                format: 1,
                minor: 2,
                compress: ext == "laz",
                profile_step: 0.02,
                ..SynthSpec::default()
            },
        )
        .unwrap();
        let raw_bytes = points * 28;
        if ext == "las" {
            assert!(
                std::fs::metadata(&input).unwrap().len() > limit,
                "the input must exceed the limit"
            );
        }
        assert!(raw_bytes > limit);
        let output = dir.join(format!("out.{ext}"));
        let s = run(&input, &output, &dir.join(format!("{ext}.json")));
        let peak = s["peak_rss"].as_u64().unwrap();
        eprintln!(
            "{ext}: {points} points ({:.1} MiB of records), peak RSS {:.1} MiB, limit {LIMIT_MIB} MiB, {} tiles",
            raw_bytes as f64 / 1048576.0,
            peak as f64 / 1048576.0,
            s["tiles"]
        );
        assert!(peak < limit, "peak RSS {peak} over the limit {limit}");
        assert!(s["tiles"].as_u64().unwrap() >= 4);
        assert_eq!(s["points_out"].as_u64(), Some(points));
        let d = las_support::check_roundtrip(&input, &output, false);
        assert!(d.moved as u64 > points / 2);
        std::fs::remove_file(&input).unwrap();
        std::fs::remove_file(&output).unwrap();
    }
}
