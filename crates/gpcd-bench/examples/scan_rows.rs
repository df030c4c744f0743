//! Where the scan method's range error sits: per-row (per-laser) offsets vs the rest, and
//! how well its mixed-pixel flags find the simulator's mixed returns.
//!
//! `cargo run --release -p gpcd-bench --example scan_rows -- SCENE:SENSOR SIGMA SEEDS METHOD…`
//! (e.g. `street:vlp16 0.03 2001,2003 gpcd-scan`; use training-split seeds ≥ 2000 for
//! tuning). Prints, per method, the RMS range error to the same beam's true point, the RMS
//! of the per-row mean errors (what a per-laser bias leaves), the RMS after removing each
//! row's mean, the share of the squared error from points off by more than 3 σ, and the RMS
//! range error of the mixed pixels alone (returns averaged across a depth edge; sensors with
//! `mixed_pixels`, e.g. `hdl64-extras`, or any radial preset named `PRESET+mixed`) with
//! their count. Then, per method, its flags against the simulator's `return_type == 1`
//! (mixed): flagged points, precision, recall, recall of the *floating* mixed returns (range
//! more than 10 σ off the truth: the ones floating in a gap, not merely labelled), the RMS range
//! error and RMS distance to the true surface of the unflagged points (what a consumer that
//! drops flagged points, `flagged = "nan"`, sees), and the largest displacement of an
//! unflagged point (mm) and of a flagged one (0: flagged points keep their input).
use gpcd_bench::scan::{CaseFrame, ScanCase, measure, simulate_case};
use gpcd_denoise::engine::{Engine, EngineConfig};
use replay_data_gen::sim::{RETURN_GHOST, RETURN_MIXED};

fn norm(p: &[f32; 3]) -> f64 {
    p.iter().map(|&c| (c as f64).powi(2)).sum::<f64>().sqrt()
}

