//! Round trips through `gpcd::las::clean_file` on generated files (several point formats,
//! extra bytes, VLRs, EVLRs, LAS and LAZ) and on the real samples in ../shared: every
//! non-XYZ byte identical, VLRs/EVLRs kept, bounds right, noise classification right.

mod las_support;

use gpcd::denoise::laplacian::Laplacian;
use gpcd::las::synth::{ORIGIN, SynthSpec, write_street_scan};
use gpcd::las::{CleanOptions, clean_file};
use gpcd::util::paths::shared_or_skip;
use las_support::*;

fn spec(format: u8, minor: u8, extra: u16, compress: bool, evlrs: usize) -> SynthSpec {
    SynthSpec {
        points: 40_000,
        seed: format as u64 + 10 * minor as u64,
        minor,
        format,
        extra_bytes: extra,
        compress,
        vlrs: true,
        evlrs,
        ..SynthSpec::default()
    }
}

fn opts(budget_mib: u64) -> CleanOptions {
    CleanOptions {
        memory_budget: budget_mib << 20,
        ..CleanOptions::default()
    }
}

#[test]
fn generated_formats_roundtrip_every_other_byte() {
    let dir = scratch("las-rt");
    // (format, minor, extra bytes, LAZ in, LAZ out, EVLRs, displacement field)
    let cases = [
        (1, 2, 0, false, false, 0, false),
        (3, 2, 3, true, true, 0, false),
        (0, 2, 0, false, true, 0, true),
        (6, 4, 6, false, false, 2, false),
        (7, 4, 4, true, true, 1, true),
        (8, 4, 0, false, true, 2, false),
        (8, 4, 5, true, false, 1, true),
        (10, 4, 0, false, false, 1, false),
    ];
    for (fmt, minor, extra, laz_in, laz_out, evlrs, disp) in cases {
        let ein = if laz_in { "laz" } else { "las" };
        let eout = if laz_out { "laz" } else { "las" };
        let input = dir.join(format!("in-{fmt}-{minor}-{extra}.{ein}"));
        let output = dir.join(format!("out-{fmt}-{minor}-{extra}.{eout}"));
        write_street_scan(&input, &spec(fmt, minor, extra, laz_in, evlrs)).unwrap();
        let o = CleanOptions {
            displacement_field: disp,
            // Small budget: several tiles.
            ..opts(24)
        };
        let s = clean_file(&input, &output, &Laplacian::default(), None, &o).unwrap();
        assert_eq!(s.points_in, 40_000);
        assert_eq!(s.points_out, 40_000);
        assert!(s.tiles > 1, "{} tiles", s.tiles);
        let d = check_roundtrip(&input, &output, disp);
        assert!(
            d.moved > 15_000,
            "format {fmt}: only {} points moved",
            d.moved
        );
        assert_eq!(d.moved as u64, s.moved);
        assert!((d.max_move - s.max_displacement).abs() < 1e-9);
        assert_eq!(d.reclassified, 0);
        let mut lo = std::fs::read_dir(&dir).unwrap().filter_map(|e| e.ok());
        assert!(
            !lo.any(|e| e.file_name().to_string_lossy().starts_with('.')),
            "scratch left behind"
        );
    }
}

#[test]
fn small_budget_tiles_match_one_big_tile_away_from_tile_borders() {
    // The same file cleaned in one tile and in many tiles (with halos): points agree except
    // for the few whose engine patches differ; the displacement statistics agree closely.
    let dir = scratch("las-tiles");
    let input = dir.join("in.las");
    write_street_scan(
        &input,
        &SynthSpec {
            points: 60_000,
            ..spec(1, 2, 0, false, 0)
        },
    )
    .unwrap();
    let big = clean_file(
        &input,
        &dir.join("big.las"),
        &Laplacian::default(),
        None,
        &opts(1024),
    )
    .unwrap();
    let small = clean_file(
        &input,
        &dir.join("small.las"),
        &Laplacian::default(),
        None,
        &opts(24),
    )
    .unwrap();
    assert_eq!(big.tiles, 1);
    assert!(small.tiles >= 3, "{} tiles", small.tiles);
    assert!(small.halo_points > 0);
    let rel = (big.mean_displacement - small.mean_displacement).abs() / big.mean_displacement;
    assert!(
        rel < 0.05,
        "mean displacement {} vs {}",
        big.mean_displacement,
        small.mean_displacement
    );
    check_roundtrip(&input, &dir.join("small.las"), false);
}

