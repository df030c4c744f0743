//! `gpcd denoise` end to end: point-preserving output (same points, same order, attributes
//! kept), the paper protocol, the JSON summary line, and one-line errors for bad input.

use std::path::{Path, PathBuf};

mod cli_support;
use cli_support::{Out, Shared, run_gpcd, scratch_dir};

fn gpcd(args: &[&str], cwd: &Path) -> Out {
    run_gpcd(args, cwd, Shared::AsFound)
}

fn tmp(name: &str) -> PathBuf {
    scratch_dir("denoise", name)
}

/// A noisy sphere of `n` points as .xyz text with an extra intensity column.
fn write_sphere(path: &Path, n: usize) {
    let mut s = String::new();
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    for i in 0..n {
        let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
        let r = (1.0 - y * y).sqrt();
        let th = i as f64 * golden;
        let e = 1.0 + 0.02 * (12.9898 * i as f64).sin();
        s.push_str(&format!(
            "{} {} {}\n",
            3.0 * e * r * th.cos() + 10.0,
            3.0 * e * y,
            3.0 * e * r * th.sin()
        ));
    }
    std::fs::write(path, s).unwrap();
}

fn read_xyz(path: &Path) -> Vec<[f64; 3]> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|t| t.parse().unwrap()).collect();
            [v[0], v[1], v[2]]
        })
        .collect()
}

fn radial_spread(p: &[[f64; 3]]) -> f64 {
    let r: Vec<f64> = p
        .iter()
        .map(|q| ((q[0] - 10.0).powi(2) + q[1].powi(2) + q[2].powi(2)).sqrt())
        .collect();
    let m = r.iter().sum::<f64>() / r.len() as f64;
    (r.iter().map(|x| (x - m).powi(2)).sum::<f64>() / r.len() as f64).sqrt()
}

#[test]
fn classical_method_preserves_points_and_prints_json() {
    let d = tmp("classical");
    write_sphere(&d.join("in.xyz"), 3000);
    let o = gpcd(
        &[
            "denoise",
            "in.xyz",
            "-o",
            "out.xyz",
            "--method",
            "laplacian",
            "--json",
        ],
        &d,
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let v: serde_json::Value = serde_json::from_str(o.stdout.trim()).expect("one JSON line");
    assert_eq!(v["method"], "laplacian");
    assert_eq!(v["protocol"], "preserve");
    assert_eq!(v["points"], 3000);
    assert!(v["seconds"].as_f64().unwrap() > 0.0);
    let a = read_xyz(&d.join("in.xyz"));
    let b = read_xyz(&d.join("out.xyz"));
    assert_eq!(a.len(), b.len());
    // Same order: every output point is near its input point.
    for (p, q) in a.iter().zip(&b) {
        let dd = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
        assert!(dd < 0.3, "point moved {dd}");
    }
}

#[test]
fn learned_methods_both_protocols() {
    if gpcd::util::paths::shared_or_skip(
        "models/score-denoise.safetensors",
        "learned_methods_both_protocols",
    )
    .is_none()
    {
        return;
    }
    let d = tmp("learned");
    write_sphere(&d.join("in.xyz"), 2000);
    let before = radial_spread(&read_xyz(&d.join("in.xyz")));
    // The published backbones, with our UniNets trained on them (an explicit --weights choice:
    // the defaults are our own weights).
    let uninet = |b: &str| {
        format!(
            "{}/models/uninet-{b}.safetensors",
            env!("CARGO_MANIFEST_DIR")
        )
    };
    for (method, protocol, weights) in [
        ("score", "preserve", None),
        ("score", "paper", None),
        ("psr", "preserve", None),
        ("gpcd-psr", "preserve", Some(uninet("psr"))),
        ("gpcd-score", "paper", Some(uninet("score"))),
    ] {
        let mut args = vec![
            "denoise",
            "in.xyz",
            "-o",
            "out.xyz",
            "--method",
            method,
            "--protocol",
            protocol,
            "--steps",
            "10",
            "--json",
        ];
        if let Some(w) = &weights {
            args.extend(["--weights", w.as_str()]);
        }
        let o = gpcd(&args, &d);
        assert_eq!(o.code, 0, "{method} {protocol}: {}", o.stderr);
        let v: serde_json::Value = serde_json::from_str(o.stdout.trim()).unwrap();
        assert_eq!(v["protocol"], protocol);
        assert_eq!(v["steps"], 10);
        let out = read_xyz(&d.join("out.xyz"));
        assert_eq!(out.len(), 2000);
        let after = radial_spread(&out);
        assert!(
            after < 0.8 * before,
            "{method} {protocol}: spread {before} -> {after}"
        );
    }
}

/// A fresh clone (no ../shared, run from a folder without models/): the default is learned —
/// `gpcd-fit`, our own embedded weights — says why the published pairs were passed over, and
/// denoises (the sphere's radial spread falls); GPCD++ made only of our embedded weights runs
/// with no files too. With ../shared present the default is GPCD++(PSR) on the published
/// backbone.
#[test]
fn the_default_method_is_learned_and_runs_without_files() {
    let d = tmp("default");
    write_sphere(&d.join("in.xyz"), 1500);
    let json = |o: &Out| -> serde_json::Value {
        assert_eq!(o.code, 0, "{}", o.stderr);
        serde_json::from_str(o.stdout.trim()).unwrap()
    };
    let args = ["denoise", "in.xyz", "-o", "out.xyz", "--json"];
    let o = run_gpcd(&args, &d, Shared::Hidden);
    let summary = json(&o);
    assert_eq!(summary["method"], "gpcd-fit");
    assert!(
        o.stderr.contains("auto uses gpcd-fit")
            && o.stderr
                .contains("gpcd-psr, gpcd-score, psr, score unavailable"),
        "{}",
        o.stderr
    );
    let input = read_xyz(&d.join("in.xyz"));
    let fitted = read_xyz(&d.join("out.xyz"));
    assert_eq!(fitted.len(), 1500);
    let (before, after) = (radial_spread(&input), radial_spread(&fitted));
    assert!(after < 0.7 * before, "gpcd-fit: spread {before} -> {after}");
    // `gpcd methods` names the embedded weights the default uses.
    let m = run_gpcd(&["methods"], &d, Shared::Hidden);
    assert!(
        m.stdout.contains("embedded:gpcd-fit.safetensors") && m.stdout.contains("gpcd-fit"),
        "{}",
        m.stdout
    );

    // Our own GPCD++(PSR), embedded: it moves the points, each by less than a sixth of the
    // radius (3), in input order. (How well it denoises is in BENCHMARKS.md: on this sparse
    // sphere it does not reduce the radial spread; the published weights do.)
    let own = [
        "--method",
        "gpcd-psr",
        "--weights",
        "embedded:uninet-psr-scratch.safetensors",
    ];
    let o = run_gpcd(&[&args[..], &own[..]].concat(), &d, Shared::Hidden);
    assert_eq!(json(&o)["method"], "gpcd-psr");
    let out = read_xyz(&d.join("out.xyz"));
    assert_eq!(out.len(), input.len());
    let moved: Vec<f64> = input
        .iter()
        .zip(&out)
        .map(|(a, b)| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        })
        .collect();
    assert!(
        moved.iter().filter(|&&m| m > 0.0).count() > 1400,
        "points left in place"
    );
    let max = moved.iter().cloned().fold(0.0, f64::max);
    assert!(max < 0.5, "a point moved by {max}");

    // The published backbones alone say what to use instead when ../shared is absent.
    let o = run_gpcd(
        &["denoise", "in.xyz", "-o", "psr.xyz", "--method", "psr"],
        &d,
        Shared::Hidden,
    );
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("embedded:psr-scratch"), "{}", o.stderr);

    if gpcd::util::paths::shared_or_skip(
        "models/psr-denoise.safetensors",
        "the_default_method_runs_without_files (published part)",
    )
    .is_some()
    {
        let o = run_gpcd(&args, &d, Shared::AsFound);
        assert_eq!(json(&o)["method"], "gpcd-psr");
        let after = radial_spread(&read_xyz(&d.join("out.xyz")));
        let before = radial_spread(&input);
        assert!(after < 0.8 * before, "spread {before} -> {after}");
    }
}