fn dist(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    (0..3)
        .map(|k| ((a[k] - b[k]) as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Per-method sums over the seeds.
#[derive(Default)]
struct Acc {
    ss: f64,
    n: usize,
    between: f64,
    within: f64,
    tail: f64,
    mixed_ss: f64,
    mixed_n: usize,
    flagged: usize,
    hits: usize,
    floating: usize,
    floating_hits: usize,
    kept_ss: f64,
    kept_n: usize,
    surface_ss: f64,
    surface_n: usize,
    max_kept_move: f64,
    max_flagged_move: f64,
}

impl Acc {
    /// Adds one frame's output (`out`, `flags`) of a method.
    fn add(
        &mut self,
        f: &CaseFrame,
        out: &[[f32; 3]],
        flags: &[bool],
        sigma: f64,
        verbose: Option<&str>,
    ) {
        let grid = f.grid.as_ref();
        let rows = grid.map_or(1, |g| g.rows as usize);
        let mut per_row = vec![(0.0f64, 0.0f64, 0usize); rows];
        let s = &f.scan;
        for (i, (p, t)) in out.iter().zip(&s.clean).enumerate() {
            if !p.iter().chain(t).all(|c| c.is_finite()) || s.return_type[i] == RETURN_GHOST {
                continue;
            }
            let e = norm(p) - norm(t);
            let row = grid.map_or(0, |g| g.pos[i].row as usize).min(rows - 1);
            per_row[row].0 += e;
            per_row[row].1 += e * e;
            per_row[row].2 += 1;
            self.ss += e * e;
            self.n += 1;
            if e.abs() > 3.0 * sigma {
                self.tail += e * e;
            }
            let mixed = s.return_type[i] == RETURN_MIXED;
            let moved = dist(p, &s.noisy[i]);
            if mixed {
                self.mixed_ss += e * e;
                self.mixed_n += 1;
                let input_err = norm(&s.noisy[i]) - norm(t);
                if input_err.abs() > 10.0 * sigma {
                    self.floating += 1;
                    self.floating_hits += usize::from(flags[i]);
                }
            }
            if flags[i] {
                self.flagged += 1;
                self.hits += usize::from(mixed);
                self.max_flagged_move = self.max_flagged_move.max(moved);
            } else {
                self.kept_ss += e * e;
                self.kept_n += 1;
                self.max_kept_move = self.max_kept_move.max(moved);
            }
        }
        // Flagged points as a `flagged = "nan"` consumer gets them.
        let kept: Vec<[f32; 3]> = out
            .iter()
            .zip(flags)
            .map(|(p, &fl)| if fl { [f32::NAN; 3] } else { *p })
            .collect();
        let (k, rms_surface, ..) = measure(f, &kept);
        self.surface_ss += rms_surface * rms_surface * k as f64;
        self.surface_n += k;
        if let Some(m) = verbose {
            let line: Vec<String> = per_row
                .iter()
                .map(|&(s, _, k)| format!("{:.0}", 1e3 * s / k.max(1) as f64))
                .collect();
            println!("{m} row means mm: {}", line.join(" "));
        }
        for (s, s2, k) in per_row {
            if k > 0 {
                let mean = s / k as f64;
                self.between += mean * mean * k as f64;
                self.within += s2 - mean * mean * k as f64;
            }
        }
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 4 {
        return Err("usage: SCENE:SENSOR SIGMA SEEDS METHOD…".into());
    }
    let (scene, sensor) = args[0].split_once(':').ok_or("expected SCENE:SENSOR")?;
    let sigma: f64 = args[1].parse()?;
    let seeds: Vec<u64> = args[2]
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let mut methods = vec!["noisy".to_string()];
    methods.extend(args[3..].iter().cloned());
    let denoisers = methods[1..]
        .iter()
        .map(|m| gpcd_model::registry::build(&gpcd_denoise::spec::MethodSpec::parse(m)?))
        .collect::<Result<Vec<_>, _>>()?;
    let mut acc: Vec<Acc> = methods.iter().map(|_| Acc::default()).collect();
    let verbose = std::env::var_os("SCAN_ROWS_VERBOSE").is_some();
    for &seed in &seeds {
        let case = ScanCase {
            scene: scene.into(),
            sensor: sensor.into(),
            sigma_m: sigma,
            seed,
            frame: 0,
        };
        let f = simulate_case(&case)?;
        let grid = f.grid.as_ref();
        for (k, m) in methods.iter().enumerate() {
            let (out, flags) = if k == 0 {
                (f.scan.noisy.clone(), vec![false; f.scan.len()])
            } else {
                let o = Engine::run_grid(
                    &*denoisers[k - 1],
                    &f.scan.noisy,
                    grid.map(|g| g.pos.as_slice()),
                    &EngineConfig::default(),
                )?;
                (o.points, o.flags)
            };
            let tag = format!("{m} seed {seed}");
            acc[k].add(&f, &out, &flags, sigma, verbose.then_some(tag.as_str()));
        }
    }
    println!(
        "| method | RMS range err mm | row-mean RMS mm | within-row RMS mm | share > 3σ | mixed pixels: RMS mm (count) |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    let r = |v: f64, n: usize| 1e3 * (v / n.max(1) as f64).sqrt();
    for (m, a) in methods.iter().zip(&acc) {
        println!(
            "| {m} | {:.2} | {:.2} | {:.2} | {:.3} | {:.1} ({}) |",
            r(a.ss, a.n),
            r(a.between, a.n),
            r(a.within, a.n),
            a.tail / a.ss.max(1e-30),
            r(a.mixed_ss, a.mixed_n),
            a.mixed_n,
        );
    }
    println!();
    println!(
        "| method | flagged | precision | recall | recall, floating (count) | unflagged: RMS range err mm | unflagged: RMS to surface mm | max move mm: unflagged / flagged |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for (m, a) in methods.iter().zip(&acc) {
        println!(
            "| {m} | {} | {:.3} | {:.3} | {:.3} ({}) | {:.2} | {:.2} | {:.1} / {:.1} |",
            a.flagged,
            a.hits as f64 / a.flagged.max(1) as f64,
            a.hits as f64 / a.mixed_n.max(1) as f64,
            a.floating_hits as f64 / a.floating.max(1) as f64,
            a.floating,
            r(a.kept_ss, a.kept_n),
            r(a.surface_ss * 1e-6, a.surface_n),
            1e3 * a.max_kept_move,
            1e3 * a.max_flagged_move,
        );
    }
    Ok(())
}
