//! Bad inputs through the `gpcd clean` binary: one clear `error:` line, exit code 2, and no
//! output (nor scratch) left behind — an existing output file stays as it was.

mod las_support;

use gpcd::las::synth::{SynthSpec, write_street_scan};
use las_support::scratch;
use std::path::Path;
use std::process::Command;

fn clean(input: &Path, output: &Path) -> (i32, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .arg("clean")
        .arg(input)
        .arg("-o")
        .arg(output)
        .args(["--max-memory", "256MiB", "--method", "laplacian"])
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// Runs a failing clean and checks the promises; returns stderr.
fn fails(input: &Path, dir: &Path, expect: &str) -> String {
    let output = dir.join("out.laz");
    std::fs::write(&output, b"previous result").unwrap();
    let (code, err) = clean(input, &output);
    assert_eq!(code, 2, "exit code for {}: {err}", input.display());
    let line = err
        .lines()
        .find(|l| l.starts_with("error: "))
        .unwrap_or_else(|| panic!("no error line in {err:?}"));
    assert!(line.contains(expect), "{line:?} should mention {expect:?}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(
        std::fs::read(&output).unwrap(),
        b"previous result",
        "output untouched"
    );
    let leftovers: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(
        leftovers.is_empty(),
        "scratch/temp files left: {leftovers:?}"
    );
    line.to_string()
}

/// Writes `bytes` as `dir/<sub>/<file>` and runs [`fails`] on it there (each case gets a
/// folder of its own, so leftovers are checked per case).
fn fails_with(dir: &Path, sub: &str, file: &str, bytes: &[u8], expect: &str) -> String {
    let sub = dir.join(sub);
    std::fs::create_dir_all(&sub).unwrap();
    let input = sub.join(file);
    std::fs::write(&input, bytes).unwrap();
    fails(&input, &sub, expect)
}

fn good_file(dir: &Path, name: &str, compress: bool, format: u8, minor: u8) -> Vec<u8> {
    let p = dir.join(name);
    write_street_scan(
        &p,
        &SynthSpec {
            points: 5000,
            compress,
            format,
            minor,
            evlrs: usize::from(minor == 4),
            ..SynthSpec::default()
        },
    )
    .unwrap();
    std::fs::read(&p).unwrap()
}

#[test]
fn truncated_files_are_reported_and_leave_no_output() {
    let dir = scratch("las-trunc");
    let las = good_file(&dir, "good.las", false, 3, 2);
    let laz = good_file(&dir, "good.laz", true, 7, 4);
    let laz12 = good_file(&dir, "good12.laz", true, 3, 2);
    std::fs::remove_file(dir.join("good12.laz")).unwrap();
    std::fs::remove_file(dir.join("good.las")).unwrap();
    std::fs::remove_file(dir.join("good.laz")).unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("half.las", las[..las.len() / 2].to_vec(), "truncated"),
        (
            "one-byte-short.las",
            las[..las.len() - 1].to_vec(),
            "truncated",
        ),
        ("header-only.las", las[..200].to_vec(), "truncated header"),
        ("empty.las", Vec::new(), "truncated header"),
        ("half.laz", laz[..laz.len() / 2].to_vec(), "truncated"),
        (
            "no-points.laz",
            laz[..laz.len() * 9 / 10].to_vec(),
            "truncated",
        ),
        (
            "chunks.laz",
            laz12[..laz12.len() * 2 / 3].to_vec(),
            "chunk table",
        ),
        ("vlrs-only.laz", laz12[..1000].to_vec(), "truncated"),
    ];
    for (name, bytes, expect) in cases {
        let line = fails_with(&dir, &name.replace('.', "_"), name, &bytes, expect);
        assert!(line.contains(name), "{line:?} names the file");
    }
}

#[test]
fn corrupted_headers_are_reported_and_leave_no_output() {
    let dir = scratch("las-corrupt");
    let good = good_file(&dir, "good.las", false, 1, 2);
    std::fs::remove_file(dir.join("good.las")).unwrap();
    let patch = |o: usize, v: &[u8]| {
        let mut b = good.clone();
        b[o..o + v.len()].copy_from_slice(v);
        b
    };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("signature", patch(0, b"LASX"), "signature"),
        ("version", patch(24, &[2, 0]), "unsupported LAS version 2.0"),
        ("format", patch(104, &[42]), "unsupported point format 42"),
        (
            "record-length",
            patch(105, &10u16.to_le_bytes()),
            "shorter than point format 1",
        ),
        (
            "header-size",
            patch(94, &100u16.to_le_bytes()),
            "header size",
        ),
        (
            "offset",
            patch(96, &u32::MAX.to_le_bytes()),
            "offset to point data",
        ),
        ("vlr-count", patch(100, &1000u32.to_le_bytes()), "VLR"),
        ("scale", patch(131, &0f64.to_le_bytes()), "scale"),
        ("nan-offset", patch(155, &f64::NAN.to_le_bytes()), "offset"),
        (
            "point-count",
            patch(107, &u32::MAX.to_le_bytes()),
            "truncated",
        ),
    ];
    for (name, bytes, expect) in cases {
        fails_with(&dir, name, &format!("{name}.las"), &bytes, expect);
    }
}

