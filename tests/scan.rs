//! gpcd-scan on sensor frames: beats bilateral on a held-out simulated frame, keeps depth
//! edges, bounds every displacement on adversarial frames, keeps count, order, beams, NaN
//! entries and every non-xyz byte.

use gpcd::denoise::{Engine, EngineConfig, MethodSpec, StepControl};
use gpcd::geometry::{GridLayout, Point3};
use gpcd::model::registry;
use gpcd::model::scan::ScanDenoiser;
use gpcd::util::rng::Rng;

fn scan_method(params: &[(&str, &str)]) -> ScanDenoiser {
    let mut spec = MethodSpec::named("gpcd-scan");
    for (k, v) in params {
        spec.params.push((k.to_string(), v.to_string()));
    }
    ScanDenoiser::from_spec(&spec).expect("the embedded gpcd-scan model loads")
}

/// A 16-ring, 900-column sweep seen from the origin, with the true range of each beam from
/// `surface(elevation, azimuth)` and Gaussian range noise σ.
fn ring_sweep(
    sigma: f64,
    seed: u64,
    surface: impl Fn(f64, f64) -> f64,
) -> (Vec<Point3>, Vec<f64>, Vec<u32>) {
    let mut rng = Rng::new(seed);
    let (mut pts, mut truth, mut rings) = (Vec::new(), Vec::new(), Vec::new());
    for r in 0..16u32 {
        let el = (-15.0 + 2.0 * r as f64).to_radians();
        for c in 0..900u32 {
            let az = -std::f64::consts::PI + (c as f64 + 0.5) * std::f64::consts::TAU / 900.0;
            let t = surface(el, az);
            let m = t + sigma * rng.normal();
            let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
            pts.push([(m * d[0]) as f32, (m * d[1]) as f32, (m * d[2]) as f32]);
            truth.push(t);
            rings.push(r);
        }
    }
    (pts, truth, rings)
}

fn range(p: Point3) -> f64 {
    ((p[0] as f64).powi(2) + (p[1] as f64).powi(2) + (p[2] as f64).powi(2)).sqrt()
}

#[test]
fn the_scan_model_beats_bilateral_on_a_held_out_frame() {
    // Held-out seed (< 1000): never trained on. An HDL-64E street frame, σ = 3 cm plus the
    // preset's per-laser bias; a Kinect frame of the objects scene (organised, NaN holes). (VLP-16 and HDL-32E frames
    // improve less, see BENCHMARKS.md.)
    let cases = [
        gpcd::bench::scan::ScanCase {
            scene: "street".into(),
            sensor: "hdl64".into(),
            sigma_m: 0.03,
            seed: 11,
            frame: 0,
        },
        gpcd::bench::scan::ScanCase {
            scene: "objects".into(),
            sensor: "kinect".into(),
            sigma_m: 0.01,
            seed: 11,
            frame: 0,
        },
    ];
    let methods = [
        MethodSpec::named("bilateral"),
        MethodSpec::named("gpcd-scan"),
    ];
    let rows = gpcd::bench::scan::run(&cases, &methods, |_| {}).unwrap();
    for case in cases {
        let get = |m: &str| {
            rows.iter()
                .find(|r| r.case == case.label() && r.method == m)
                .unwrap()
                .rms_surface_mm
        };
        let (noisy, bilateral, scan) = (get("noisy"), get("bilateral"), get("gpcd-scan"));
        println!(
            "{}: noisy {noisy:.2} mm, bilateral {bilateral:.2} mm, gpcd-scan {scan:.2} mm",
            case.label()
        );
        assert!(
            scan < 0.75 * bilateral,
            "{}: gpcd-scan {scan} vs bilateral {bilateral}",
            case.label()
        );
        assert!(
            scan < 0.7 * noisy,
            "{}: gpcd-scan {scan} vs noisy {noisy}",
            case.label()
        );
    }
}

