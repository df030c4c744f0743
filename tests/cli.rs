//! The `gpcd` binary end to end: help text, one-line errors with exit code 2 for every class
//! of bad input, and sample → noise → eval (and demo) on a procedural mesh.

use gpcd::geometry::{PointCloud, primitives};
use std::path::{Path, PathBuf};

mod cli_support;
use cli_support::{Out, Shared, run_gpcd, scratch_dir};

fn gpcd(args: &[&str], cwd: &Path) -> Out {
    // The procedural fallback, whatever this machine has in ../shared.
    run_gpcd(args, cwd, Shared::Hidden)
}

fn tmp(name: &str) -> PathBuf {
    scratch_dir("cli", name)
}

/// Exit code 2, exactly one stderr line `error: …` containing `want`, no panic.
fn assert_clean_error(o: &Out, want: &str, what: &str) {
    assert_eq!(o.code, 2, "{what}: exit code; stderr: {}", o.stderr);
    let lines: Vec<&str> = o.stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{what}: want one line, got {:?}", o.stderr);
    assert!(lines[0].starts_with("error: "), "{what}: {}", lines[0]);
    assert!(
        lines[0].contains(want),
        "{what}: {:?} lacks {want:?}",
        lines[0]
    );
    assert!(!o.stderr.contains("panicked"), "{what}: {}", o.stderr);
}

