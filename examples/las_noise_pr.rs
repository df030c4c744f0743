//! Precision and recall of the LAS outlier classifiers on synthetic street scans with injected
//! outliers (user data 255 marks them): the measurement behind `gpcd clean --method auto`'s
//! default flagger parameters. Seeds ≥ 2000 (the tuning split; tests and reports use others).
//!
//! ```sh
//! cargo run --release --example las_noise_pr -- [POINTS] [SEED...]
//! ```

use gpcd::las::format::{LasLayout, classification};
use gpcd::las::synth::{SynthSpec, write_street_scan};
use gpcd::las::{CleanOptions, Ignore, clean_file};
use gpcd::model::registry::{MethodSpec, build};
use std::io::Read;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let points: u64 = args.first().map_or(Ok(200_000), |a| a.parse())?;
    let seeds: Vec<u64> = if args.len() > 1 {
        args[1..]
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?
    } else {
        vec![2001, 2002]
    };
    let dir = std::env::temp_dir().join(format!("gpcd-noise-pr-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let configs: &[(&str, &[(&str, &str)])] = &[
        ("outlier-stat", &[("k", "16"), ("alpha", "1")]),
        ("outlier-stat", &[("k", "8"), ("alpha", "2")]),
        ("outlier-stat", &[("k", "8"), ("alpha", "3")]),
        ("outlier-stat", &[("k", "16"), ("alpha", "3")]),
        ("outlier-stat", &[("k", "8"), ("alpha", "4")]),
        ("outlier-radius", &[]),
    ];
    println!("| flagger | seed | outliers | flagged | precision | recall |");
    println!("|---|---|---|---|---|---|");
    for &seed in &seeds {
        let input = dir.join(format!("street-{seed}.las"));
        write_street_scan(
            &input,
            &SynthSpec {
                points,
                seed,
                outlier_fraction: 0.005,
                ..SynthSpec::default()
            },
        )?;
        for (name, params) in configs {
            let spec = MethodSpec {
                name: name.to_string(),
                weights: None,
                params: params
                    .iter()
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect(),
            };
            let method = build(&spec)?;
            let output = dir.join("out.las");
            // Every point takes part (the synthetic scans set the withheld flag at random).
            let opts = CleanOptions {
                classify_noise: true,
                ignore: Ignore::NONE,
                ..CleanOptions::default()
            };
            clean_file(&input, &output, method.as_ref(), None, &opts)?;
            let (truth, flagged, hit) = score(&input, &output)?;
            let label = format!(
                "{name} {}",
                params
                    .iter()
                    .map(|(k, v)| format!("{k}={v}"))
                    .collect::<Vec<_>>()
                    .join(",")
            );
            println!(
                "| {label} | {seed} | {truth} | {flagged} | {:.3} | {:.3} |",
                hit as f64 / flagged.max(1) as f64,
                hit as f64 / truth.max(1) as f64
            );
        }
    }
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

/// (injected outliers, points now class 7, injected outliers now class 7).
fn score(input: &std::path::Path, output: &std::path::Path) -> anyhow::Result<(u64, u64, u64)> {
    let records = |p: &std::path::Path| -> anyhow::Result<(LasLayout, Vec<u8>)> {
        let l = LasLayout::open(p)?;
        let mut f = std::fs::File::open(p)?;
        let mut b = Vec::new();
        f.read_to_end(&mut b)?;
        let start = l.offset_to_points as usize;
        let end = start + l.n_points as usize * l.record_len as usize;
        Ok((l, b[start..end].to_vec()))
    };
    let (li, a) = records(input)?;
    let (_, b) = records(output)?;
    let rl = li.record_len as usize;
    let (mut truth, mut flagged, mut hit) = (0, 0, 0);
    for (ra, rb) in a.chunks_exact(rl).zip(b.chunks_exact(rl)) {
        let injected = ra[17] == 255;
        let marked = classification(li.format, rb) == 7;
        truth += u64::from(injected);
        flagged += u64::from(marked);
        hit += u64::from(injected && marked);
    }
    Ok((truth, flagged, hit))
}
