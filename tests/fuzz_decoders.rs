//! Every decoder fed mutated inputs (a stable, seeded stand-in for the `cargo fuzz` targets in
//! fuzz/): each call must return an error or a value, never panic, never take more memory
//! than a constant factor of its input, and never hang. One test function on purpose: the
//! allocation counter below is process-wide, so no other test may run beside it.
//!
//! Cases per decoder: `GPCD_FUZZ_CASES` (default 10,000); `GPCD_FUZZ_SEED` picks another
//! stream of mutations. A failure prints the decoder and the case number and keeps the input
//! in the scratch folder; with `GPCD_FUZZ_TRACE` set, every input is written there before its
//! call, so an abort (which no catch stops) leaves `<decoder>-last.bin`.

use gpcd::io::frame::{native, ros2};
use gpcd::util::Rng;
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// The system allocator, counting live bytes and their peak.
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let now = LIVE.fetch_add(l.size(), Ordering::Relaxed) + l.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        LIVE.fetch_sub(l.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            if new >= l.size() {
                let now = LIVE.fetch_add(new - l.size(), Ordering::Relaxed) + new - l.size();
                PEAK.fetch_max(now, Ordering::Relaxed);
            } else {
                LIVE.fetch_sub(l.size() - new, Ordering::Relaxed);
            }
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Integers that break size arithmetic.
const EDGES: [u64; 10] = [
    0,
    1,
    0x7f,
    0xff,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    0x4000_0000_0000_0000,
    u64::MAX,
];
/// Numbers that break text parsers.
const WORDS: [&str; 11] = [
    "0",
    "-1",
    "4294967296",
    "18446744073709551615",
    "99999999999999999999999",
    "1e309",
    "nan",
    "-inf",
    "4000000000",
    "3.5",
    "",
];

/// One mutation of `seed`: 1–4 edits of bytes, words, lengths or whole chunks.
fn mutate(seed: &[u8], r: &mut Rng) -> Vec<u8> {
    let mut b = seed.to_vec();
    let pick = |r: &mut Rng, n: usize| (r.uniform() * n as f64) as usize % n.max(1);
    for _ in 0..1 + pick(r, 4) {
        let n = b.len().max(1);
        match pick(r, 9) {
            0 => {
                // Flip a bit.
                if !b.is_empty() {
                    let i = pick(r, n);
                    b[i] ^= 1 << pick(r, 8);
                }
            }
            1 => {
                // An edge integer over 1, 2, 4 or 8 bytes, either byte order.
                let w = [1, 2, 4, 8][pick(r, 4)];
                if b.len() >= w {
                    let i = pick(r, b.len() - w + 1);
                    let v = EDGES[pick(r, EDGES.len())];
                    let bytes = if pick(r, 2) == 0 {
                        v.to_le_bytes()
                    } else {
                        v.to_be_bytes()
                    };
                    b[i..i + w].copy_from_slice(&bytes[..w]);
                }
            }
            2 => {
                // Replace a run of digits with a nasty number.
                let digits: Vec<usize> = (0..b.len()).filter(|&i| b[i].is_ascii_digit()).collect();
                if !digits.is_empty() {
                    let s = digits[pick(r, digits.len())];
                    let mut e = s;
                    while e < b.len() && (b[e].is_ascii_digit() || b[e] == b'.') {
                        e += 1;
                    }
                    let w = WORDS[pick(r, WORDS.len())].as_bytes();
                    b.splice(s..e, w.iter().copied());
                }
            }
            3 => b.truncate(pick(r, n)),
            4 => {
                // Delete a range.
                let s = pick(r, n);
                let e = (s + 1 + pick(r, 64)).min(b.len());
                if s < e {
                    b.drain(s..e);
                }
            }
            5 => {
                // Insert random bytes.
                let at = pick(r, n + 1).min(b.len());
                let ins: Vec<u8> = (0..1 + pick(r, 16)).map(|_| pick(r, 256) as u8).collect();
                b.splice(at..at, ins);
            }
            6 => {
                // Duplicate a chunk somewhere else.
                if b.len() > 2 {
                    let s = pick(r, b.len() - 1);
                    let e = (s + 1 + pick(r, 256)).min(b.len());
                    let chunk = b[s..e].to_vec();
                    let at = pick(r, b.len());
                    b.splice(at..at, chunk);
                }
            }
            7 => {
                // A random byte.
                if !b.is_empty() {
                    let i = pick(r, n);
                    b[i] = pick(r, 256) as u8;
                }
            }
            _ => {
                // Swap two lines (text headers).
                let nl: Vec<usize> = (0..b.len()).filter(|&i| b[i] == b'\n').collect();
                if nl.len() > 2 {
                    let k = pick(r, nl.len() - 1);
                    let (s, m, e) = (
                        if k == 0 { 0 } else { nl[k - 1] + 1 },
                        nl[k] + 1,
                        nl[k + 1] + 1,
                    );
                    let mut line2 = b[m..e].to_vec();
                    line2.extend_from_slice(&b[s..m]);
                    b.splice(s..e, line2);
                }
            }
        }
    }
    b
}

/// What one decoder's run found.
struct Report {
    cases: usize,
    ok: usize,
    worst_ratio: f64,
    slowest: Duration,
}

/// Feeds `cases` mutations of each seed to `decode` and checks the promises. `limit(len)` is
/// the most live memory (bytes above what was live before the call) a `len`-byte input may
/// take.
fn fuzz(
    name: &str,
    seeds: &[Vec<u8>],
    cases: usize,
    scratch: &Path,
    limit: impl Fn(usize) -> usize,
    decode: impl Fn(&[u8]) -> bool,
) -> Report {
    // A stream per decoder, fixed by its name (and `GPCD_FUZZ_SEED`, for longer hunts).
    let extra: u64 = std::env::var("GPCD_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let start = 0x5eed ^ extra.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut r = Rng::new(
        name.bytes()
            .fold(start, |h, b| h.wrapping_mul(31) ^ u64::from(b)),
    );
    let mut rep = Report {
        cases: 0,
        ok: 0,
        worst_ratio: 0.0,
        slowest: Duration::ZERO,
    };
    for case in 0..cases {
        let input = mutate(&seeds[case % seeds.len()], &mut r);
        if std::env::var_os("GPCD_FUZZ_TRACE").is_some() {
            // An abort (which no catch stops) leaves the last input here.
            std::fs::write(scratch.join(format!("{name}-last.bin")), &input).unwrap();
        }
        let before = LIVE.load(Ordering::Relaxed);
        PEAK.store(before, Ordering::Relaxed);
        let t = Instant::now();
        let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decode(&input)));
        let took = t.elapsed();
        let used = PEAK.load(Ordering::Relaxed).saturating_sub(before);
        let keep = || {
            let p = scratch.join(format!("{name}-{case}.bin"));
            std::fs::write(&p, &input).unwrap();
            p
        };
        match out {
            Ok(ok) => rep.ok += usize::from(ok),
            Err(_) => panic!(
                "{name}: case {case} panicked; input kept at {}",
                keep().display()
            ),
        }
        assert!(
            used <= limit(input.len()),
            "{name}: case {case} took {used} bytes for a {}-byte input (limit {}); input kept at {}",
            input.len(),
            limit(input.len()),
            keep().display()
        );
        assert!(
            took < Duration::from_secs(10),
            "{name}: case {case} took {took:?} (a hang); input kept at {}",
            keep().display()
        );
        rep.worst_ratio = rep.worst_ratio.max(used as f64 / input.len().max(1) as f64);
        rep.slowest = rep.slowest.max(took);
        rep.cases += 1;
    }
    assert!(rep.cases == cases);
    rep
}