#[test]
fn depth_cameras_run_as_images_without_the_row_bias_and_sweeps_as_sweeps() {
    use gpcd::model::scan::FrameClass;
    // Held-out seed 11: a ToF image of the objects scene and a VLP-16 sweep.
    let run = |scene: &str, sensor: &str, params: &[(&str, &str)]| {
        let case = gpcd::bench::scan::ScanCase {
            scene: scene.into(),
            sensor: sensor.into(),
            sigma_m: 0.01,
            seed: 11,
            frame: 0,
        };
        let f = gpcd::bench::scan::simulate_case(&case).unwrap();
        let grid = f.grid.as_ref().unwrap();
        let keep: Vec<usize> = (0..f.scan.len())
            .filter(|&i| f.scan.noisy[i][0].is_finite() && f.scan.clean[i][0].is_finite())
            .collect();
        let mut pts: Vec<Point3> = keep.iter().map(|&i| f.scan.noisy[i]).collect();
        let pos: Vec<_> = keep.iter().map(|&i| grid.pos[i]).collect();
        let m = scan_method(params);
        let rep = m
            .denoise_frame(&mut pts, Some(&pos), &StepControl::UNLIMITED)
            .unwrap();
        let ss: f64 = keep
            .iter()
            .zip(&pts)
            .map(|(&i, p)| (range(*p) - range(f.scan.clean[i])).powi(2))
            .sum();
        (rep, (ss / keep.len() as f64).sqrt())
    };
    let (sweep, _) = run("street", "vlp16", &[]);
    assert_eq!(sweep.class, FrameClass::Sweep);
    let (image, plain) = run("objects", "tof", &[]);
    assert_eq!(image.class, FrameClass::Image);
    assert_eq!(image.steps as usize, gpcd::model::scan::IMAGE_STEPS);
    // Calibrating a camera's rows as if they were lasers adds error (no per-row offsets).
    let (_, rowed) = run("objects", "tof", &[("image_bias_rounds", "3")]);
    println!("ToF RMS range error: default {plain:.5} m, with the row bias {rowed:.5} m");
    assert!(
        plain < 0.95 * rowed,
        "no row bias {plain} vs row bias {rowed}"
    );
}

#[test]
fn a_step_keeps_its_step() {
    // Two surfaces 3 m apart in range, meeting at azimuth 0 and ±π: no output point may end
    // up between them (averaging across the edge would pull edge points by metres).
    let sigma = 0.01;
    let (pts, truth, rings) = ring_sweep(sigma, 5, |_, az| if az < 0.0 { 5.0 } else { 8.0 });
    let grid = GridLayout::from_rings(&pts, &rings, [0.0; 3]).unwrap();
    let m = scan_method(&[]);
    let out = Engine::run_grid(&m, &pts, Some(&grid.pos), &EngineConfig::default()).unwrap();
    let (mut in_ss, mut out_ss, mut worst) = (0.0, 0.0, 0.0f64);
    for i in 0..pts.len() {
        let e_in = range(pts[i]) - truth[i];
        let e_out = range(out.points[i]) - truth[i];
        in_ss += e_in * e_in;
        out_ss += e_out * e_out;
        worst = worst.max(e_out.abs());
    }
    let n = pts.len() as f64;
    println!(
        "step: RMS {:.4} -> {:.4} m, worst {worst:.4} m",
        (in_ss / n).sqrt(),
        (out_ss / n).sqrt()
    );
    assert!(
        worst < 6.0 * sigma,
        "a point left its surface: {worst} m from it"
    );
    assert!(out_ss < 0.6 * in_ss, "noise not reduced on the two planes");
}