#[test]
fn a_method_that_does_nothing_reproduces_the_file_exactly() {
    let dir = scratch("las-keep");
    for (fmt, minor, evlrs) in [(1u8, 2u8, 0usize), (6, 4, 2), (3, 3, 0)] {
        let input = dir.join(format!("in{fmt}.las"));
        let output = dir.join(format!("out{fmt}.las"));
        write_street_scan(&input, &spec(fmt, minor, 2, false, evlrs)).unwrap();
        let s = clean_file(&input, &output, &Keep, None, &opts(64)).unwrap();
        assert_eq!(s.moved, 0);
        let (a, b) = (
            std::fs::read(&input).unwrap(),
            std::fs::read(&output).unwrap(),
        );
        let first = a.iter().zip(&b).position(|(x, y)| x != y);
        assert!(
            a.len() == b.len() && first.is_none(),
            "format {fmt}: LAS in, LAS out, nothing moved: the bytes must be identical \
             (lengths {} / {}, first difference at byte {first:?})",
            a.len(),
            b.len()
        );
    }
}

/// A file that claims to be COPC is written back re-chunked in input order, so its COPC
/// records (info VLR, hierarchy EVLR) are left out and counted; everything else is kept, the
/// header's VLR/EVLR counts and offsets match what was written, and readers open it.
#[test]
fn copc_records_are_dropped_not_left_stale() {
    let dir = scratch("las-copc");
    for compress in [false, true] {
        let ext = if compress { "laz" } else { "las" };
        let input = dir.join(format!("copc-in.{ext}"));
        let output = dir.join(format!("copc-out.{ext}"));
        write_street_scan(
            &input,
            &SynthSpec {
                copc: true,
                ..spec(6, 4, 0, compress, 2)
            },
        )
        .unwrap();
        let before = gpcd::las::format::LasLayout::open(&input).unwrap();
        let is_copc = |u: String| u == gpcd::las::format::COPC_USER_ID;
        assert!(before.vlrs.iter().any(|v| is_copc(v.user_id())));
        assert!(before.evlrs.iter().any(|e| is_copc(e.user_id())));
        let s = clean_file(&input, &output, &Laplacian::default(), None, &opts(64)).unwrap();
        assert_eq!(s.dropped_copc, 2, "{ext}");
        let after = gpcd::las::format::LasLayout::open(&output).unwrap();
        assert!(!after.vlrs.iter().any(|v| is_copc(v.user_id())), "{ext}");
        assert!(!after.evlrs.iter().any(|e| is_copc(e.user_id())), "{ext}");
        // The other EVLRs survive byte for byte, in order.
        let kept: Vec<Vec<u8>> = evlr_bytes(&before)
            .into_iter()
            .zip(&before.evlrs)
            .filter(|(_, e)| !is_copc(e.user_id()))
            .map(|(b, _)| b)
            .collect();
        assert_eq!(evlr_bytes(&after), kept, "{ext}");
        assert_eq!(after.n_points, before.n_points);
        let (h, _) = records(&output);
        assert_eq!(h.number_of_points(), before.n_points);
    }
}

/// The same file with its GeoKeys saying metres, feet or degrees: lengths given in metres
/// (`--halo`) are converted to the file's unit, displacements are reported in metres, and a
/// metric length for a file in degrees is refused.
#[test]
fn metric_options_follow_the_files_units() {
    let dir = scratch("las-units");
    let metres = dir.join("metres.las");
    write_street_scan(&metres, &spec(1, 2, 0, false, 0)).unwrap();
    let bytes = std::fs::read(&metres).unwrap();
    let key = |code: u16| -> Vec<u8> {
        [3076u16, 0, 1, code]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect()
    };
    let at = bytes
        .windows(8)
        .position(|w| w == key(9001).as_slice())
        .expect("synthetic files carry ProjLinearUnitsGeoKey = metre");
    let relabel = |name: &str, patch: &[u8], off: usize| {
        let mut b = bytes.clone();
        b[off..off + patch.len()].copy_from_slice(patch);
        let p = dir.join(name);
        std::fs::write(&p, b).unwrap();
        p
    };
    let feet = relabel("feet.las", &key(9002), at);
    // GTModelTypeGeoKey (1024) = 2: geographic.
    let model_at = bytes
        .windows(8)
        .position(|w| w == [0u8, 4, 0, 0, 1, 0, 1, 0])
        .unwrap();
    let degrees = relabel("degrees.las", &[0, 4, 0, 0, 1, 0, 2, 0], model_at);
    let o = CleanOptions {
        halo: Some(3.0),
        ..opts(64)
    };
    let lap = Laplacian::default();
    let m = clean_file(&metres, &dir.join("m-out.las"), &lap, None, &o).unwrap();
    let f = clean_file(&feet, &dir.join("f-out.las"), &lap, None, &o).unwrap();
    assert_eq!(m.units.as_ref().unwrap().name, "metre");
    assert_eq!(f.units.as_ref().unwrap().name, "foot");
    assert!((m.halo_width - 3.0).abs() < 1e-9 && (f.halo_width - 3.0).abs() < 1e-9);
    // Laplacian smoothing is scale-free: the same integers move, reported in metres.
    let ratio = f.max_displacement / m.max_displacement;
    assert!(
        (ratio - 0.3048).abs() < 1e-3,
        "max {} ft-file vs {} m-file",
        f.max_displacement,
        m.max_displacement
    );
    let e = clean_file(&degrees, &dir.join("d-out.las"), &lap, None, &o).unwrap_err();
    assert!(e.to_string().contains("degrees"), "{e}");
    let d = clean_file(&degrees, &dir.join("d-out.las"), &lap, None, &opts(64)).unwrap();
    assert!(d.units.unwrap().geographic);
}

