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

/// The default (`--method auto`) never moves a point: it classifies the injected outliers of a
/// synthetic street scan as noise (precision and recall ≥ 0.9), marked as the user chooses
/// (class 7, class 18, or the withheld flag), and every other byte stays as it was.
#[test]
fn the_default_classifies_noise_and_moves_nothing() {
    let dir = las_support::scratch("las-default");
    let input = dir.join("street.las");
    write_street_scan(
        &input,
        &SynthSpec {
            points: 120_000,
            seed: 5,
            format: 6,
            minor: 4,
            outlier_fraction: 0.005,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let run = |out: &str, extra: &[&str]| {
        let stdout = las_support::clean_ok(&input, &dir.join(out), extra);
        assert!(stdout.contains("moved 0 points"), "{stdout}");
        las_support::records(&dir.join(out)).1
    };
    let (_, before) = las_support::records(&input);
    let rl = before.len() / 120_000;
    let class_of = |r: &[u8]| r[16];
    let withheld = |r: &[u8]| r[15] & 0x04 != 0;
    for (out, extra, marked) in [
        (
            "low.las",
            &[][..],
            &(|r: &[u8]| class_of(r) == 7) as &dyn Fn(&[u8]) -> bool,
        ),
        ("high.las", &["--noise-class", "high"][..], &|r: &[u8]| {
            class_of(r) == 18
        }),
        (
            "withheld.las",
            &["--noise-class", "withheld"][..],
            &|r: &[u8]| withheld(r),
        ),
    ] {
        let after = run(out, extra);
        assert_eq!(after.len(), before.len());
        // Recall counts the injected outliers marked in the output; precision counts the newly
        // marked points that were injected.
        let (mut truth, mut flagged, mut hit, mut found) = (0usize, 0usize, 0usize, 0usize);
        for (a, b) in before.chunks_exact(rl).zip(after.chunks_exact(rl)) {
            assert_eq!(a[..12], b[..12], "{out}: coordinates changed");
            let changed: Vec<usize> = (0..rl).filter(|&i| a[i] != b[i]).collect();
            assert!(
                changed.iter().all(|&i| i == 15 || i == 16),
                "{out}: bytes {changed:?} changed"
            );
            let m = marked(b) && !marked(a);
            // The synthetic scans' outlier marker (user data). Withheld points are left out
            // by default (--ignore-class), so only the others can be found.
            let injected = a[17] == 255 && !withheld(a);
            truth += usize::from(injected);
            flagged += usize::from(m);
            hit += usize::from(injected && m);
            found += usize::from(injected && marked(b));
        }
        let (p, r) = (hit as f64 / flagged as f64, found as f64 / truth as f64);
        assert!(truth > 400, "{truth}");
        assert!(
            p >= 0.9 && r >= 0.9,
            "{out}: precision {p:.3}, recall {r:.3}"
        );
    }
}

#[test]
fn stdin_and_stdout_carry_a_whole_file_through_a_pipeline() {
    use std::io::Write;
    use std::process::Stdio;
    let dir = las_support::scratch("las-pipe");
    let input = dir.join("in.laz");
    write_street_scan(
        &input,
        &SynthSpec {
            points: 20_000,
            compress: true,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let by_file = dir.join("by-file.las");
    let status = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .args(["clean", "--format", "las"])
        .arg(&input)
        .arg("-o")
        .arg(&by_file)
        .output()
        .unwrap();
    assert!(status.status.success());
    // cat in.laz | gpcd clean - -o - --format las > piped.las
    let mut child = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .args(["clean", "-", "-o", "-", "--format", "las", "--temp-dir"])
        .arg(&dir)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let bytes = std::fs::read(&input).unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let feeder = std::thread::spawn(move || stdin.write_all(&bytes));
    let out = child.wait_with_output().unwrap();
    feeder.join().unwrap().unwrap();
    let report = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{report}");
    assert!(
        report.contains("20000 points in"),
        "the report goes to stderr: {report}"
    );
    assert_eq!(
        out.stdout,
        std::fs::read(&by_file).unwrap(),
        "stdout carries exactly the file a file output gets"
    );
    // Nothing left in the scratch folder; empty stdin and folders are clear errors.
    let hidden: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(hidden.is_empty(), "{hidden:?}");
    let empty = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .args(["clean", "-", "-o", "-"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(empty.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&empty.stderr).contains("no data"));
    let folder = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .arg("clean")
        .arg(&dir)
        .args(["-o", "-"])
        .output()
        .unwrap();
    assert_eq!(folder.status.code(), Some(2));
}

/// `gpcd clean --method gpcd-fit` runs the survey weights (run k, embedded) and says so;
/// `--weights` wins, and other weights move the points otherwise.
#[test]
fn gpcd_fit_on_a_survey_runs_its_survey_weights_unless_weights_are_given() {
    let dir = las_support::scratch("las-survey-weights");
    let input = dir.join("street.las");
    write_street_scan(
        &input,
        &SynthSpec {
            points: 12_000,
            seed: 9,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let run = |out: &str, extra: &[&str]| {
        let args = [&["--method", "gpcd-fit"], extra].concat();
        let stdout = las_support::clean_ok(&input, &dir.join(out), &args);
        assert!(!stdout.contains("moved 0 points"), "{stdout}");
        (stdout, las_support::records(&dir.join(out)).1)
    };
    let (survey, survey_records) = run("survey.las", &[]);
    assert!(
        survey.contains("method gpcd-fit: weights embedded:gpcd-fit-survey.safetensors"),
        "{survey}"
    );
    let (objects, object_records) = run(
        "objects.las",
        &["--weights", "embedded:gpcd-fit.safetensors"],
    );
    assert!(
        objects.contains("method gpcd-fit: weights embedded:gpcd-fit.safetensors"),
        "{objects}"
    );
    assert_ne!(survey_records, object_records);
    std::fs::remove_dir_all(&dir).ok();
}
