//! `gpcd clean --method beam --trajectory FILE`: points moved only along their own beams,
//! from a survey's trajectory interpolated at each point's GPS time.
//!
//! The synthetic survey: a scanner driving along +x at 10 m/s (y = 0, z = 1.5 m) scans a
//! wall facing it, with a 0.5 m step (y = 8 for x < 20, y = 8.5 beyond); every return has
//! Gaussian range noise along its beam (2 cm) and its GPS time. The trajectory file covers
//! only part of the drive, so the first points lie outside its span.

mod las_support;

use gpcd::las::format;
use std::path::Path;
use std::process::Command;

const SIGMA: f64 = 0.02;
const SPEED: f64 = 10.0;
/// The trajectory starts here (s): earlier points have no origin.
const TRAJ_START: f64 = 0.4;

fn sensor_at(t: f64) -> [f64; 3] {
    [SPEED * t, 0.0, 1.5]
}

fn wall_y(x: f64) -> f64 {
    if x < 20.0 { 8.0 } else { 8.5 }
}

struct Survey {
    /// Per point: GPS time, true position, origin.
    truth: Vec<(f64, [f64; 3], [f64; 3])>,
}

/// Writes the survey (LAS 1.4, `format`: 6 has GPS time, 0 has none) and its trajectory.
/// With `laser_offsets`, the returns at heights `[0.5 l, 0.5 (l + 1))` m are laser `l`'s (its
/// id in user data; the wall in bands, as a ring scanner's lasers lie on it), whose ranges
/// read `laser_offsets[l]` metres long.
fn write_survey(
    las_path: &Path,
    traj_path: &Path,
    format: u8,
    laser_offsets: Option<&[f64]>,
) -> Survey {
    let mut rng = gpcd::util::Rng::new(21);
    let mut b = las::Builder::from((1, 4));
    b.point_format = las::point::Format::new(format).unwrap();
    b.transforms = las::Vector {
        x: las::Transform {
            scale: 0.001,
            offset: 0.0,
        },
        y: las::Transform {
            scale: 0.001,
            offset: 0.0,
        },
        z: las::Transform {
            scale: 0.001,
            offset: 0.0,
        },
    };
    let mut w = las::Writer::from_path(las_path, b.into_header().unwrap()).unwrap();
    let mut truth = Vec::new();
    let n = 60_000;
    for i in 0..n {
        // Time-ordered like a real survey.
        let t = 4.0 * i as f64 / n as f64;
        let o = sensor_at(t);
        let x = o[0] + rng.range(-6.0, 6.0);
        let z = rng.range(0.0, 4.0);
        let q = [x, wall_y(x), z];
        let ray = [0, 1, 2].map(|a| q[a] - o[a]);
        let len = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
        let laser = laser_offsets.map_or(0, |l| ((z / 0.5) as usize).min(l.len() - 1));
        let e = SIGMA * rng.normal() + laser_offsets.map_or(0.0, |l| l[laser]);
        let p = [0, 1, 2].map(|a| q[a] + e * ray[a] / len);
        w.write_point(las::Point {
            x: p[0],
            y: p[1],
            z: p[2],
            gps_time: (format != 0).then_some(t),
            classification: las::point::Classification::Building,
            user_data: laser as u8,
            ..Default::default()
        })
        .unwrap();
        truth.push((t, q, o));
    }
    w.close().unwrap();
    // Trajectory: 20 Hz samples from TRAJ_START to the end, comma-separated with a header.
    let mut text = String::from("# time, x, y, z\ntime,x,y,z\n");
    let mut t = TRAJ_START;
    while t <= 4.0 + 1e-9 {
        let o = sensor_at(t);
        text.push_str(&format!("{t:.3},{:.4},{:.4},{:.4}\n", o[0], o[1], o[2]));
        t += 0.05;
    }
    std::fs::write(traj_path, text).unwrap();
    Survey { truth }
}

fn gpcd_clean(args: &[&std::ffi::OsStr]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .arg("clean")
        .args(args)
        .output()
        .unwrap()
}