fn sample_cloud(n: usize) -> gpcd::geometry::PointCloud {
    let pts: Vec<[f32; 3]> = (0..n)
        .map(|i| {
            let t = i as f32 * 0.37;
            [t.cos(), t.sin(), 0.01 * i as f32]
        })
        .collect();
    gpcd::geometry::PointCloud::new(pts)
        .with_attribute(
            "intensity",
            gpcd::geometry::AttributeData::U16((0..n as u16).collect()),
        )
        .expect("one value per point")
}

/// An organised `binary_compressed` PCD of `xyz` (PCL's column-major layout), LZF-coded as
/// literal runs of at most 32 bytes (a valid stream any LZF decoder reads).
fn pcd_compressed(xyz: &[[f32; 3]]) -> Vec<u8> {
    let mut soa = Vec::new();
    for a in 0..3 {
        for q in xyz {
            soa.extend_from_slice(&q[a].to_le_bytes());
        }
    }
    let mut lzf = Vec::new();
    for run in soa.chunks(32) {
        lzf.push(run.len() as u8 - 1);
        lzf.extend_from_slice(run);
    }
    let n = xyz.len();
    let mut f = format!(
        "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {}\n\
HEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary_compressed\n",
        n / 2
    )
    .into_bytes();
    f.extend_from_slice(&(lzf.len() as u32).to_le_bytes());
    f.extend_from_slice(&(soa.len() as u32).to_le_bytes());
    f.extend_from_slice(&lzf);
    f
}