/// Smoothing never moves a point by more than `max_move_sigmas` × the tile's estimated noise:
/// Laplacian smoothing, which shrinks surfaces by far more than the noise, is cut to the bound
/// (and only with the bound lifted moves points further).
#[test]
fn displacements_are_bounded_by_the_local_noise() {
    let dir = scratch("las-bound");
    let input = dir.join("in.las");
    write_street_scan(&input, &spec(1, 2, 0, false, 0)).unwrap();
    let lap = Laplacian::default();
    let bounded = clean_file(&input, &dir.join("b.las"), &lap, None, &opts(64)).unwrap();
    let sigma = bounded
        .noise_sigma
        .expect("a tile moved, so its noise was estimated");
    // The synthetic scans have 1.5 cm range noise; a plane fit sees about that.
    assert!(sigma[1] > 0.005 && sigma[1] < 0.05, "{sigma:?}");
    // Quantisation (1 mm steps on each axis) may add up to √3 / 2 mm.
    let limit = gpcd::las::MAX_MOVE_SIGMAS * sigma[2] + 0.0009;
    assert!(
        bounded.max_displacement <= limit,
        "{} > {limit}",
        bounded.max_displacement
    );
    assert!(bounded.bounded > 0);
    let free = CleanOptions {
        max_move_sigmas: None,
        ..opts(64)
    };
    let unbounded = clean_file(&input, &dir.join("u.las"), &lap, None, &free).unwrap();
    assert!(
        unbounded.max_displacement > 2.0 * limit,
        "{}",
        unbounded.max_displacement
    );
    assert_eq!(unbounded.bounded, 0);
    assert!(unbounded.noise_sigma.is_none());
}

/// Points already classified as noise (and withheld ones) are left out by default: the
/// method never sees them (so they are nobody's neighbours), they are written back byte for
/// byte, and a file made only of them passes through untouched.
#[test]
fn points_already_classified_as_noise_are_left_out() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    struct Count(AtomicUsize, Laplacian);
    impl gpcd::denoise::Denoiser for Count {
        fn name(&self) -> &str {
            "count"
        }
        fn denoise_patch(
            &self,
            p: &mut gpcd::denoise::Patch<'_>,
            c: &gpcd::denoise::StepControl,
        ) -> gpcd::Result<gpcd::denoise::PatchReport> {
            self.0.fetch_add(p.n_owned, Ordering::Relaxed);
            self.1.denoise_patch(p, c)
        }
    }
    let dir = scratch("las-ignore");
    let input = dir.join("in.las");
    write_street_scan(&input, &spec(1, 2, 0, false, 0)).unwrap();
    // Mark every 10th point as class 7 and every 25th as class 18 (format 1: byte 15, low bits).
    let mut bytes = std::fs::read(&input).unwrap();
    let l = gpcd::las::format::LasLayout::open(&input).unwrap();
    let (start, rl) = (l.offset_to_points as usize, l.record_len as usize);
    let mut marked = 0;
    for i in 0..l.n_points as usize {
        let class = if i % 10 == 0 {
            7
        } else if i % 25 == 0 {
            18
        } else {
            continue;
        };
        let b = &mut bytes[start + i * rl + 15];
        *b = (*b & 0xE0) | class;
        marked += 1;
    }
    // Withheld points (bit 7) in the synthetic data count as ignored too.
    let withheld = (0..l.n_points as usize)
        .filter(|i| bytes[start + i * rl + 15] & 0x80 != 0 && i % 10 != 0 && i % 25 != 0)
        .count();
    let marked_input = dir.join("marked.las");
    std::fs::write(&marked_input, &bytes).unwrap();
    let m = Count(AtomicUsize::new(0), Laplacian::default());
    let out = dir.join("out.las");
    let s = clean_file(&marked_input, &out, &m, None, &opts(64)).unwrap();
    assert_eq!(s.ignored as usize, marked + withheld);
    assert_eq!(
        m.0.load(Ordering::Relaxed),
        l.n_points as usize - marked - withheld,
        "the method saw an ignored point"
    );
    let after = std::fs::read(&out).unwrap();
    let (mut same, mut moved) = (0, 0);
    for i in 0..l.n_points as usize {
        let (a, b) = (
            &bytes[start + i * rl..start + (i + 1) * rl],
            &after[start + i * rl..start + (i + 1) * rl],
        );
        let ignored = i % 10 == 0 || i % 25 == 0 || a[15] & 0x80 != 0;
        if ignored {
            assert_eq!(a, b, "ignored record {i} changed");
            same += 1;
        } else {
            moved += usize::from(a[..12] != b[..12]);
        }
    }
    assert_eq!(same, marked + withheld);
    assert!(moved > 1000, "{moved}");
    // Only ignored points: nothing to denoise, the file comes back identical.
    for i in 0..l.n_points as usize {
        let b = &mut bytes[start + i * rl + 15];
        *b = (*b & 0xE0) | 7;
    }
    std::fs::write(&marked_input, &bytes).unwrap();
    let m = Count(AtomicUsize::new(0), Laplacian::default());
    let s = clean_file(&marked_input, &out, &m, None, &opts(24)).unwrap();
    assert_eq!(s.ignored, l.n_points);
    assert_eq!(m.0.load(Ordering::Relaxed), 0);
    assert_eq!(std::fs::read(&out).unwrap(), bytes);
    // --ignore-class none: every point takes part.
    let all = CleanOptions {
        ignore: gpcd::las::Ignore::NONE,
        ..opts(64)
    };
    let m = Count(AtomicUsize::new(0), Laplacian::default());
    let s = clean_file(&marked_input, &out, &m, None, &all).unwrap();
    assert_eq!(
        (s.ignored, m.0.load(Ordering::Relaxed)),
        (0, l.n_points as usize)
    );
}