/// `gpcd clean INPUT -o OUT --method beam --trajectory TRAJ` and `extra`.
fn beam_clean(
    input: &Path,
    out: &Path,
    traj: &Path,
    extra: &[&std::ffi::OsStr],
) -> std::process::Output {
    let mut args: Vec<&std::ffi::OsStr> = vec![
        input.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
        "--method".as_ref(),
        "beam".as_ref(),
        "--trajectory".as_ref(),
        traj.as_os_str(),
    ];
    args.extend_from_slice(extra);
    gpcd_clean(&args)
}

fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn beam_moves_points_only_along_their_beams_keeps_the_step_and_leaves_untimed_points() {
    let dir = las_support::scratch("las-trajectory");
    let (input, traj, out, json) = (
        dir.join("wall.las"),
        dir.join("traj.csv"),
        dir.join("out.las"),
        dir.join("summary.json"),
    );
    let survey = write_survey(&input, &traj, 6, None);
    let o = beam_clean(&input, &out, &traj, &["--json".as_ref(), json.as_os_str()]);
    assert!(o.status.success(), "{}", text(&o));
    let outside = survey.truth.iter().filter(|s| s.0 < TRAJ_START).count();
    assert!(
        text(&o).contains(&format!(
            "{outside} points' GPS time lies outside the trajectory"
        )),
        "{}",
        text(&o)
    );
    // Every byte but X/Y/Z kept.
    let diff = las_support::check_roundtrip(&input, &out, false);
    assert!(diff.moved > survey.truth.len() / 2, "moved {}", diff.moved);
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let s = &summary[0];
    assert_eq!(s["outside_trajectory"].as_u64(), Some(outside as u64));
    let sigma_max = s["noise_sigma"][2].as_f64().unwrap();
    assert!(
        sigma_max > 0.5 * SIGMA && sigma_max < 2.0 * SIGMA,
        "range noise estimate {sigma_max}"
    );
    let layout = gpcd::las::LasLayout::open(&out).unwrap();
    let (mut e_in, mut e_out, mut n) = (0.0, 0.0, 0usize);
    for (k, (a, b)) in diff.pairs.iter().enumerate() {
        let (t, q, o) = survey.truth[k];
        let pa = layout.absolute(format::xyz_raw(a));
        let pb = layout.absolute(format::xyz_raw(b));
        if t < TRAJ_START {
            assert_eq!(pa, pb, "point {k} at t {t} (before the trajectory) moved");
            continue;
        }
        let mv = [0, 1, 2].map(|i| pb[i] - pa[i]);
        let mlen = (mv[0] * mv[0] + mv[1] * mv[1] + mv[2] * mv[2]).sqrt();
        // The displacement bound (3 σ of the estimated range noise), plus quantisation.
        assert!(
            mlen <= 3.0 * sigma_max + 0.002,
            "point {k} moved {mlen} m, bound {}",
            3.0 * sigma_max
        );
        // Along the beam: the part of the move across the beam is only re-quantisation.
        let ray = [0, 1, 2].map(|i| pa[i] - o[i]);
        let rl = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
        let along = (0..3).map(|i| mv[i] * ray[i] / rl).sum::<f64>();
        let across = (mlen * mlen - along * along).max(0.0).sqrt();
        assert!(
            across < 0.0015,
            "point {k} moved {across} m across its beam"
        );
        // The step stays: every point remains by its own wall.
        assert!(
            (pb[1] - q[1]).abs() < 0.1,
            "point {k} near x {:.2} left its wall: y {:.3} for {}",
            q[0],
            pb[1],
            wall_y(q[0])
        );
        e_in += (pa[1] - q[1]).powi(2);
        e_out += (pb[1] - q[1]).powi(2);
        n += 1;
    }
    let ratio = (e_out / e_in).sqrt();
    assert!(n > 50_000, "{n} points checked");
    assert!(ratio < 0.5, "RMS to the wall {ratio} x the input's");
}