fn bytes_of(write: impl FnOnce(&mut Vec<u8>) -> std::io::Result<()>) -> Vec<u8> {
    let mut v = Vec::new();
    write(&mut v).unwrap();
    v
}

#[test]
fn every_decoder_survives_mutated_inputs() {
    let cases: usize = std::env::var("GPCD_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000);
    let scratch =
        std::env::temp_dir().join(format!("gpcd-fuzz-{}", gpcd::util::unique::random_suffix()));
    std::fs::create_dir_all(&scratch).unwrap();
    let p = Path::new("fuzz");
    let cloud = sample_cloud(24);
    let mesh = gpcd::geometry::TriMesh {
        vertices: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 1.0],
        ],
        faces: vec![[0, 1, 2], [1, 3, 2]],
    };
    use gpcd::io::{npy, obj, off, pcd, ply, xyz};
    // In-memory decoders: memory within 64 × the input plus 1 MiB.
    let small = |len: usize| 64 * len + (1 << 20);
    let mut table: Vec<(String, Report)> = Vec::new();
    let mut run = |name: &str, seeds: Vec<Vec<u8>>, decode: &dyn Fn(&[u8]) -> bool| {
        let rep = fuzz(name, &seeds, cases, &scratch, small, decode);
        table.push((name.to_string(), rep));
    };
    run("xyz", vec![bytes_of(|w| xyz::write(w, &cloud))], &|b| {
        xyz::parse(b, p).is_ok()
    });
    let ply_seeds: Vec<Vec<u8>> = [
        ply::PlyEncoding::Ascii,
        ply::PlyEncoding::BinaryLittleEndian,
        ply::PlyEncoding::BinaryBigEndian,
    ]
    .into_iter()
    .flat_map(|e| {
        [
            bytes_of(|w| ply::write_cloud_to(w, &cloud, e)),
            bytes_of(|w| ply::write_mesh_to(w, &mesh, e)),
        ]
    })
    .collect();
    run("ply", ply_seeds, &|b| {
        let c = ply::parse_cloud(b, p).is_ok();
        let m = ply::parse_mesh(b, p).is_ok();
        c || m
    });
    let mut pcd_seeds: Vec<Vec<u8>> = [pcd::PcdEncoding::Ascii, pcd::PcdEncoding::Binary]
        .into_iter()
        .map(|d| bytes_of(|w| pcd::write_cloud_to(w, &cloud, d)))
        .collect();
    pcd_seeds.push(pcd_compressed(&cloud.xyz));
    run("pcd", pcd_seeds, &|b| pcd::parse(b, p).is_ok());
    run("npy", vec![bytes_of(|w| npy::write(w, &cloud))], &|b| {
        npy::parse(b, p).is_ok()
    });
    run("off", vec![bytes_of(|w| off::write(w, &mesh))], &|b| {
        off::parse(b, p).is_ok()
    });
    run("obj", vec![bytes_of(|w| obj::write(w, &mesh))], &|b| {
        obj::parse(b, p).is_ok()
    });
    let frame = gpcd::io::frame::Frame::from_cloud(&cloud, 3, 1_700_000_000, "lidar").unwrap();
    run("native frame", vec![native::encode(&frame)], &|b| {
        let peek = native::declared_points(b);
        let full = native::decode(b);
        // The header peek never disagrees with a successful decode.
        if let (Ok(n), Ok(f)) = (&peek, &full) {
            assert_eq!(*n, f.height as u64 * f.width as u64);
        }
        full.is_ok()
    });
    run("ros2 cdr", vec![ros2::encode(&frame).unwrap()], &|b| {
        let peek = ros2::declared_points(b);
        let full = ros2::decode(b);
        if let (Ok(n), Ok(f)) = (&peek, &full) {
            assert_eq!(*n, f.height as u64 * f.width as u64);
        }
        full.is_ok()
    });
    run(
        "rmw_zenoh attachment",
        vec![
            ros2::Attachment {
                seq: 7,
                source_timestamp_ns: 1_700_000_000,
                gid: [3; 16],
            }
            .encode()
            .to_vec(),
        ],
        &|b| ros2::Attachment::decode(b).is_ok(),
    );
    let weights = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/gpcd-scan.safetensors"
    ))
    .unwrap();
    run("safetensors", vec![weights], &|b| {
        gpcd::model::weights::WeightFile::from_bytes(p, b).is_ok()
    });
    #[cfg(feature = "daemon")]
    {
        let shipped =
            std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/config/daemon.toml")).unwrap();
        run("daemon config", vec![shipped], &|b| {
            let text = String::from_utf8_lossy(b);
            gpcd::daemon::DaemonConfig::from_toml(&text, &[])
                .and_then(|c| c.validate().map(|_| c))
                .is_ok()
        });
    }
    #[cfg(feature = "las")]
    las_cases(cases, &scratch, &mut table);

    eprintln!("decoder               cases     ok   peak bytes per input byte   slowest");
    for (name, r) in &table {
        eprintln!(
            "{name:<20} {:>6} {:>6}   {:>25.1}   {:>7.1} ms",
            r.cases,
            r.ok,
            r.worst_ratio,
            r.slowest.as_secs_f64() * 1e3
        );
        // Mutations must leave some inputs valid and break others, or the run tested little.
        assert!(
            r.ok > 0 && r.ok < r.cases,
            "{name}: {} of {} decoded",
            r.ok,
            r.cases
        );
    }
    std::fs::remove_dir_all(&scratch).unwrap();
}