/// Checks the invariants of a run: count and order, NaN bits, zero-range points, moves only
/// along the beam and within `bias_bound + bound·σ_max`.
fn check_bounded(name: &str, m: &ScanDenoiser, input: &[Point3], grid: Option<&GridLayout>) {
    let mut out: Vec<Point3> = input.iter().copied().filter(|p| p[0].is_finite()).collect();
    let finite_in = out.clone();
    let g: Option<Vec<_>> = grid.map(|g| {
        (0..input.len())
            .filter(|&i| input[i][0].is_finite())
            .map(|i| g.pos[i])
            .collect()
    });
    let rep = m
        .denoise_frame(&mut out, g.as_deref(), &StepControl::UNLIMITED)
        .unwrap();
    let sigma_max = rep
        .noise
        .as_ref()
        .map(|n| n.knots.iter().map(|k| k.1).fold(0.0f32, f32::max))
        .unwrap_or(0.0) as f64;
    let limit = m.bias_bound as f64 + m.bound as f64 * sigma_max + 1e-4;
    assert_eq!(out.len(), finite_in.len());
    for (a, b) in finite_in.iter().zip(&out) {
        let d = range(*a) - range(*b);
        let moved = ((a[0] - b[0]) as f64)
            .hypot((a[1] - b[1]) as f64)
            .hypot((a[2] - b[2]) as f64);
        assert!(moved <= limit, "{name}: moved {moved} > bound {limit}");
        if range(*a) == 0.0 {
            assert_eq!(a, b, "{name}: a zero-range return moved");
            continue;
        }
        // Along the beam: the move equals the range change.
        assert!(
            (moved - d.abs()).abs() < 1e-4 * range(*a).max(1.0),
            "{name}: moved off the beam"
        );
    }
    // Through the engine: NaN entries keep their bits, count and order stay.
    let e = Engine::run_grid(m, input, grid.map(|g| &g.pos[..]), &EngineConfig::default()).unwrap();
    assert_eq!(e.points.len(), input.len());
    for (a, b) in input.iter().zip(&e.points) {
        if !a[0].is_finite() {
            assert_eq!(
                a.map(f32::to_bits),
                b.map(f32::to_bits),
                "{name}: a NaN entry changed"
            );
        }
    }
}

#[test]
fn displacement_bound_holds_on_adversarial_frames() {
    let m = scan_method(&[]);
    let mut rng = Rng::new(9);
    // Spikes: every 7th return 5 m off its surface.
    let (mut spiky, _, rings) = ring_sweep(0.02, 1, |_, az| 10.0 + 2.0 * az.sin());
    for (i, p) in spiky.iter_mut().enumerate() {
        if i % 7 == 0 {
            let r = range(*p);
            let s = ((r + if i % 14 == 0 { 5.0 } else { -5.0 }) / r) as f32;
            *p = [p[0] * s, p[1] * s, p[2] * s];
        }
    }
    let g = GridLayout::from_rings(&spiky, &rings, [0.0; 3]).unwrap();
    check_bounded("spikes", &m, &spiky, Some(&g));
    // A lying ring field (every point claims ring 0) and zero-range returns.
    let (mut lying, _, _) = ring_sweep(0.02, 2, |el, _| 3.0 + el);
    for p in lying.iter_mut().step_by(11) {
        *p = [0.0; 3];
    }
    let zeros = vec![0u32; lying.len()];
    let g = GridLayout::from_rings(&lying, &zeros, [0.0; 3]).unwrap();
    check_bounded("lying rings + zero range", &m, &lying, Some(&g));
    // Uniform random points (no surface, k-NN neighbourhoods), duplicates included.
    let mut blob: Vec<Point3> = (0..4000)
        .map(|_| {
            [
                rng.range(-5.0, 5.0) as f32,
                rng.range(-5.0, 5.0) as f32,
                rng.range(-5.0, 5.0) as f32,
            ]
        })
        .collect();
    let dup = blob[..500].to_vec();
    blob.extend(dup);
    check_bounded("random blob", &m, &blob, None);
    // An organised depth image with NaN holes and a depth edge.
    let (w, h) = (64u32, 48u32);
    let mut img = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if (x * 7 + y * 3) % 13 == 0 {
                img.push([f32::NAN; 3]);
                continue;
            }
            let z = if x < 32 { 1.5 } else { 3.0 } + 0.005 * rng.normal();
            let (u, v) = ((x as f64 - 32.0) / 60.0, (y as f64 - 24.0) / 60.0);
            img.push([z as f32, (u * z) as f32, (v * z) as f32]);
        }
    }
    let g = GridLayout::organised(&img, w);
    check_bounded("organised image with NaN", &m, &img, Some(&g));
}