#[test]
fn trajectory_errors_are_clear() {
    let dir = las_support::scratch("las-trajectory-errors");
    let (with_time, traj) = (dir.join("wall6.las"), dir.join("traj.csv"));
    write_survey(&with_time, &traj, 6, None);
    let no_time = dir.join("wall0.las");
    write_survey(&no_time, &dir.join("unused.csv"), 0, None);
    let out = dir.join("out.las");
    let bad = dir.join("bad.txt");
    std::fs::write(&bad, "1 0 0 0\n2 1 1 1\n1.5 2 2 2\n").unwrap();
    let cases: [(&Path, &[&str], Option<&Path>, &str); 7] = [
        (
            &with_time,
            &["--method", "beam", "--laser-field", "ring"],
            Some(&traj),
            "no field \"ring\"; it has user_data, point_source_id, scanner_channel and no extra dimensions",
        ),
        (
            &with_time,
            &["--method", "beam", "--laser-field", "user_data"],
            None,
            "--trajectory",
        ),
        (
            &no_time,
            &["--method", "beam"],
            Some(&traj),
            "has no GPS time",
        ),
        (&with_time, &["--method", "beam"], Some(&bad), "line 3"),
        (
            &with_time,
            &["--method", "laplacian"],
            Some(&traj),
            "does not use beam origins",
        ),
        (&with_time, &["--method", "beam"], None, "--trajectory"),
        (
            &with_time,
            &["--method", "beam"],
            Some(&dir.join("missing.csv")),
            "missing.csv",
        ),
    ];
    for (input, method, tr, want) in cases {
        let mut args: Vec<&std::ffi::OsStr> =
            vec![input.as_os_str(), "-o".as_ref(), out.as_os_str()];
        args.extend(method.iter().map(|m| std::ffi::OsStr::new(*m)));
        if let Some(t) = tr {
            args.extend(["--trajectory".as_ref(), t.as_os_str()]);
        }
        let o = gpcd_clean(&args);
        assert!(!o.status.success(), "{method:?} {tr:?} succeeded");
        assert!(text(&o).contains(want), "{method:?} {tr:?}: {}", text(&o));
        assert!(!out.exists(), "no output on error");
    }
}

/// The range error of every output point along its true beam (m), for points inside the
/// trajectory.
fn range_errors(survey: &Survey, out: &Path, input: &Path) -> Vec<f64> {
    let diff = las_support::check_roundtrip(input, out, false);
    let layout = gpcd::las::LasLayout::open(out).unwrap();
    diff.pairs
        .iter()
        .enumerate()
        .filter(|(k, _)| survey.truth[*k].0 >= TRAJ_START)
        .map(|(k, (_, b))| {
            let (_, q, o) = survey.truth[k];
            let p = layout.absolute(format::xyz_raw(b));
            let r = |v: [f64; 3]| {
                ((v[0] - o[0]).powi(2) + (v[1] - o[1]).powi(2) + (v[2] - o[2]).powi(2)).sqrt()
            };
            r(p) - r(q)
        })
        .collect()
}

#[test]
fn a_laser_field_removes_each_lasers_range_offset() {
    let dir = las_support::scratch("las-trajectory-lasers");
    let (input, traj) = (dir.join("wall.las"), dir.join("traj.csv"));
    // Eight lasers, several centimetres off each (zero mean: a common offset is not
    // observable), against 2 cm of noise.
    let offsets = [0.08, -0.06, 0.03, -0.09, 0.05, 0.0, -0.04, 0.03];
    let survey = write_survey(&input, &traj, 6, Some(&offsets));
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt();
    let mut runs = Vec::new();
    for lasers in [false, true] {
        let out = dir.join(format!("out-{lasers}.las"));
        let field: &[&std::ffi::OsStr] = if lasers {
            &["--laser-field".as_ref(), "user_data".as_ref()]
        } else {
            &[]
        };
        let o = beam_clean(&input, &out, &traj, field);
        assert!(o.status.success(), "{}", text(&o));
        runs.push(rms(&range_errors(&survey, &out, &input)));
    }
    let noisy = (SIGMA * SIGMA + offsets.iter().map(|b| b * b).sum::<f64>() / 8.0).sqrt();
    // Without the field most of the offsets stay (a point's neighbours are mostly its own
    // laser's). With it a good part goes: the bands form a chain, each laser seen only by its
    // two neighbours at the band edges, which per-laser medians correct in part (measured
    // 0.050 → 0.034 m here).
    assert!(
        runs[0] > 0.6 * noisy,
        "without lasers: {} m of {noisy}",
        runs[0]
    );
    assert!(
        runs[1] < 0.75 * runs[0],
        "range RMS without lasers {} m, with {} m (input {noisy})",
        runs[0],
        runs[1]
    );
}