#[test]
fn help_explains_units_and_defaults() {
    let d = tmp("help");
    let top = gpcd(&["--help"], &d);
    assert_eq!(top.code, 0);
    for cmd in ["sample", "noise", "eval", "demo", "methods"] {
        assert!(top.stdout.contains(cmd), "top-level help lacks {cmd}");
    }
    let noise = gpcd(&["noise", "--help"], &d).stdout;
    assert!(noise.contains("bounding-sphere radius") && noise.contains("0.02"));
    assert!(noise.contains("[default: gaussian]") && noise.contains("unidirectional"));
    let eval = gpcd(&["eval", "--help"], &d).stdout;
    assert!(eval.contains("raw") && eval.contains("×10⁴") && eval.contains("×10³"));
    assert!(eval.contains("unit-sphere"));
    let sample = gpcd(&["sample", "--help"], &d).stdout;
    assert!(sample.contains("unit sphere") && sample.contains("--keep-scale"));
    assert!(sample.contains("[default: 10000]"));
    let demo = gpcd(&["demo", "--help"], &d).stdout;
    assert!(demo.contains("×1e4") && demo.contains("[default: 0.02]"));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn every_bad_input_class_is_one_line_and_exit_2() {
    let d = tmp("bad");
    let w = |name: &str, body: &[u8]| std::fs::write(d.join(name), body).unwrap();
    w("ok.xyz", b"0 0 0\n1 0 0\n0 1 0\n0 0 1\n");
    w("nan.xyz", b"0 0 0\n1 nan 0\n");
    w("inf.xyz", b"0 0 0\n1 0 -inf\n");
    w("empty.xyz", b"# nothing here\n\n");
    w("bad.xyz", b"0 0 0\n1 0\n");
    w("bad.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n");
    w("nofaces.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n");
    w("trunc.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0");
    w("flat.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n2 0 0\n3 0 1 2\n");
    w(
        "nanmesh.off",
        b"OFF\n3 1 0\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n",
    );
    w("x.npy", b"\x93NUMPY\x01\x00\x10\x00{'descr': '<i4'}");
    let cases: &[(&[&str], &str, &str)] = &[
        (
            &["noise", "missing.xyz", "-o", "o.xyz"],
            "missing.xyz",
            "missing file",
        ),
        (
            &["noise", "ok.las9", "-o", "o.xyz"],
            "unsupported format",
            "unknown input extension",
        ),
        (
            &["noise", "ok.xyz", "-o", "o.stl"],
            "supported: .xyz",
            "unknown output extension",
        ),
        (
            &["noise", "ok.xyz", "-o", "nodir/o.xyz"],
            "does not exist",
            "missing output folder",
        ),
        (
            &["noise", "bad.xyz", "-o", "o.xyz"],
            "line 2",
            "malformed xyz",
        ),
        (
            &["noise", "trunc.ply", "-o", "o.xyz"],
            "follow the header",
            "truncated ply",
        ),
        (&["noise", "x.npy", "-o", "o.xyz"], "NPY", "malformed npy"),
        (
            &["noise", "empty.xyz", "-o", "o.xyz"],
            "is empty",
            "empty cloud",
        ),
        (
            &["noise", "nan.xyz", "-o", "o.xyz"],
            "non-finite coordinate at point 1",
            "NaN",
        ),
        (&["noise", "inf.xyz", "-o", "o.xyz"], "non-finite", "inf"),
        (
            &["noise", "ok.xyz", "--level=-0.1", "-o", "o.xyz"],
            "--level",
            "negative level",
        ),
        (
            &["noise", "ok.xyz", "--level", "NaN", "-o", "o.xyz"],
            "--level",
            "NaN level",
        ),
        (
            &["eval", "--pred", "nan.xyz", "--gt", "ok.xyz"],
            "--pred",
            "NaN prediction",
        ),
        (
            &["eval", "--pred", "ok.xyz", "--gt", "empty.xyz"],
            "--gt",
            "empty gt",
        ),
        (
            &[
                "eval",
                "--pred",
                "ok.xyz",
                "--gt",
                "ok.xyz",
                "--mesh",
                "nofaces.ply",
            ],
            "no face element",
            "mesh without faces",
        ),
        (
            &[
                "eval", "--pred", "ok.xyz", "--gt", "ok.xyz", "--mesh", "bad.off",
            ],
            "line 6",
            "bad face index",
        ),
        (
            &[
                "eval", "--pred", "ok.xyz", "--gt", "ok.xyz", "--mesh", "flat.off",
            ],
            "zero surface area",
            "degenerate mesh",
        ),
        (
            &[
                "eval",
                "--pred",
                "ok.xyz",
                "--gt",
                "ok.xyz",
                "--mesh",
                "nanmesh.off",
            ],
            "non-finite",
            "NaN mesh",
        ),
        (
            &[
                "eval", "--pred", "ok.xyz", "--gt", "ok.xyz", "--mesh", "ok.xyz",
            ],
            "supported: .off",
            "cloud as mesh",
        ),
        (
            &[
                "eval", "--pred", "ok.xyz", "--gt", "ok.xyz", "--uni-p", "0.004,-1",
            ],
            "--uni-p",
            "bad uni p",
        ),
        (
            &["sample", "bad.off", "-o", "o.xyz"],
            "line 6",
            "malformed mesh",
        ),
        (
            &["sample", "flat.off", "-o", "o.xyz"],
            "zero surface area",
            "degenerate mesh",
        ),
        (
            &["sample", "bad.off", "--points", "0", "-o", "o.xyz"],
            "--points",
            "zero points",
        ),
        (
            &["demo", "--method", "no-such-method"],
            "unknown method",
            "unknown method",
        ),
        (
            &["demo", "--mesh", "bad.off"],
            "line 6",
            "demo with a bad mesh",
        ),
    ];
    for (args, want, what) in cases {
        let o = gpcd(args, &d);
        assert_clean_error(&o, want, what);
    }
    // Nothing was written by the failed commands.
    assert!(!d.join("o.xyz").exists());
    // Clap's own usage errors also exit with 2.
    assert_eq!(gpcd(&["noise"], &d).code, 2);
    std::fs::remove_dir_all(&d).unwrap();
}

fn read(p: &Path) -> PointCloud {
    gpcd::io::read_cloud(p).unwrap()
}

fn norm(p: &[f32; 3]) -> f32 {
    (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()
}

fn eval_json(d: &Path, args: &[&str]) -> serde_json::Value {
    let mut a = vec!["eval", "--json"];
    a.extend_from_slice(args);
    let o = gpcd(&a, d);
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert_eq!(o.stdout.lines().count(), 1, "one JSON object: {}", o.stdout);
    serde_json::from_str(&o.stdout).unwrap()
}

/// sample → noise → eval on a procedural torus. Closed-form checks: a cloud against itself
/// has CD = Hausdorff = 0; Gaussian noise of scale s on a smooth surface gives a P2M close to
/// s² (the squared normal offset; the mesh → points term is small).
#[test]
fn sample_noise_eval_end_to_end() {
    let d = tmp("e2e");
    let mesh = primitives::torus(3.0, 1.0, 128, 64);
    gpcd::io::write_mesh(&d.join("torus.obj"), &mesh).unwrap();
    let n = 6000;
    let ns = n.to_string();
    let run_ok = |args: &[&str]| {
        let o = gpcd(args, &d);
        assert_eq!(o.code, 0, "{args:?}: {}", o.stderr);
    };
    run_ok(&[
        "sample",
        "torus.obj",
        "--points",
        &ns,
        "--seed",
        "3",
        "-o",
        "gt.ply",
        "--mesh-out",
        "unit.off",
    ]);
    run_ok(&[
        "sample",
        "torus.obj",
        "--points",
        &ns,
        "--seed",
        "3",
        "-o",
        "gt2.ply",
    ]);
    run_ok(&[
        "sample",
        "torus.obj",
        "--points",
        &ns,
        "--seed",
        "4",
        "-o",
        "gt3.ply",
    ]);
    run_ok(&[
        "sample",
        "torus.obj",
        "--points",
        &ns,
        "--seed",
        "3",
        "--keep-scale",
        "-o",
        "raw.xyz",
    ]);
    let gt = read(&d.join("gt.ply"));
    assert_eq!(gt.len(), n);
    assert!(gt.xyz.iter().all(|p| norm(p) <= 1.0 + 1e-5));
    assert!(gt.xyz.iter().map(norm).fold(0.0, f32::max) > 0.99);
    assert_eq!(
        std::fs::read(d.join("gt.ply")).unwrap(),
        std::fs::read(d.join("gt2.ply")).unwrap()
    );
    assert_ne!(gt.xyz, read(&d.join("gt3.ply")).xyz);
    // --keep-scale: the mesh's own frame (torus radius up to 4).
    let raw = read(&d.join("raw.xyz"));
    assert!(raw.xyz.iter().map(norm).fold(0.0, f32::max) > 3.9);

    run_ok(&[
        "noise",
        "gt.ply",
        "--kind",
        "gaussian",
        "--level",
        "0.02",
        "--seed",
        "9",
        "-o",
        "noisy.xyz",
    ]);
    run_ok(&[
        "noise",
        "gt.ply",
        "--kind",
        "gaussian",
        "--level",
        "0.02",
        "--seed",
        "9",
        "-o",
        "noisy2.xyz",
    ]);
    assert_eq!(
        std::fs::read(d.join("noisy.xyz")).unwrap(),
        std::fs::read(d.join("noisy2.xyz")).unwrap()
    );
    let noisy = read(&d.join("noisy.xyz"));
    assert_eq!(noisy.len(), n);
    assert_ne!(noisy.xyz, gt.xyz);

    let same = eval_json(
        &d,
        &["--pred", "gt.ply", "--gt", "gt.ply", "--mesh", "unit.off"],
    );
    assert_eq!(same["cd"].as_f64(), Some(0.0));
    assert_eq!(same["hausdorff"].as_f64(), Some(0.0));
    assert_eq!(same["n_pred"].as_u64(), Some(n as u64));

    let r = eval_json(
        &d,
        &[
            "--pred",
            "noisy.xyz",
            "--gt",
            "gt.ply",
            "--mesh",
            "unit.off",
        ],
    );
    for k in ["cd", "p2m", "uni", "hausdorff", "n_pred", "n_gt"] {
        assert!(r.get(k).is_some(), "missing key {k}: {r}");
    }
    assert_eq!(r["n_gt"].as_u64(), Some(n as u64));
    let s = 0.02f64; // the GT is unit-sphere normalised, radius 1
    let p2m = r["p2m"].as_f64().unwrap();
    assert!(
        p2m > 0.7 * s * s && p2m < 1.6 * s * s,
        "p2m {p2m} vs s² {}",
        s * s
    );
    let cd = r["cd"].as_f64().unwrap();
    assert!(cd > 0.0 && cd < 4.0 * s * s, "cd {cd}");
    assert!(r["hausdorff"].as_f64().unwrap() > 2.0 * s);
    // Without a mesh, p2m is null; the table names the paper scaling.
    let no_mesh = eval_json(&d, &["--pred", "noisy.xyz", "--gt", "gt.ply"]);
    assert!(no_mesh["p2m"].is_null());
    let table = gpcd(
        &[
            "eval",
            "--pred",
            "noisy.xyz",
            "--gt",
            "gt.ply",
            "--mesh",
            "unit.off",
        ],
        &d,
    );
    assert_eq!(table.code, 0, "{}", table.stderr);
    assert!(table.stdout.contains("×1e4") && table.stdout.contains("×1e3"));
    std::fs::remove_dir_all(&d).unwrap();
}

/// The demo runs on the procedural fallback with the learned default of our own weights
/// (`gpcd-fit`, no ../shared), writes its files, and denoising brings the cloud closer to
/// the surface (CD and P2M of the denoised cloud below those of the noisy one).
/// `gpcd demo -p key=value` passes parameters to the method it runs; a bad one is a clear
/// error (exit 2) before anything is written.
#[test]
fn demo_parameters_reach_the_method() {
    let d = tmp("demo-params");
    let args = |extra: &[&'static str]| -> Vec<&'static str> {
        let mut a = vec!["demo", "--points", "2000", "--out", "out", "--seed", "3"];
        a.extend_from_slice(extra);
        a
    };
    let o = gpcd(&args(&["--method", "gpcd-fit", "-p", "coarse_draws=1"]), &d);
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(o.stdout.contains("method:  gpcd-fit"), "{}", o.stdout);
    let bad = tmp("demo-params-bad");
    let o = gpcd(
        &args(&["--method", "gpcd-fit", "-p", "coarse_draws=0"]),
        &bad,
    );
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("coarse_draws"), "{}", o.stderr);
    assert!(!bad.join("out").join("denoised.xyz").exists());
    let o = gpcd(&args(&["-p", "coarse_draws"]), &bad);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("expected key=value"), "{}", o.stderr);
}

#[test]
fn demo_runs_and_improves_p2m() {
    let d = tmp("demo");
    let o = gpcd(
        &["demo", "--points", "4000", "--out", "out", "--seed", "2"],
        &d,
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(o.stdout.contains("procedural torus"), "{}", o.stdout);
    assert!(o.stdout.contains("method:  gpcd-fit"), "{}", o.stdout);
    // One note says which method `auto` took and why the published ones were passed over.
    let notes: Vec<&str> = o
        .stderr
        .lines()
        .filter(|l| l.starts_with("note:"))
        .collect();
    assert_eq!(notes.len(), 1, "{}", o.stderr);
    // The four methods on the published weights miss them for one reason: said once.
    assert!(
        notes[0].contains("auto uses gpcd-fit")
            && notes[0].contains("gpcd-psr, gpcd-score, psr, score unavailable")
            && notes[0].matches("not shipped").count() == 1,
        "{}",
        notes[0]
    );
    for f in ["mesh.off", "gt.xyz", "noisy.xyz", "denoised.xyz"] {
        assert!(d.join("out").join(f).exists(), "{f}");
    }
    let noisy = eval_json(
        &d,
        &[
            "--pred",
            "out/noisy.xyz",
            "--gt",
            "out/gt.xyz",
            "--mesh",
            "out/mesh.off",
        ],
    );
    let den = eval_json(
        &d,
        &[
            "--pred",
            "out/denoised.xyz",
            "--gt",
            "out/gt.xyz",
            "--mesh",
            "out/mesh.off",
        ],
    );
    let (a, b) = (noisy["p2m"].as_f64().unwrap(), den["p2m"].as_f64().unwrap());
    assert!(b < a, "denoised P2M {b} should be below noisy {a}");
    let (a, b) = (noisy["cd"].as_f64().unwrap(), den["cd"].as_f64().unwrap());
    assert!(
        b < 0.8 * a,
        "denoised CD {b} should be well below noisy {a}"
    );
    assert_eq!(den["n_pred"], noisy["n_pred"]);
    std::fs::remove_dir_all(&d).unwrap();
}