#[test]
fn simulator_frames_keep_every_non_xyz_byte_and_the_default_model_needs_no_shared_folder() {
    // The registry builds gpcd-scan from the embedded weights (no file, no ../shared).
    let d = registry::build(&MethodSpec::named("gpcd-scan")).unwrap();
    assert!(d.uses_grid());
    let case = gpcd::bench::scan::simulate_case(&gpcd::bench::scan::ScanCase {
        scene: "street".into(),
        sensor: "vlp16".into(),
        sigma_m: 0.01,
        seed: 21,
        frame: 0,
    })
    .unwrap();
    let mut f = replay_data_gen::frame::scan_to_frame(&case.scan);
    let xyz = f.xyz().unwrap();
    let grid = f.scan_grid(&xyz).unwrap().expect("a ring field");
    let out = Engine::run_grid(&*d, &xyz, Some(&grid.pos), &EngineConfig::default()).unwrap();
    let before = f.clone();
    f.set_xyz(&out.points).unwrap();
    let moved = out.points.iter().zip(&xyz).filter(|(a, b)| a != b).count();
    assert!(
        moved > xyz.len() / 2,
        "only {moved} of {} points moved",
        xyz.len()
    );
    let step = f.point_step as usize;
    for i in 0..f.len() {
        // x, y, z are bytes 0..12 of the simulator's 48-byte record; the rest is untouched.
        assert_eq!(
            before.data[i * step + 12..(i + 1) * step],
            f.data[i * step + 12..(i + 1) * step],
            "record {i}"
        );
    }
}

#[test]
fn bench_scan_measures_unorganised_depth_clouds_with_and_without_the_uninet_pass() {
    // A held-out ToF frame as an unorganised cloud (NaN pixels removed, no grid): gpcd-scan
    // runs its k-NN class, where `uninet=cloud` adds the tangential pass.
    let case = gpcd::bench::scan::ScanCase {
        scene: "objects".into(),
        sensor: "tof".into(),
        sigma_m: 0.01,
        seed: 11,
        frame: 0,
    };
    let methods = MethodSpec::parse_list("gpcd-scan,gpcd-scan:uninet=cloud").unwrap();
    let opt = gpcd::bench::scan::RunOptions {
        unorganised: true,
        shape: true,
    };
    let rows =
        gpcd::bench::scan::run_with(std::slice::from_ref(&case), &methods, opt, |_| {}).unwrap();
    assert_eq!(rows.len(), 3);
    for r in &rows {
        assert!(
            r.uniformity.is_finite() && r.uniformity > 0.0 && r.chamfer_mm2 > 0.0,
            "{r:?}"
        );
    }
    let (noisy, scan, uni) = (&rows[0], &rows[1], &rows[2]);
    assert!(scan.rms_surface_mm < 0.6 * noisy.rms_surface_mm, "{scan:?}");
    // The pass moves points along the surface: their distance to it stays (within 3 %),
    // their distance to their own beam's true point grows.
    assert!(
        (uni.rms_surface_mm - scan.rms_surface_mm).abs() < 0.03 * scan.rms_surface_mm,
        "{uni:?} vs {scan:?}"
    );
    assert!(uni.rms_true_mm > scan.rms_true_mm, "{uni:?} vs {scan:?}");
    assert_eq!(uni.points, scan.points);
}

