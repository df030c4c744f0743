//! What halos across files cost and buy in folder mode: a synthetic street scan cleaned as
//! one file, and split into tiles along the street and cleaned as a folder with and without
//! its neighbours' border points. Reports wall time and, for points within 1 m of a cut, the
//! mean distance to the one-file result (laplacian) or the flags that differ from it
//! (the default classifier).
//!
//! ```sh
//! cargo run --release --example las_folder_halos -- [POINTS] [TILES]
//! ```

use gpcd::las::batch::{Batch, OutputFormat};
use gpcd::las::format::{LasLayout, classification, xyz_raw};
use gpcd::las::synth::{SynthSpec, split_along_x, write_street_scan, x_quantile_cuts};
use gpcd::las::{CleanOptions, Ignore, clean_file};
use gpcd::model::registry::{MethodSpec, build};
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Raw X/Y/Z and classification of every record of an uncompressed LAS file.
fn records(path: &Path) -> anyhow::Result<Vec<([i32; 3], u8)>> {
    let l = LasLayout::open(path)?;
    let mut f = std::fs::File::open(path)?;
    let mut bytes = Vec::new();
    f.read_to_end(&mut bytes)?;
    let rl = l.record_len as usize;
    let start = l.offset_to_points as usize;
    Ok(bytes[start..start + rl * l.n_points as usize]
        .chunks_exact(rl)
        .map(|r| (xyz_raw(r), classification(l.format, r)))
        .collect())
}

/// Input X/Y/Z → output record over (input, output) pairs.
fn results(pairs: &[(PathBuf, PathBuf)]) -> anyhow::Result<HashMap<[i32; 3], ([i32; 3], u8)>> {
    let mut m = HashMap::new();
    for (i, o) in pairs {
        m.extend(records(i)?.into_iter().map(|r| r.0).zip(records(o)?));
    }
    Ok(m)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let points: u64 = args.first().map_or(Ok(2_000_000), |a| a.parse())?;
    let tiles: usize = args.get(1).map_or(Ok(4), |a| a.parse())?;
    let dir = std::env::temp_dir().join(format!("gpcd-folder-halos-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let whole = dir.join("whole.las");
    write_street_scan(
        &whole,
        &SynthSpec {
            points,
            format: 1,
            minor: 2,
            seed: 11,
            rays_per_profile: 500,
            profile_step: 0.1,
            ..SynthSpec::default()
        },
    )?;
    let cuts = x_quantile_cuts(&whole, tiles)?;
    split_along_x(&whole, &cuts, &dir.join("tiles"))?;
    let origin = LasLayout::open(&whole)?.offset[0];
    let near_cut = |p: &[i32; 3]| {
        let x = p[0] as f64 * 0.001 + origin;
        cuts.iter().any(|c| (x - c).abs() < 1.0)
    };
    let opts = CleanOptions {
        memory_budget: 1 << 30,
        ..CleanOptions::default()
    };
    println!("{points} points in {tiles} tiles cut across the street");
    println!("| method | run | wall (s) | at the seams vs one file |");
    println!("|---|---|---|---|");
    for text in ["outlier-stat:k=8,alpha=4", "laplacian"] {
        let spec = MethodSpec::parse(text)?;
        let name = spec.name.as_str();
        let method = build(&spec)?;
        let opts = CleanOptions {
            classify_noise: name == "outlier-stat",
            max_move_sigmas: (name != "outlier-stat").then_some(gpcd::las::MAX_MOVE_SIGMAS),
            ..opts.clone()
        };
        let t = Instant::now();
        let out = dir.join(format!("{name}-whole.las"));
        clean_file(&whole, &out, method.as_ref(), None, &opts)?;
        let one_file = t.elapsed().as_secs_f64();
        let reference = results(&[(whole.clone(), out)])?;
        println!("| {name} | one file | {one_file:.2} | — |");
        for halos in [false, true] {
            let out = dir.join(format!("{name}-{halos}"));
            let t = Instant::now();
            let batch = Batch::plan(&dir.join("tiles"), &out, OutputFormat::Same)?;
            let h = halos
                .then(|| batch.folder_halos(None, method.tile_spec(), &Ignore::noise(), &dir))
                .transpose()?;
            for r in batch.run(1, method.as_ref(), None, &opts, h.as_ref()) {
                r.map_err(anyhow::Error::msg)?;
            }
            let wall = t.elapsed().as_secs_f64();
            let got = results(&batch.pairs)?;
            let seam: Vec<_> = reference.iter().filter(|(p, _)| near_cut(p)).collect();
            let diff = if name == "outlier-stat" {
                let differ = seam.iter().filter(|(p, r)| got[*p].1 != r.1).count();
                format!("{differ} of {} flags differ", seam.len())
            } else {
                let mean = seam
                    .iter()
                    .map(|(p, r)| {
                        let o = got[*p].0;
                        (0..3)
                            .map(|a| ((o[a] - r.0[a]) as f64).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .sum::<f64>()
                    / seam.len().max(1) as f64;
                format!("mean distance {mean:.2} mm ({} points)", seam.len())
            };
            let run = if halos {
                "tiles, halos"
            } else {
                "tiles, no halos"
            };
            println!("| {name} | {run} | {wall:.2} | {diff} |");
        }
    }
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}