#[test]
fn denoising_reduces_noise_on_the_road() {
    // Road points (class 2) lie on z = 0 in the scene; their spread must shrink.
    let dir = scratch("las-road");
    let input = dir.join("in.laz");
    let output = dir.join("out.laz");
    write_street_scan(
        &input,
        &SynthSpec {
            points: 50_000,
            outlier_fraction: 0.0,
            ..spec(7, 4, 0, true, 0)
        },
    )
    .unwrap();
    clean_file(&input, &output, &Laplacian::default(), None, &opts(64)).unwrap();
    let rms = |p: &std::path::Path| {
        let mut r = las::Reader::from_path(p).unwrap();
        let pd = r.read_all().unwrap();
        let (mut s, mut n) = (0.0, 0usize);
        for ((z, y), c) in pd.z().zip(pd.y()).zip(pd.classification()) {
            if c == 2 && (y - ORIGIN[1]).abs() < 3.0 {
                s += (z - ORIGIN[2]).powi(2);
                n += 1;
            }
        }
        assert!(n > 1000);
        (s / n as f64).sqrt()
    };
    let (before, after) = (rms(&input), rms(&output));
    assert!(before > 0.01, "input noise {before}");
    assert!(after < 0.6 * before, "road rms {before} -> {after}");
}

#[test]
fn classify_noise_marks_outliers_as_class_7_and_keeps_them_in_place() {
    let dir = scratch("las-noise");
    for (fmt, minor) in [(1u8, 2u8), (3, 2), (6, 4), (8, 4)] {
        let input = dir.join(format!("in{fmt}.las"));
        let output = dir.join(format!("out{fmt}.laz"));
        write_street_scan(
            &input,
            &SynthSpec {
                points: 30_000,
                outlier_fraction: 0.01,
                ..spec(fmt, minor, 0, false, 0)
            },
        )
        .unwrap();
        let flagger = KnnOutlier { k: 8, factor: 6.0 };
        let o = CleanOptions {
            classify_noise: true,
            ..opts(64)
        };
        let s = clean_file(&input, &output, &Keep, Some(&flagger), &o).unwrap();
        let d = check_roundtrip(&input, &output, false);
        assert_eq!(d.moved, 0, "a flag-only run moves nothing");
        let changed: u64 = s.class_changes.iter().map(|c| c.2).sum();
        assert_eq!(changed as usize, d.reclassified);
        assert!(s.class_changes.iter().all(|c| c.1 == 7));
        // Injected outliers carry user data 255 in the synthetic scans.
        let ud = 17; // user data, formats 0–10
        let (mut tp, mut truth) = (0, 0);
        for (a, b) in &d.pairs {
            if a[ud] == 255 {
                truth += 1;
                tp += usize::from(gpcd::las::format::classification(fmt, b) == 7);
            }
        }
        assert!(truth > 200);
        let recall = tp as f64 / truth as f64;
        let precision = tp as f64 / d.reclassified.max(1) as f64;
        assert!(
            recall > 0.8 && precision > 0.5,
            "format {fmt}: recall {recall}, precision {precision}"
        );
    }
}