#[test]
fn nan_entries_pass_through_untouched() {
    // Organised clouds mark missing returns with NaN: they keep their place, the rest is
    // denoised.
    let d = tmp("nan-entries");
    let mut text = String::new();
    for i in 0..200 {
        if i % 10 == 3 {
            text.push_str("nan nan nan\n");
        } else {
            let t = i as f64 * 0.1;
            text.push_str(&format!(
                "{} {} {}\n",
                t.cos(),
                t.sin(),
                0.01 * (i % 7) as f64
            ));
        }
    }
    std::fs::write(d.join("in.xyz"), text).unwrap();
    let o = gpcd(
        &[
            "denoise",
            "in.xyz",
            "-o",
            "out.xyz",
            "--method",
            "laplacian",
        ],
        &d,
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let out = std::fs::read_to_string(d.join("out.xyz")).unwrap();
    let rows: Vec<&str> = out.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(rows.len(), 200);
    for (i, r) in rows.iter().enumerate() {
        let is_nan = r
            .split_whitespace()
            .all(|v| v.parse::<f64>().is_ok_and(f64::is_nan));
        assert_eq!(is_nan, i % 10 == 3, "row {i}: {r}");
    }
}

#[test]
fn bad_inputs_are_one_line_errors() {
    let d = tmp("bad");
    std::fs::write(d.join("nan.xyz"), "nan 0 0\nnan 1 2\n1 inf 1\n").unwrap();
    std::fs::write(d.join("empty.xyz"), "").unwrap();
    write_sphere(&d.join("ok.xyz"), 100);
    let cases: &[(&[&str], &str)] = &[
        (
            &[
                "denoise",
                "missing.xyz",
                "-o",
                "o.xyz",
                "--method",
                "laplacian",
            ],
            "missing.xyz",
        ),
        (
            &["denoise", "nan.xyz", "-o", "o.xyz", "--method", "laplacian"],
            "none of its 3 points is finite",
        ),
        (
            &[
                "denoise",
                "empty.xyz",
                "-o",
                "o.xyz",
                "--method",
                "laplacian",
            ],
            "empty",
        ),
        (
            &["denoise", "ok.xyz", "-o", "o.xyz", "--method", "nope"],
            "unknown method",
        ),
        (
            &[
                "denoise", "ok.xyz", "-o", "o.xyz", "--method", "score", "-p", "tlie=5",
            ],
            "unknown parameter",
        ),
        (
            &[
                "denoise",
                "ok.xyz",
                "-o",
                "o.xyz",
                "--method",
                "score",
                "--weights",
                "nope.safetensors",
            ],
            "nope.safetensors",
        ),
        (
            &[
                "denoise",
                "ok.xyz",
                "-o",
                "o.xyz",
                "--method",
                "psr",
                "--precision",
                "fp8",
            ],
            "precision",
        ),
        (
            &[
                "denoise",
                "ok.xyz",
                "-o",
                "no-such-dir/o.xyz",
                "--method",
                "laplacian",
            ],
            "does not exist",
        ),
        (
            &["denoise", "ok.xyz", "-o", "ok.xyz", "--method", "laplacian"],
            "is the input file",
        ),
        (
            &[
                "denoise",
                "ok.xyz",
                "-o",
                "./ok.xyz",
                "--method",
                "laplacian",
            ],
            "is the input file",
        ),
    ];
    let before = std::fs::read(d.join("ok.xyz")).unwrap();
    for (args, want) in cases {
        let o = gpcd(args, &d);
        assert_eq!(o.code, 2, "{args:?}: {}", o.stderr);
        let lines: Vec<&str> = o.stderr.lines().collect();
        assert_eq!(lines.len(), 1, "{args:?}: {:?}", o.stderr);
        assert!(
            lines[0].starts_with("error: ") && lines[0].contains(want),
            "{args:?}: {}",
            lines[0]
        );
    }
    assert_eq!(std::fs::read(d.join("ok.xyz")).unwrap(), before);
}

#[test]
fn flagged_points_become_nan_or_stay_as_asked() {
    // A ToF camera frame with mixed pixels (an organised 176 × 144 PCD with NaN holes;
    // validation seed) through gpcd-scan: `--flagged nan` (the default) sets the flagged
    // pixels' x, y, z to NaN, `--flagged keep` leaves them; count, order and the other
    // fields stay either way.
    let d = tmp("flagged");
    let (_, scan) =
        replay_data_gen::sim::simulate_sensor_frame("objects", "tof+mixed", 0.004, 2003, 0)
            .unwrap();
    replay_data_gen::writers::write_pcd(
        &d.join("in.pcd"),
        &scan,
        false,
        None,
        &replay_data_gen::pose::Pose::IDENTITY,
    )
    .unwrap();
    let input = gpcd::io::read_cloud(&d.join("in.pcd")).unwrap();
    let mut counts = Vec::new();
    for mode in [None, Some("nan"), Some("keep")] {
        let out_name = format!("out-{}.pcd", mode.unwrap_or("default"));
        let mut args = vec![
            "denoise",
            "in.pcd",
            "-o",
            &out_name,
            "--method",
            "gpcd-scan",
            "--json",
        ];
        if let Some(m) = mode {
            args.extend(["--flagged", m]);
        }
        let o = gpcd(&args, &d);
        assert_eq!(o.code, 0, "{}", o.stderr);
        let v: serde_json::Value = serde_json::from_str(o.stdout.trim()).unwrap();
        let flagged = v["flagged"].as_u64().unwrap() as usize;
        assert_eq!(v["flagged_as"], mode.unwrap_or("nan"));
        let out = gpcd::io::read_cloud(&d.join(&out_name)).unwrap();
        assert_eq!(out.len(), input.len());
        assert_eq!(out.organised, input.organised);
        assert_eq!(
            out.attributes, input.attributes,
            "{out_name}: attributes changed"
        );
        let turned: Vec<usize> = (0..input.len())
            .filter(|&i| input.xyz[i][0].is_finite() && !out.xyz[i][0].is_finite())
            .collect();
        if mode == Some("keep") {
            assert!(
                turned.is_empty(),
                "keep: {} points became NaN",
                turned.len()
            );
        } else {
            assert_eq!(turned.len(), flagged, "{out_name}");
            let hits = turned
                .iter()
                .filter(|&&i| scan.return_type[i] == replay_data_gen::sim::RETURN_MIXED)
                .count();
            assert!(
                hits * 10 >= flagged * 8,
                "{hits} of {flagged} flags on mixed pixels"
            );
        }
        counts.push(flagged);
    }
    assert!(counts[0] > 10, "only {} pixels flagged", counts[0]);
    assert!(counts.iter().all(|&c| c == counts[0]), "{counts:?}");
    let bad = gpcd(
        &["denoise", "in.pcd", "-o", "x.pcd", "--flagged", "drop"],
        &d,
    );
    assert_ne!(bad.code, 0);
}
