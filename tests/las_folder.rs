//! A survey split into tiles (folder mode): halos across files hide the seams, and
//! `--shard I/N` processes together produce exactly the files of one run.

mod las_support;

use gpcd::denoise::Denoiser;
use gpcd::denoise::laplacian::Laplacian;
use gpcd::las::batch::{Batch, OutputFormat};
use gpcd::las::synth::{SynthSpec, split_along_x, write_street_scan, x_quantile_cuts};
use gpcd::las::{CleanOptions, Ignore, clean_file};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Raw X/Y/Z of every point, in file order.
fn raw_xyz(path: &Path) -> Vec<[i32; 3]> {
    let mut r = las::Reader::from_path(path).unwrap();
    let pd = r.read_all().unwrap();
    pd.x_raw()
        .zip(pd.y_raw())
        .zip(pd.z_raw())
        .map(|((x, y), z)| [x, y, z])
        .collect()
}

/// A street 60 m long (400 profiles of 150 returns, 0.15 m apart).
fn street(points: u64, format: u8, seed: u64) -> SynthSpec {
    SynthSpec {
        points,
        format,
        minor: 2,
        seed,
        rays_per_profile: 150,
        profile_step: 0.15,
        ..SynthSpec::default()
    }
}

/// Input X/Y/Z → output X/Y/Z over (input, output) file pairs (points keep their order).
fn moves(pairs: &[(PathBuf, PathBuf)]) -> HashMap<[i32; 3], [i32; 3]> {
    let mut m = HashMap::new();
    for (i, o) in pairs {
        let (a, b) = (raw_xyz(i), raw_xyz(o));
        assert_eq!(a.len(), b.len());
        m.extend(a.into_iter().zip(b));
    }
    m
}

#[test]
fn halos_across_files_make_a_tiled_survey_match_the_whole_file_at_the_seams() {
    let dir = las_support::scratch("las-seams");
    let whole = dir.join("whole.las");
    write_street_scan(&whole, &street(60_000, 1, 3)).unwrap();
    let cuts = x_quantile_cuts(&whole, 4).unwrap();
    let tiles_dir = dir.join("tiles");
    split_along_x(&whole, &cuts, &tiles_dir).unwrap();

    let method = Laplacian::default();
    let opts = CleanOptions {
        memory_budget: 256 << 20,
        ..CleanOptions::default()
    };
    clean_file(&whole, &dir.join("whole-out.las"), &method, None, &opts).unwrap();
    let reference = moves(&[(whole.clone(), dir.join("whole-out.las"))]);

    let folder = |out: &str, halos: bool| {
        let batch = Batch::plan(&tiles_dir, &dir.join(out), OutputFormat::Same).unwrap();
        let h = halos.then(|| {
            batch
                .folder_halos(None, method.tile_spec(), &Ignore::noise(), &dir)
                .unwrap()
        });
        let results = batch.run(1, &method, None, &opts, h.as_ref());
        for r in &results {
            let s = r.as_ref().unwrap();
            assert_eq!(s.points_in, s.points_out);
            assert_eq!(s.context_points > 0, halos, "{}", s.input.display());
        }
        moves(&batch.pairs)
    };
    let with = folder("with-halos", true);
    let without = folder("without-halos", false);
    assert_eq!(
        with.len(),
        reference.len(),
        "points must be unique by X/Y/Z"
    );

    // Mean distance (mm, scale 1 mm) from the whole-file result, for points within 1 m of a
    // cut and for points over 4 m away.
    let gap = |m: &HashMap<[i32; 3], [i32; 3]>, near: bool| {
        let (mut sum, mut n) = (0.0, 0usize);
        for (p, q) in &reference {
            let x = p[0] as f64 * 0.001 + gpcd::las::synth::ORIGIN[0];
            let d = cuts
                .iter()
                .map(|c| (x - c).abs())
                .fold(f64::INFINITY, f64::min);
            if (near && d < 1.0) || (!near && d > 4.0) {
                let o = m[p];
                sum += (0..3)
                    .map(|a| ((o[a] - q[a]) as f64).powi(2))
                    .sum::<f64>()
                    .sqrt();
                n += 1;
            }
        }
        assert!(n > 500, "{n} points");
        sum / n as f64
    };
    let (seam_with, seam_without) = (gap(&with, true), gap(&without, true));
    let (inner_with, inner_without) = (gap(&with, false), gap(&without, false));
    eprintln!(
        "mean distance to the whole-file result (mm): at the seams {seam_with:.3} with halos, \
         {seam_without:.3} without; inside the tiles {inner_with:.3} / {inner_without:.3}"
    );
    assert!(
        seam_without > 1.0,
        "without halos the seams should differ: {seam_without:.3} mm"
    );
    assert!(
        seam_with < 0.2 * seam_without && seam_with < 1.0,
        "with halos {seam_with:.3} mm, without {seam_without:.3} mm"
    );
    // Away from the seams only the engine's patch layout differs (sub-millimetre).
    assert!(inner_with < 1.0 && inner_without < 1.0);
}

#[test]
fn shards_together_write_exactly_the_files_of_one_run_and_resume() {
    let dir = las_support::scratch("las-shards");
    let whole = dir.join("whole.las");
    write_street_scan(&whole, &street(30_000, 3, 4)).unwrap();
    let tiles = split_along_x(
        &whole,
        &x_quantile_cuts(&whole, 4).unwrap(),
        &dir.join("tiles"),
    )
    .unwrap();
    let clean = |out: &Path, extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_gpcd"))
            .arg("clean")
            .arg(dir.join("tiles"))
            .arg("-o")
            .arg(out)
            .args(["--method", "laplacian", "--max-memory", "256MiB"])
            .args(extra)
            .output()
            .unwrap();
        let text =
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{extra:?}: {text}");
        text
    };
    let one = dir.join("one");
    clean(&one, &[]);
    let sharded = dir.join("sharded");
    let a = clean(&sharded, &["--shard", "0/2"]);
    let b = clean(&sharded, &["--shard", "1/2"]);
    assert!(a.contains("halos across files") && b.contains("halos across files"));
    for t in &tiles {
        let name = t.file_name().unwrap();
        let (x, y) = (
            std::fs::read(one.join(name)).unwrap(),
            std::fs::read(sharded.join(name)).unwrap(),
        );
        assert!(
            x == y,
            "{}: the shards' output differs",
            name.to_string_lossy()
        );
        assert_ne!(x, std::fs::read(t).unwrap(), "laplacian moves points");
    }
    // A re-run of a finished shard does nothing; a lost output is redone.
    let again = clean(&sharded, &["--shard", "0/2", "--skip-existing"]);
    assert!(again.contains("nothing to clean"), "{again}");
    let lost = sharded.join(tiles[2].file_name().unwrap());
    std::fs::remove_file(&lost).unwrap();
    let mut redone = String::new();
    for s in ["0/2", "1/2"] {
        redone += &clean(&sharded, &["--shard", s, "--skip-existing"]);
    }
    assert!(redone.contains("tile_2.las"), "{redone}");
    assert_eq!(
        std::fs::read(&lost).unwrap(),
        std::fs::read(one.join(tiles[2].file_name().unwrap())).unwrap()
    );
    // --shard needs a folder and a valid I/N.
    for bad in [&["--shard", "2/2"][..], &["--shard", "x"]] {
        let o = Command::new(env!("CARGO_BIN_EXE_gpcd"))
            .arg("clean")
            .arg(dir.join("tiles"))
            .arg("-o")
            .arg(dir.join("bad"))
            .args(bad)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{bad:?}");
    }
}