#[test]
fn shared_samples_roundtrip() {
    for name in ["autzen_trim.laz", "simple.las", "32-1-472-150-76.laz"] {
        let Some(input) = shared_or_skip(
            &format!("data/lidar-las/{name}"),
            "shared_samples_roundtrip",
        ) else {
            return;
        };
        let dir = scratch("las-samples");
        for (ext, disp) in [("las", false), ("laz", true)] {
            let output = dir.join(format!("{name}.out.{ext}"));
            let s = clean_file(
                &input,
                &output,
                &Laplacian::default(),
                None,
                &CleanOptions {
                    displacement_field: disp,
                    ..opts(32)
                },
            )
            .unwrap();
            let d = check_roundtrip(&input, &output, disp);
            assert_eq!(d.points as u64, s.points_in);
            assert!(
                d.moved * 2 > d.points,
                "{name}: {} of {} moved",
                d.moved,
                d.points
            );
        }
    }
}

/// Moves every point by +`dx` model units along x and records the patch scale seen.
struct ShiftX {
    dx: f32,
    scale_seen: std::sync::Mutex<Vec<f64>>,
    max_abs: std::sync::Mutex<f32>,
}

impl gpcd::denoise::Denoiser for ShiftX {
    fn name(&self) -> &str {
        "shift-x"
    }
    fn denoise_patch(
        &self,
        p: &mut gpcd::denoise::Patch<'_>,
        _c: &gpcd::denoise::StepControl,
    ) -> gpcd::Result<gpcd::denoise::PatchReport> {
        self.scale_seen.lock().unwrap().push(p.units_per_model_unit);
        let mut m = self.max_abs.lock().unwrap();
        for q in p.points.iter_mut() {
            *m = m.max(q[0].abs()).max(q[1].abs()).max(q[2].abs());
            q[0] += self.dx;
        }
        Ok(gpcd::denoise::PatchReport {
            steps_done: 1,
            steps_planned: 1,
        })
    }
}

#[test]
fn model_frame_maps_the_noise_scale_and_restores_survey_coordinates_exactly() {
    let dir = scratch("las-frame");
    let input = dir.join("in.las");
    write_street_scan(&input, &spec(6, 4, 0, false, 0)).unwrap();
    // Given noise 0.03 m, model noise 0.015 → 2 m per model unit; +0.5 unit = +1 m = +1000 raw.
    let shift = ShiftX {
        dx: 0.5,
        scale_seen: Default::default(),
        max_abs: Default::default(),
    };
    let o = CleanOptions {
        noise_scale: Some(0.03),
        frame: gpcd::las::ModelFrame::Model {
            noise_fraction: 0.015,
        },
        // The 1 m shift of every point is the point of this test: no displacement bound, and
        // the synthetic withheld points take part too.
        max_move_sigmas: None,
        ignore: gpcd::las::Ignore::NONE,
        ..opts(24)
    };
    let output = dir.join("out.las");
    let s = clean_file(&input, &output, &shift, None, &o).unwrap();
    assert!(s.tiles > 1);
    assert!(
        shift
            .scale_seen
            .lock()
            .unwrap()
            .iter()
            .all(|&u| (u - 2.0).abs() < 1e-12)
    );
    // Patches are centred: model coordinates stay small although the file sits at 512 km / 5403 km.
    assert!(*shift.max_abs.lock().unwrap() < 20.0);
    let d = check_roundtrip(&input, &output, false);
    for (a, b) in &d.pairs {
        let (xa, xb) = (gpcd::las::format::xyz_raw(a), gpcd::las::format::xyz_raw(b));
        assert_eq!([xb[0] - xa[0], xb[1] - xa[1], xb[2] - xa[2]], [1000, 0, 0]);
    }
    assert!((s.mean_displacement - 1.0).abs() < 1e-12);

    // Estimated noise scale: the median nearest-neighbour spacing, per tile.
    let shift = ShiftX {
        dx: 0.0,
        scale_seen: Default::default(),
        max_abs: Default::default(),
    };
    let o = CleanOptions {
        noise_scale: None,
        ..o
    };
    let s = clean_file(&input, &dir.join("out2.las"), &shift, None, &o).unwrap();
    let ns = s.noise_scale.unwrap();
    assert!(!s.noise_scale_given);
    assert!(ns[0] > 0.002 && ns[2] < 0.2, "spacing estimates {ns:?}");
    for &u in shift.scale_seen.lock().unwrap().iter() {
        assert!(u >= ns[0] / 0.015 - 1e-9 && u <= ns[2] / 0.015 + 1e-9);
    }
    assert_eq!(s.moved, 0, "a zero shift moves nothing, bit for bit");
}