/// A LAZ chunk table whose chunk count the file cannot hold (the decoder would allocate an
/// entry per claimed chunk: 0xFFFFFFFF is 64 GiB) is refused before decoding, with no output
/// or scratch left behind.
#[test]
fn lying_chunk_tables_are_refused() {
    let dir = scratch("las-chunks");
    let good = good_file(&dir, "good.laz", true, 3, 2);
    std::fs::remove_file(dir.join("good.laz")).unwrap();
    let offset_to_points = u32::from_le_bytes(good[96..100].try_into().unwrap()) as usize;
    let table = i64::from_le_bytes(
        good[offset_to_points..offset_to_points + 8]
            .try_into()
            .unwrap(),
    );
    assert!(table > 0, "the writer wrote a chunk table");
    let count_at = table as usize + 4;
    let real = u32::from_le_bytes(good[count_at..count_at + 4].try_into().unwrap());
    assert!(real >= 1);
    for (name, count) in [
        ("huge", u32::MAX),
        ("zero", 0),
        ("one-per-byte-plus", 200_000),
    ] {
        let mut b = good.clone();
        b[count_at..count_at + 4].copy_from_slice(&count.to_le_bytes());
        let line = fails_with(&dir, name, &format!("{name}.laz"), &b, "chunk table");
        assert!(line.contains(&format!("claims {count} chunks")), "{line}");
    }
    // A writer that could not seek back leaves -1 and puts the table's offset in the last 8
    // bytes of the file, where the decoder then looks (found by tests/fuzz_decoders.rs: a
    // 62 GB chunk-table allocation).
    let mut b = good.clone();
    b[offset_to_points..offset_to_points + 8].copy_from_slice(&(-1i64).to_le_bytes());
    b[count_at..count_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    b.extend_from_slice(&table.to_le_bytes());
    let line = fails_with(&dir, "at-the-end", "end.laz", &b, "chunk table");
    assert!(
        line.contains(&format!("claims {} chunks", u32::MAX)),
        "{line}"
    );
    // A LAS 1.2 header announcing no points: the decoder still reads the chunk table.
    let mut b = good.clone();
    b[107..111].copy_from_slice(&0u32.to_le_bytes());
    b[count_at..count_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    let line = fails_with(&dir, "no-points", "empty.laz", &b, "chunk table");
    assert!(line.contains("for 0 points"), "{line}");
}

#[test]
fn lying_layer_sizes_are_refused_before_the_decoder_allocates() {
    // Point format 6 (layered LAZ): chunk 0 is the first point raw (30 bytes), its point
    // count and 9 layer sizes; the first layer size set to ~4 GiB made laz allocate that much
    // and abort (found by tests/fuzz_decoders.rs).
    let dir = scratch("las-layers");
    let good = good_file(&dir, "good.laz", true, 6, 4);
    std::fs::remove_file(dir.join("good.laz")).unwrap();
    let offset_to_points = u32::from_le_bytes(good[96..100].try_into().unwrap()) as usize;
    let sizes_at = offset_to_points + 8 + 30 + 4;
    for (name, at, size) in [
        ("first-layer", sizes_at, 0xFFFF_FF00u32),
        ("last-layer", sizes_at + 8 * 4, 0x7FFF_FFFF),
        ("no-points", sizes_at - 4, 0),
    ] {
        let mut b = good.clone();
        b[at..at + 4].copy_from_slice(&size.to_le_bytes());
        let line = fails_with(&dir, name, &format!("{name}.laz"), &b, "corrupt LAZ chunk");
        assert!(line.contains("chunk 0"), "{line}");
    }
}

#[test]
fn an_item_list_declaring_gigabytes_of_layer_sizes_is_refused_before_allocating() {
    // 10,000 extra-byte items of 65,535 bytes each (60 KB of LASzip VLR) declare 655 million
    // layers: chunk 0's layer sizes alone would take 2.6 GB (they were allocated, then found
    // not to fit).
    let dir = scratch("las-items");
    let good = good_file(&dir, "good.laz", true, 6, 4);
    std::fs::remove_file(dir.join("good.laz")).unwrap();
    let u16_at = |b: &[u8], i: usize| u16::from_le_bytes([b[i], b[i + 1]]) as usize;
    let mut vlr = u16_at(&good, 94);
    while &good[vlr + 2..vlr + 16] != b"laszip encoded" {
        vlr += 54 + u16_at(&good, vlr + 20);
    }
    let (len, items) = (u16_at(&good, vlr + 20), u16_at(&good, vlr + 54 + 32));
    let add = 10_000usize;
    let end = vlr + 54 + len;
    let mut b = good[..end].to_vec();
    for _ in 0..add {
        b.extend_from_slice(&[14, 0, 0xff, 0xff, 3, 0]); // Byte14, 65,535 bytes, version 3
    }
    b.extend_from_slice(&good[end..]);
    let shift = 6 * add;
    b[vlr + 20..vlr + 22].copy_from_slice(&((len + shift) as u16).to_le_bytes());
    b[vlr + 54 + 32..vlr + 54 + 34].copy_from_slice(&((items + add) as u16).to_le_bytes());
    // Absolute offsets after the VLR move with it: point data, chunk table, EVLRs.
    let bump = |b: &mut Vec<u8>, at: usize, w: usize| {
        let mut v = [0u8; 8];
        v[..w].copy_from_slice(&b[at..at + w]);
        let moved = u64::from_le_bytes(v) + shift as u64;
        b[at..at + w].copy_from_slice(&moved.to_le_bytes()[..w]);
    };
    bump(&mut b, 96, 4);
    bump(&mut b, 235, 8);
    let points = u32::from_le_bytes(b[96..100].try_into().unwrap()) as usize;
    bump(&mut b, points, 8);
    let line = fails_with(&dir, "items", "items.laz", &b, "corrupt LAZ chunk");
    assert!(line.contains("655350009 layer sizes"), "{line}");
}

#[test]
fn bad_arguments_exit_2() {
    let dir = scratch("las-args");
    good_file(&dir, "in.las", false, 6, 4);
    let input = dir.join("in.las");
    let (code, err) = clean(&input, &dir.join("out.xyz"));
    assert_eq!(code, 2);
    assert!(err.contains(".las or .laz"), "{err}");
    let (code, err) = clean(&input, &dir.join("missing").join("o.las"));
    assert_eq!(code, 2);
    assert!(err.contains("does not exist"), "{err}");
    assert!(!dir.join("missing").exists());
    let (code, err) = clean(&input, &input);
    assert_eq!(code, 2);
    assert!(err.contains("is the input file"), "{err}");
    let o = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .args(["clean"])
        .arg(&input)
        .arg("-o")
        .arg(dir.join("o.las"))
        .args(["--max-memory", "1MiB", "--method", "laplacian"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("max-memory"));
    assert!(!dir.join("o.las").exists());
}

#[test]
fn a_file_without_points_is_cleaned_to_a_file_without_points() {
    let dir = scratch("las-empty");
    let input = dir.join("none.las");
    write_street_scan(
        &input,
        &SynthSpec {
            points: 0,
            evlrs: 1,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    for ext in ["las", "laz"] {
        let output = dir.join(format!("out.{ext}"));
        let (code, err) = clean(&input, &output);
        assert_eq!(code, 0, "{err}");
        let r = las::Reader::from_path(&output).unwrap();
        assert_eq!(r.header().number_of_points(), 0);
        las_support::check_roundtrip(&input, &output, false);
    }
}

/// Hidden entries (scratch folders, temporary outputs) in `dir`.
fn hidden(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect()
}

/// Starts `gpcd clean input -o output` (bilateral, so it runs for seconds) and returns once
/// its scratch folder exists.
#[cfg(unix)]
fn start_clean(input: &Path, output: &Path, dir: &Path) -> std::process::Child {
    let child = Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .arg("clean")
        .arg(input)
        .arg("-o")
        .arg(output)
        .args(["--method", "bilateral", "--max-memory", "64MiB"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !hidden(dir).iter().any(|n| n.starts_with(".gpcd-clean-")) {
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(60),
            "no scratch folder appeared"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child
}

#[cfg(unix)]
#[test]
fn interrupted_cleans_leave_nothing_and_a_killed_one_reruns() {
    let dir = scratch("las-signals");
    let input_dir = dir.join("in");
    std::fs::create_dir_all(&input_dir).unwrap();
    let input = input_dir.join("big.las");
    write_street_scan(
        &input,
        &SynthSpec {
            points: 400_000,
            ..SynthSpec::default()
        },
    )
    .unwrap();
    let out_dir = dir.join("out");
    std::fs::create_dir_all(&out_dir).unwrap();
    let output = out_dir.join("clean.las");

    // SIGTERM (and SIGINT) mid-run: scratch and temporary output removed, exit 128 + signal.
    for (sig, code) in [("-TERM", 143), ("-INT", 130)] {
        let child = start_clean(&input, &output, &out_dir);
        let pid = child.id().to_string();
        assert!(
            Command::new("kill")
                .args([sig, &pid])
                .status()
                .unwrap()
                .success()
        );
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{sig}: {err}");
        assert!(err.contains("interrupted"), "{err}");
        assert!(!output.exists(), "{sig}: a partial output appeared");
        assert!(
            hidden(&out_dir).is_empty(),
            "{sig}: left {:?}",
            hidden(&out_dir)
        );
    }

    // SIGKILL cannot be caught: scratch may stay, but no output is ever visible, and a
    // re-run completes.
    let mut child = start_clean(&input, &output, &out_dir);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!output.exists(), "a killed clean left a visible output");
    let (code, err) = clean(&input, &output);
    assert_eq!(code, 0, "{err}");
    let n = |p: &Path| {
        las::Reader::from_path(p)
            .unwrap()
            .header()
            .number_of_points()
    };
    assert_eq!(n(&output), n(&input));
}

#[test]
fn a_huge_laszip_chunk_size_is_decoded_sequentially() {
    // The chunk-parallel decoder buffers chunk_size × record_len bytes for a file's last
    // chunk: a chunk size of 8.4 M points in a 5 KB file made it take 285 MB (found by
    // tests/fuzz_decoders.rs). Such files now go through the sequential decoder.
    let dir = scratch("las-chunk-size");
    let good = good_file(&dir, "good.laz", true, 3, 2);
    let at = good
        .windows(14)
        .position(|w| w == b"laszip encoded")
        .expect("a LASzip VLR")
        + 16
        + 2
        + 2
        + 32
        + 12;
    let mut b = good.clone();
    b[at..at + 4].copy_from_slice(&8_373_072u32.to_le_bytes());
    let input = dir.join("big-chunks.laz");
    std::fs::write(&input, &b).unwrap();
    let layout = |p: &Path| gpcd::las::LasLayout::open(p).unwrap();
    assert!(layout(&dir.join("good.laz")).laz_parallel);
    assert!(!layout(&input).laz_parallel);
    let out = dir.join("out.laz");
    let (code, err) = clean(&input, &out);
    assert_eq!(code, 0, "{err}");
    let n = |p: &Path| {
        las::Reader::from_path(p)
            .unwrap()
            .header()
            .number_of_points()
    };
    assert_eq!(n(&out), 5000);
}

#[cfg(unix)]
#[test]
fn a_full_disk_during_the_write_gives_an_error_and_no_output() {
    // RLIMIT_FSIZE stands in for a full disk: with SIGXFSZ ignored, every write past the
    // limit fails (EFBIG) the way one on a full file system does (ENOSPC). The limit grows
    // until the clean succeeds, so the runs before fail in the scratch files and then in
    // the output itself (the displacement field makes the output the largest file).
    let dir = scratch("las-disk-full");
    good_file(&dir, "in.las", false, 6, 4);
    let input = dir.join("in.las");
    let before = std::fs::read(&input).unwrap();
    let out_dir = dir.join("out");
    std::fs::create_dir_all(&out_dir).unwrap();
    let output = out_dir.join("clean.las");
    let mut failed_in_output = false;
    for kib in (32..=2048).step_by(32) {
        std::fs::write(&output, b"previous result").unwrap();
        let script = format!(
            "trap '' XFSZ; ulimit -f {kib}; exec '{}' clean '{}' -o '{}' --method laplacian \
             --max-memory 256MiB --displacement-field",
            env!("CARGO_BIN_EXE_gpcd"),
            input.display(),
            output.display()
        );
        let o = Command::new("sh").args(["-c", &script]).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(std::fs::read(&input).unwrap(), before, "input untouched");
        if o.status.success() {
            assert!(failed_in_output, "no limit made the output write fail");
            let n = las::Reader::from_path(&output)
                .unwrap()
                .header()
                .number_of_points();
            assert_eq!(n, 5000);
            return;
        }
        assert_eq!(o.status.code(), Some(2), "{kib} KiB: {err}");
        let line = err
            .lines()
            .find(|l| l.starts_with("error: "))
            .unwrap_or_default();
        assert!(line.contains("File too large"), "{kib} KiB: {err}");
        failed_in_output |= line.contains(&output.display().to_string());
        assert_eq!(
            std::fs::read(&output).unwrap(),
            b"previous result",
            "{kib} KiB"
        );
        assert!(
            hidden(&out_dir).is_empty(),
            "{kib} KiB: left {:?}",
            hidden(&out_dir)
        );
    }
    panic!("the clean never succeeded under 2 MiB");
}