#[test]
fn mixed_returns_in_a_step_are_flagged_and_left_where_they_are() {
    // The step of `a_step_keeps_its_step` (5 m for azimuth < 0, 8 m from 0 to π), with the
    // first column past each edge a mixed return: the range averaged over a footprint
    // four fifths on its own surface and one fifth on the other, as the simulator makes
    // them (7.4 m at azimuth 0, 5.6 m at −π).
    let sigma = 0.01;
    let (mut pts, truth, rings) = ring_sweep(sigma, 6, |_, az| if az < 0.0 { 5.0 } else { 8.0 });
    let mut injected = Vec::new();
    for i in 0..pts.len() {
        let col = i % 900;
        let mixed = match col {
            450 => 0.8 * 8.0 + 0.2 * 5.0,
            0 => 0.8 * 5.0 + 0.2 * 8.0,
            _ => continue,
        };
        let s = (mixed / range(pts[i])) as f32;
        pts[i] = pts[i].map(|c| c * s);
        injected.push(i);
    }
    // The sweep's own cells (ring, column), as a driver's organised cloud gives them.
    let grid = GridLayout {
        pos: (0..pts.len())
            .map(|i| gpcd::geometry::GridPos {
                row: rings[i],
                col: (i % 900) as u32,
            })
            .collect(),
        rows: 16,
        cols: 900,
        wrap_cols: true,
    };
    let out = Engine::run_grid(
        &scan_method(&[("mixed_sweeps", "true")]),
        &pts,
        Some(&grid.pos),
        &EngineConfig::default(),
    )
    .unwrap();
    let flagged: Vec<usize> = (0..pts.len()).filter(|&i| out.flags[i]).collect();
    assert_eq!(flagged, injected, "flags are not the mixed returns");
    for &i in &injected {
        assert_eq!(
            out.points[i].map(f32::to_bits),
            pts[i].map(f32::to_bits),
            "flagged point {i} moved"
        );
    }
    // Every other point stays on its own surface: nothing crosses the edge or joins the
    // mixed returns in the gap.
    let worst = (0..pts.len())
        .filter(|i| !out.flags[*i])
        .map(|i| (range(out.points[i]) - truth[i]).abs())
        .fold(0.0f64, f64::max);
    assert!(
        worst < 6.0 * sigma,
        "a surface point is {worst} m off its surface"
    );
    // Switched off: no flags, and the mixed returns move like any point (within the bound).
    let off = Engine::run_grid(
        &scan_method(&[("mixed_sigmas", "0")]),
        &pts,
        Some(&grid.pos),
        &EngineConfig::default(),
    )
    .unwrap();
    assert!(!off.flags.contains(&true));
    assert!(injected.iter().any(|&i| off.points[i] != pts[i]));
}

#[test]
fn a_simulated_frame_without_mixed_pixels_gets_almost_no_flags() {
    // Held-out frames (seed 21) of presets without mixed pixels: every flag is false, and
    // fewer than 0.5 % of the points get one.
    for sensor in ["vlp16", "hdl64"] {
        let case = gpcd::bench::scan::simulate_case(&gpcd::bench::scan::ScanCase {
            scene: "street".into(),
            sensor: sensor.into(),
            sigma_m: 0.01,
            seed: 21,
            frame: 0,
        })
        .unwrap();
        let grid = case.scan.grid().expect("a ring grid");
        let out = Engine::run_grid(
            &scan_method(&[("mixed_sweeps", "true")]),
            &case.scan.noisy,
            Some(&grid.pos),
            &EngineConfig::default(),
        )
        .unwrap();
        let n = out.flags.iter().filter(|&&f| f).count();
        println!("{sensor}: {n} of {} flagged", out.flags.len());
        assert!(
            n * 200 < out.flags.len(),
            "{sensor}: {n} of {} points flagged without mixed pixels",
            out.flags.len()
        );
    }
}