/// LAS and LAZ: header, VLRs, chunk table and records, through `clean_file` (which decodes
/// every record twice) with a memory budget; the output appears whole or not at all.
#[cfg(feature = "las")]
fn las_cases(cases: usize, scratch: &Path, table: &mut Vec<(String, Report)>) {
    use gpcd::las::synth::{SynthSpec, write_street_scan};
    let method =
        gpcd::model::registry::build(&gpcd::denoise::MethodSpec::named("laplacian")).unwrap();
    let budget = 24u64 << 20;
    let opts = gpcd::las::CleanOptions {
        memory_budget: budget,
        temp_dir: Some(scratch.to_path_buf()),
        ..Default::default()
    };
    for compress in [false, true] {
        // Point format 6 (LAS 1.4, layered LAZ) and 3 (LAS 1.2, LAZ items v2).
        let seeds: Vec<Vec<u8>> = [(6u8, 4u8), (3, 2)]
            .into_iter()
            .map(|(format, minor)| {
                let good = scratch.join(if compress { "seed.laz" } else { "seed.las" });
                write_street_scan(
                    &good,
                    &SynthSpec {
                        points: 300,
                        compress,
                        format,
                        minor,
                        ..SynthSpec::default()
                    },
                )
                .unwrap();
                std::fs::read(&good).unwrap()
            })
            .collect();
        let input = scratch.join(if compress { "in.laz" } else { "in.las" });
        let output = scratch.join("out.las");
        let name = if compress { "laz" } else { "las" };
        let rep = fuzz(
            name,
            &seeds,
            cases,
            scratch,
            |len| budget as usize + 64 * len + (4 << 20),
            |b| {
                std::fs::write(&input, b).unwrap();
                let _ = std::fs::remove_file(&output);
                let r = gpcd::las::clean_file(&input, &output, method.as_ref(), None, &opts);
                // Whole or nothing: a failed clean leaves no output.
                assert_eq!(output.exists(), r.is_ok(), "{r:?}");
                r.is_ok()
            },
        );
        table.push((name.to_string(), rep));
    }
}