#[test]
fn spacing_estimate_matches_a_regular_grid() {
    // Grid with 5 cm spacing: the nearest other point is 5 cm away everywhere.
    let pts: Vec<[f32; 3]> = (0..10_000)
        .map(|i| [(i % 100) as f32 * 0.05, (i / 100) as f32 * 0.05, 0.0])
        .collect();
    let s = gpcd::las::estimate_spacing(&pts, 500).unwrap();
    assert!((s - 0.05).abs() < 1e-6, "{s}");
    assert_eq!(gpcd::las::estimate_spacing(&[[1.0, 2.0, 3.0]], 10), None);
    assert_eq!(gpcd::las::estimate_spacing(&[[1.0, 2.0, 3.0]; 5], 10), None);
}

#[test]
fn las13_waveform_packet_record_follows_its_evlr() {
    // LAS 1.3, point format 4 (waveform fields) with an internal waveform data packet record:
    // an EVLR after the points that the header's waveform pointer (byte 227) addresses.
    let dir = scratch("las-wdp");
    let input = dir.join("wave.las");
    write_street_scan(
        &input,
        &SynthSpec {
            points: 6000,
            ..spec(4, 3, 0, false, 0)
        },
    )
    .unwrap();
    let mut bytes = std::fs::read(&input).unwrap();
    let at = bytes.len() as u64;
    let mut evlr = vec![0u8; 60];
    evlr[2..11].copy_from_slice(b"LASF_Spec");
    evlr[18..20].copy_from_slice(&65535u16.to_le_bytes());
    let payload: Vec<u8> = (0..5000u32).map(|i| (i * 7 % 251) as u8).collect();
    evlr[20..28].copy_from_slice(&(payload.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&evlr);
    bytes.extend_from_slice(&payload);
    bytes[227..235].copy_from_slice(&at.to_le_bytes());
    bytes[6] |= 2; // global encoding: waveform data internal
    std::fs::write(&input, &bytes).unwrap();

    for ext in ["las", "laz"] {
        let output = dir.join(format!("out.{ext}"));
        clean_file(&input, &output, &Laplacian::default(), None, &opts(64)).unwrap();
        check_roundtrip(&input, &output, false);
        let out = std::fs::read(&output).unwrap();
        let wp = u64::from_le_bytes(out[227..235].try_into().unwrap()) as usize;
        assert_eq!(
            &out[wp..wp + 60],
            &evlr[..],
            "{ext}: waveform pointer addresses the EVLR"
        );
        assert_eq!(&out[wp + 60..], &payload[..]);
        assert_eq!(out[6] & 2, 2, "global encoding kept");
    }
}

/// Raw point records of a LAS/LAZ file (decoded by the `las` crate), and its header.
fn raw_records(path: &std::path::Path) -> (las::Header, Vec<Vec<u8>>) {
    let mut r = las::Reader::from_path(path).unwrap();
    let pd = r.read_all().unwrap();
    let recs = pd
        .raw_bytes()
        .chunks_exact(pd.record_len())
        .map(<[u8]>::to_vec)
        .collect();
    (r.header().clone(), recs)
}

#[test]
fn remove_noise_leaves_out_noise_points_and_fixes_the_header_counts() {
    let dir = scratch("las-remove-noise");
    for (fmt, minor, laz) in [(1u8, 2u8, false), (6, 4, true)] {
        let input = dir.join(format!("in{fmt}.las"));
        write_street_scan(
            &input,
            &SynthSpec {
                points: 20_000,
                outlier_fraction: 0.01,
                ..spec(fmt, minor, 0, false, 0)
            },
        )
        .unwrap();
        let flagger = KnnOutlier { k: 8, factor: 6.0 };
        // Pass 1 marks outliers as class 7; pass 2 only removes what is class 7 now.
        let marked = dir.join(format!("marked{fmt}.las"));
        let classify = CleanOptions {
            classify_noise: true,
            ..opts(64)
        };
        let s1 = clean_file(&input, &marked, &Keep, Some(&flagger), &classify).unwrap();
        let ext = if laz { "laz" } else { "las" };
        let out = dir.join(format!("removed{fmt}.{ext}"));
        let remove = CleanOptions {
            remove_noise: true,
            ..opts(64)
        };
        let s2 = clean_file(&marked, &out, &Keep, None, &remove).unwrap();
        let (_, before) = raw_records(&marked);
        let (header, after) = raw_records(&out);
        let is_noise = |r: &Vec<u8>| matches!(gpcd::las::format::classification(fmt, r), 7 | 18);
        let kept: Vec<&Vec<u8>> = before.iter().filter(|r| !is_noise(r)).collect();
        assert!(s1.flagged > 100, "{} flagged", s1.flagged);
        assert_eq!(s2.removed as usize, before.len() - kept.len());
        assert!(s2.removed >= s1.flagged);
        assert_eq!(s2.points_out as usize, kept.len());
        // Every other point, byte for byte and in order; the header's counts follow.
        assert!(after.iter().eq(kept.iter().copied()), "format {fmt}");
        assert_eq!(header.number_of_points(), kept.len() as u64);
        let mut by_return = [0u64; 15];
        for r in &kept {
            let rn = gpcd::las::format::return_number(fmt, r) as usize;
            if (1..=15).contains(&rn) {
                by_return[rn - 1] += 1;
            }
        }
        assert!(
            by_return[5] > 0 || fmt < 6,
            "returns 6+ exist in format {fmt}"
        );
        // The raw header fields: the legacy ones (returns 1–5; the input fills them) and, in
        // LAS 1.4, the 64-bit ones (returns 1–15).
        let h = std::fs::read(&out).unwrap();
        let u32_at = |o: usize| u32::from_le_bytes(h[o..o + 4].try_into().unwrap()) as u64;
        let u64_at = |o: usize| u64::from_le_bytes(h[o..o + 8].try_into().unwrap());
        assert_eq!(u32_at(107), kept.len() as u64);
        for (k, &n) in by_return.iter().enumerate() {
            if k < 5 {
                assert_eq!(
                    u32_at(111 + 4 * k),
                    n,
                    "format {fmt}, legacy return {}",
                    k + 1
                );
            }
            if minor >= 4 {
                assert_eq!(u64_at(255 + 8 * k), n, "format {fmt}, return {}", k + 1);
            }
        }
        if minor >= 4 {
            assert_eq!(u64_at(247), kept.len() as u64);
        }
        // In one pass: flagged outliers go, nothing else.
        let once = dir.join(format!("once{fmt}.las"));
        let both = CleanOptions {
            classify_noise: true,
            remove_noise: true,
            ..opts(64)
        };
        let s3 = clean_file(&input, &once, &Keep, Some(&flagger), &both).unwrap();
        assert_eq!(s3.removed, s1.flagged);
        assert_eq!(raw_records(&once).1.len() as u64, 20_000 - s1.flagged);
    }
}

#[test]
fn classify_only_laz_recodes_the_class_layer_alone_and_matches_a_full_recompression() {
    use gpcd::denoise::classical::outlier::StatisticalOutliers;
    let dir = scratch("las-relabel");
    // (format, minor, extra bytes, COPC records): 130,000 points = three LAZ chunks.
    for (fmt, extra, copc) in [(6u8, 0u16, false), (7, 4, false), (8, 0, true)] {
        let input = dir.join(format!("in{fmt}.laz"));
        write_street_scan(
            &input,
            &SynthSpec {
                points: 130_000,
                outlier_fraction: 0.01,
                copc,
                ..spec(fmt, 4, extra, true, 1)
            },
        )
        .unwrap();
        let method = StatisticalOutliers::default();
        let run = |relabel: bool| {
            let output = dir.join(format!("out{fmt}-{relabel}.laz"));
            let o = CleanOptions {
                classify_noise: true,
                relabel_layers: relabel,
                ..opts(64)
            };
            let s = clean_file(&input, &output, &method, None, &o).unwrap();
            assert_eq!(s.laz_relabelled, relabel, "format {fmt}");
            (s, output)
        };
        let (relabelled, a) = run(true);
        let (full, b) = run(false);
        assert!(relabelled.flagged > 500, "{} flagged", relabelled.flagged);
        assert_eq!(relabelled.class_changes, full.class_changes);
        // The input's chunks are LASzip's default 50,000 points, the full recompression's
        // too: the two files are the same bytes.
        assert!(
            std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(),
            "format {fmt}: relabelled output differs from the full recompression"
        );
        if copc {
            // Its COPC records are left out (as for any clean), the rest as from any input.
            assert!(relabelled.dropped_copc > 0);
            continue;
        }
        let d = check_roundtrip(&input, &a, false);
        assert_eq!(d.moved, 0);
        let changed: u64 = relabelled.class_changes.iter().map(|c| c.2).sum();
        assert_eq!(changed as usize, d.reclassified);
    }
    // Not relabelled: point formats without layers, and methods that move points.
    let input = dir.join("in1.laz");
    write_street_scan(&input, &spec(1, 2, 0, true, 0)).unwrap();
    let o = CleanOptions {
        classify_noise: true,
        ..opts(64)
    };
    let out = dir.join("out1.laz");
    let s = clean_file(&input, &out, &StatisticalOutliers::default(), None, &o).unwrap();
    assert!(!s.laz_relabelled);
    let input = dir.join("in7.laz");
    let s = clean_file(&input, &out, &Laplacian::default(), None, &o).unwrap();
    assert!(!s.laz_relabelled && s.moved > 0);
}

/// `input` (LAZ, no EVLRs) written again with variable-size chunks of `sizes` points (the
/// last one takes the rest), as COPC and other writers store them.
fn rechunk_variable(input: &std::path::Path, output: &std::path::Path, sizes: &[usize]) {
    use gpcd::las::LasLayout;
    let layout = LasLayout::open(input).unwrap();
    assert!(layout.evlrs.is_empty());
    let (_, recs) = records(input);
    let extra = layout.extra_bytes();
    let vlr = laz::LazVlrBuilder::default()
        .with_point_format(layout.format, extra)
        .unwrap()
        .with_variable_chunk_size()
        .build();
    let mut data = Vec::new();
    vlr.write_to(&mut data).unwrap();
    let mut file = layout.header.clone();
    for v in &layout.vlrs {
        let mut bytes = v.bytes.clone();
        if v.user_id() == "laszip encoded" {
            // Same length: only the chunk size field differs.
            assert_eq!(bytes.len(), 54 + data.len());
            bytes[54..].copy_from_slice(&data);
        }
        file.extend_from_slice(&bytes);
    }
    file.extend_from_slice(&layout.vlr_padding);
    assert_eq!(file.len() as u64, layout.offset_to_points);
    let mut cursor = std::io::Cursor::new(file);
    cursor.set_position(layout.offset_to_points);
    let mut c = laz::LasZipCompressor::new(cursor, vlr).unwrap();
    let rl = layout.record_len as usize;
    let mut at = 0;
    for &s in sizes {
        let end = (at + s).min(recs.len() / rl);
        c.compress_many(&recs[at * rl..end * rl]).unwrap();
        c.finish_current_chunk().unwrap();
        at = end;
    }
    c.compress_many(&recs[at * rl..]).unwrap();
    c.done().unwrap();
    std::fs::write(output, c.into_inner().into_inner()).unwrap();
}

#[test]
fn classify_only_laz_with_variable_chunks_keeps_them() {
    use gpcd::denoise::classical::outlier::StatisticalOutliers;
    let dir = scratch("las-relabel-var");
    let fixed = dir.join("fixed.laz");
    write_street_scan(
        &fixed,
        &SynthSpec {
            points: 100_000,
            outlier_fraction: 0.01,
            ..spec(7, 4, 2, true, 0)
        },
    )
    .unwrap();
    let input = dir.join("variable.laz");
    rechunk_variable(&fixed, &input, &[7_000, 41_000, 1, 30_000]);
    let o = CleanOptions {
        classify_noise: true,
        ..opts(64)
    };
    let method = StatisticalOutliers::default();
    let a = dir.join("relabelled.laz");
    let s = clean_file(&input, &a, &method, None, &o).unwrap();
    assert!(s.laz_relabelled && s.flagged > 300);
    let b = dir.join("full.laz");
    let full = CleanOptions {
        relabel_layers: false,
        ..o.clone()
    };
    let t = clean_file(&input, &b, &method, None, &full).unwrap();
    assert!(!t.laz_relabelled);
    assert_eq!(s.class_changes, t.class_changes);
    // The same records; the relabelled file keeps the input's five variable chunks.
    assert!(records(&a).1 == records(&b).1);
    let d = check_roundtrip(&input, &a, false);
    let changed: u64 = s.class_changes.iter().map(|c| c.2).sum();
    assert_eq!((d.moved, d.reclassified), (0, changed as usize));
    let chunks = |p: &std::path::Path| {
        let l = gpcd::las::LasLayout::open(p).unwrap();
        let vlr = laz::LazVlr::from_buffer(l.laszip_vlr().unwrap()).unwrap();
        let mut f = std::fs::File::open(p).unwrap();
        use std::io::{Seek, SeekFrom};
        f.seek(SeekFrom::Start(l.offset_to_points)).unwrap();
        let t = laz::laszip::ChunkTable::read_from(&mut f, &vlr).unwrap();
        (
            vlr.uses_variable_size_chunks(),
            t.as_ref().iter().map(|e| e.point_count).collect::<Vec<_>>(),
        )
    };
    assert_eq!(
        chunks(&input),
        (true, vec![7_000, 41_000, 1, 30_000, 21_999])
    );
    assert_eq!(chunks(&a), chunks(&input));
    assert!(!chunks(&b).0);
}
