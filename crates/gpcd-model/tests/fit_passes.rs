//! `gpcd-fit`'s schedule: its tangential UniNet runs as its weights file says it was trained
//! to, and no further step runs after a step that moved the points little.

use gpcd_core::geometry::Point3;
use gpcd_core::noise::{NoiseKind, add_noise};
use gpcd_denoise::{Engine, EngineConfig, MethodSpec};
use gpcd_model::fit::FitDenoiser;
use gpcd_model::scan::uniform::{BOUND, STEP, TangentialUniNet};
use gpcd_model::uninet::{UniNet, UniNetConfig};
use std::collections::BTreeMap;

fn spec(text: &str) -> MethodSpec {
    MethodSpec::parse(text).unwrap()
}

#[test]
fn a_uninet_file_says_how_its_passes_run_and_parameters_override_it() {
    let dir = std::env::temp_dir().join(format!("gpcd-fit-passes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("u.safetensors");
    let meta: BTreeMap<String, String> = [("passes", "5"), ("step", "1.5"), ("bound", "0.25")]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    UniNet::init(UniNetConfig::default(), 3)
        .unwrap()
        .save(&path, &meta)
        .unwrap();
    let w = path.display().to_string();
    let from_file = TangentialUniNet::from_spec(&spec("gpcd-fit"), &w, 2).unwrap();
    assert_eq!(
        (from_file.passes, from_file.step, from_file.bound),
        (5, 1.5, 0.25)
    );
    let given = TangentialUniNet::from_spec(
        &spec("gpcd-fit:uninet_passes=1,uninet_bound=0.5,uninet_step=0.5"),
        &w,
        2,
    )
    .unwrap();
    assert_eq!((given.passes, given.step, given.bound), (1, 0.5, 0.5));
    // A file that does not say (the UniNet trained on PSR's steps): the caller's defaults.
    let psr = TangentialUniNet::from_spec(&spec("gpcd-fit"), "embedded:uninet-psr.safetensors", 2)
        .unwrap();
    assert_eq!((psr.passes, psr.step, psr.bound), (2, STEP, BOUND));
    // The shipped default of gpcd-fit is the UniNet trained on its own steps.
    let fit = FitDenoiser::from_spec(&spec("gpcd-fit")).unwrap();
    let u = fit.uniform.expect("uninet=on by default");
    assert_eq!((u.passes, u.bound), (4, 0.75));
    std::fs::remove_dir_all(&dir).ok();
}

/// A Fibonacci sphere of radius 1 (a clean cloud whose spacing is even).
fn sphere(n: usize) -> Vec<Point3> {
    let ga = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    let mut pts: Vec<Point3> = (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let r = (1.0 - z * z).sqrt();
            let t = ga * i as f32;
            [r * t.cos(), r * t.sin(), z]
        })
        .collect();
    // Spiral order is a pattern the coarse subsample must not see; shuffle it away.
    let mut rng = gpcd_core::util::Rng::new(9);
    rng.shuffle(&mut pts);
    pts
}

#[test]
fn no_further_step_runs_after_a_step_that_moved_little() {
    let steps_run = |points: &[Point3], method: &str| -> (u32, u32) {
        let m = FitDenoiser::from_spec(&spec(method)).unwrap();
        let out = Engine::run(&m, points, &EngineConfig::default()).unwrap();
        (out.report.steps_min, out.report.steps_max)
    };
    let clean = sphere(6000);
    // Spacing ≈ 0.046: σ 0.3 % of the radius is a fifteenth of it, σ 5 % about one. (The
    // first step moves them 0.04 and 0.43 local spacings on average.)
    let mut quiet = clean.clone();
    add_noise(&mut quiet, NoiseKind::Gaussian, 0.003, 1);
    let mut loud = clean.clone();
    add_noise(&mut loud, NoiseKind::Gaussian, 0.05, 2);
    assert_eq!(steps_run(&quiet, "gpcd-fit"), (1, 1));
    // Without the rule: the trainer's `default_steps` (the shipped file's metadata: 2 for run
    // u, 3 for run r), whatever the noise.
    let shipped = gpcd_model::shipped::default_file("gpcd-fit.safetensors").unwrap();
    let (_, meta) = gpcd_model::weights::WeightFile::open(&shipped)
        .unwrap()
        .into_parts()
        .unwrap();
    let default_steps: u32 = meta["default_steps"].parse().unwrap();
    assert!(default_steps > 1, "default_steps {default_steps}");
    assert_eq!(
        steps_run(&quiet, "gpcd-fit:stop_below=0"),
        (default_steps, default_steps)
    );
    // With it the loud sphere runs until a step moves less than 0.2 spacings and either a
    // tenth of the step before or 0.05 spacings (for runs r and u, shipped 2026-12-25, its
    // second; run q's was its third); the ratio alone runs all four.
    assert_eq!(steps_run(&loud, "gpcd-fit"), (2, 2));
    assert_eq!(steps_run(&loud, "gpcd-fit:stop_floor=0"), (4, 4));
    // The survey rule (0.3, 0.35) stops it after its second step too.
    assert_eq!(
        steps_run(&loud, "gpcd-fit:stop_below=0.3,stop_ratio=0.35"),
        (2, 2)
    );
    assert!(FitDenoiser::from_spec(&spec("gpcd-fit:stop_below=-1")).is_err());
    assert!(FitDenoiser::from_spec(&spec("gpcd-fit:stop_below=nan")).is_err());
}

#[test]
fn a_later_step_stops_the_run_only_when_its_move_also_shrank_fast() {
    let rule = |method: &str| FitDenoiser::from_spec(&spec(method)).unwrap();
    let default = rule("gpcd-fit");
    // The first step: its move alone decides.
    assert!(default.stops_after(0.15, None));
    assert!(!default.stops_after(0.45, None));
    // A dense cloud at thick noise halves its moves step by step and goes on; so does one
    // that shrinks them fourfold (the survey rule stops that one); a field that has converged
    // shrinks them more than tenfold and stops.
    assert!(!default.stops_after(0.27, Some(0.58)));
    assert!(!default.stops_after(0.116, Some(0.46)));
    assert!(rule("gpcd-fit:stop_below=0.3,stop_ratio=0.35").stops_after(0.116, Some(0.46)));
    assert!(default.stops_after(0.03, Some(0.46)));
    // A later step of a few hundredths of a spacing stops the run even where its move shrank
    // less than tenfold (`stop_floor`); without the floor the ratio alone decides.
    assert!(default.stops_after(0.03, Some(0.2)));
    assert!(!rule("gpcd-fit:stop_floor=0").stops_after(0.03, Some(0.2)));
    assert!(!default.stops_after(0.06, Some(0.2)));
    assert!(FitDenoiser::from_spec(&spec("gpcd-fit:stop_floor=-1")).is_err());
    assert!(!default.stops_after(0.31, Some(2.0)));
    // `stop_ratio=0` is the rule before the ratio: the move alone.
    assert!(rule("gpcd-fit:stop_ratio=0").stops_after(0.17, Some(0.58)));
    assert!(!rule("gpcd-fit:stop_below=0").stops_after(0.0, Some(1.0)));
    assert!(FitDenoiser::from_spec(&spec("gpcd-fit:stop_ratio=-1")).is_err());
    assert!(FitDenoiser::from_spec(&spec("gpcd-fit:stop_ratio=nan")).is_err());
}

/// A model without pooled features: the shipped survey weights (run k, 62 features per
/// point; `gpcd clean`'s gpcd-fit).
fn unpooled_fit() -> String {
    let path = gpcd_model::shipped::default_file(gpcd_model::shipped::GPCD_FIT_SURVEY.name);
    path.unwrap().display().to_string()
}

/// A file's `pool`, `pool_hop2` and `pool_hop3` must match its width: pooling it does not read,
/// unparsable or out-of-range scales and hops are a clear error naming them.
#[test]
fn a_fit_file_whose_pooling_scales_lie_is_refused() {
    let dir = std::env::temp_dir().join(format!("gpcd-fit-pool-lie-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let unpooled = unpooled_fit();
    let (tensors, meta) = gpcd_model::weights::WeightFile::open(std::path::Path::new(&unpooled))
        .unwrap()
        .into_parts()
        .unwrap();
    let mut params = gpcd_model::params::ParamSet::new();
    for (name, t) in tensors {
        params.add(&name, &t.shape, t.data, false).unwrap();
    }
    for (pool, hops, says) in [
        ("16", [None, None], "pooling scales [16]"),
        ("16,x", [None, None], "pool"),
        ("0", [None, None], "pooling scales"),
        ("16", [Some("16"), None], "second hop over 16"),
        ("16", [Some("64"), None], "further pooling hops"),
        ("16", [Some("-1"), None], "pool_hop2"),
        ("16", [Some("16"), Some("16")], "third hop over 16"),
        ("16", [None, Some("16")], "without a second hop"),
        ("16", [Some("16"), Some("x")], "pool_hop3"),
    ] {
        let mut lying = meta.clone();
        lying.insert("pool".into(), pool.into());
        for (key, h) in ["pool_hop2", "pool_hop3"].into_iter().zip(hops) {
            if let Some(h) = h {
                lying.insert(key.into(), h.into());
            }
        }
        let path = dir.join("lying.safetensors");
        params.save(&path, &lying).unwrap();
        let e = FitDenoiser::from_spec(&spec(&format!("gpcd-fit:weights={}", path.display())))
            .err()
            .expect("a lying pool key")
            .to_string();
        assert!(e.contains(says), "{pool} {hops:?}: {e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_tiles_last_step_moves_its_owned_points_as_a_full_step_and_skips_the_halo() {
    use gpcd_denoise::{Denoiser, Patch, StepControl};
    let mut noisy = sphere(6000);
    add_noise(&mut noisy, NoiseKind::Gaussian, 0.05, 4);
    let owned = 4000;
    let unpooled = unpooled_fit();
    // One tile of `cloud`: its first `owned` points owned, the rest its halo.
    let run_on = |cloud: &[Point3], method: &str| -> Vec<Point3> {
        let m = FitDenoiser::from_spec(&spec(method)).unwrap();
        let mut pts = cloud.to_vec();
        let mut flags = vec![false; pts.len()];
        let mut patch = Patch::new(&mut pts, owned, &mut flags);
        m.denoise_patch(&mut patch, &StepControl::UNLIMITED)
            .unwrap();
        pts
    };
    let run = |method: &str| run_on(&noisy, method);
    // What every step on every point gives (the reference the halo skip must not change).
    let full = |method: &str, steps: usize| -> Vec<Point3> {
        let m = FitDenoiser::from_spec(&spec(method)).unwrap();
        let mut pts = noisy.clone();
        let mut buf = gpcd_model::fit::StepBuffers::default();
        for s in 0..steps {
            m.step(s, &mut pts, &noisy, &mut buf);
        }
        pts
    };
    let survey = "uninet=off,stop_below=0.3,stop_ratio=0.35";
    // A model without pooled features, two steps: the first moves the halo too (the second
    // step reads it), the last does not.
    let plain = format!("gpcd-fit:weights={unpooled},uninet=off");
    assert!(!FitDenoiser::from_spec(&spec(&plain)).unwrap().net.pooled());
    let two = run(&format!("{plain},stop_below=0,steps=2"));
    let full_two = full(&plain, 2);
    assert_eq!(
        &two[..owned],
        &full_two[..owned],
        "owned points after two steps"
    );
    assert_eq!(
        &two[owned..],
        &full(&plain, 1)[owned..],
        "halo after two steps: moved once"
    );
    let one = run(&format!("{plain},steps=1"));
    assert_eq!(
        &one[..owned],
        &full(&plain, 1)[..owned],
        "owned points after one step"
    );
    assert_eq!(
        &one[owned..],
        &noisy[owned..],
        "halo after one step: not moved"
    );
    // The UniNet pass reads the halo: every step moves it.
    let with_pass = run(&format!("gpcd-fit:weights={unpooled},steps=1"));
    assert_ne!(
        &with_pass[owned..],
        &noisy[owned..],
        "halo with the UniNet pass"
    );
    // The shipped model pools its neighbours' features: one table holds owned and halo points,
    // so its owned points move exactly as in a step over the whole cloud, halo neighbours
    // included, and the halo moves with every step.
    assert!(
        FitDenoiser::from_spec(&spec("gpcd-fit"))
            .unwrap()
            .net
            .pooled()
    );
    let pooled = run(&format!("gpcd-fit:{survey}"));
    let steps = (1..=4)
        .find(|&k| pooled[..owned] == full("gpcd-fit:uninet=off", k)[..owned])
        .expect("the owned points after some whole-cloud steps");
    assert_eq!(
        &pooled[owned..],
        &full("gpcd-fit:uninet=off", steps)[owned..]
    );
    // `pool_halo=off` (surveys): the owned points alone, so those whose pooling reaches halo
    // points move differently from a whole-cloud step, the others exactly as in it, and the
    // last step skips the halo. Here the halo is the sphere's top cap (the points sorted by
    // height), so many owned points lie beyond the reach of the pooling (for the shipped run
    // r its 63 nearest; with a second hop, also their 63 nearest).
    let pooling = FitDenoiser::from_spec(&spec("gpcd-fit"))
        .unwrap()
        .net
        .pool
        .clone();
    let widest = *pooling.scales.last().unwrap();
    let mut capped = noisy.clone();
    capped.sort_by(|a, b| a[2].total_cmp(&b[2]));
    let alone_spec = "gpcd-fit:uninet=off,steps=1,pool_halo=off";
    let alone = run_on(&capped, alone_spec);
    assert_eq!(
        &alone[owned..],
        &capped[owned..],
        "pool_halo=off: halo not moved"
    );
    let mut whole = capped.clone();
    FitDenoiser::from_spec(&spec("gpcd-fit:uninet=off"))
        .unwrap()
        .step(
            0,
            &mut whole,
            &capped,
            &mut gpcd_model::fit::StepBuffers::default(),
        );
    let nb = gpcd_model::fit::features::neighbourhoods(&capped);
    // Within one hop of the halo, then within each further hop's reach of such a point.
    let reaches = |i: usize, k: usize, hit: &dyn Fn(usize) -> bool| {
        nb.fine.row(i)[..=k].iter().any(|&j| hit(j as usize))
    };
    let mut reached: Vec<bool> = (0..capped.len())
        .map(|i| reaches(i, widest, &|j| j >= owned))
        .collect();
    for &k in &pooling.hops {
        reached = (0..capped.len())
            .map(|i| reached[i] || reaches(i, k, &|j| reached[j]))
            .collect();
    }
    let (near, far): (Vec<usize>, Vec<usize>) = (0..owned).partition(|&i| reached[i]);
    assert!(
        near.len() > 100 && far.len() > owned / 2,
        "{} near, {} far",
        near.len(),
        far.len()
    );
    let differ = near.iter().filter(|&&i| alone[i] != whole[i]).count();
    assert!(
        differ > near.len() / 2,
        "{differ} of {} near the halo differ",
        near.len()
    );
    assert!(
        far.iter().all(|&i| alone[i] == whole[i]),
        "points beyond the halo's reach"
    );
    // The random halo of the runs above: nearly every owned point is beside it.
    let random = run(alone_spec);
    let whole_random = full("gpcd-fit:uninet=off", 1);
    let differ = (0..owned).filter(|&i| random[i] != whole_random[i]).count();
    assert!(differ > owned / 2, "{differ} owned points differ");
}

#[test]
fn thin_noise_takes_fewer_uninet_passes() {
    let fit = |method: &str| FitDenoiser::from_spec(&spec(method)).unwrap();
    let low = |method: &str| fit(method).uniform_low.map(|u| u.passes);
    assert_eq!(low("gpcd-fit"), Some(2));
    // An explicit pass count holds for every run unless the low one is given too.
    assert_eq!(low("gpcd-fit:uninet_passes=3"), Some(3));
    assert_eq!(low("gpcd-fit:uninet_passes=3,uninet_passes_low=1"), Some(1));
    assert_eq!(low("gpcd-fit:uninet=off"), None);
    assert!(FitDenoiser::from_spec(&spec("gpcd-fit:uninet_passes_low=9")).is_err());
    for bad in ["gpcd-fit:uninet=maybe", "gpcd-fit:pool_halo=1"] {
        let e = FitDenoiser::from_spec(&spec(bad))
            .err()
            .expect(bad)
            .to_string();
        assert!(e.contains("on or off"), "{bad}: {e}");
    }
    let run = |points: &[Point3], method: &str| -> Vec<Point3> {
        Engine::run(&fit(method), points, &EngineConfig::default())
            .unwrap()
            .points
    };
    let clean = sphere(6000);
    // The quiet sphere stops after its first step (test above): two passes, not four.
    let mut quiet = clean.clone();
    add_noise(&mut quiet, NoiseKind::Gaussian, 0.003, 1);
    let default = run(&quiet, "gpcd-fit");
    assert_eq!(default, run(&quiet, "gpcd-fit:uninet_passes=2"));
    let four = run(&quiet, "gpcd-fit:uninet_passes_low=4");
    assert_ne!(default, four);
    // Only below `uninet_low_below` spacings (its first step moves it about 0.04).
    assert_eq!(four, run(&quiet, "gpcd-fit:uninet_low_below=0.01"));
    assert!(FitDenoiser::from_spec(&spec("gpcd-fit:uninet_low_below=-1")).is_err());
    // The loud one runs two steps: the file's four passes, the low count unused.
    let mut loud = clean;
    add_noise(&mut loud, NoiseKind::Gaussian, 0.05, 2);
    let default = run(&loud, "gpcd-fit");
    assert_eq!(default, run(&loud, "gpcd-fit:uninet_passes_low=1"));
    assert_ne!(default, run(&loud, "gpcd-fit:uninet_passes=2"));
}

#[test]
fn draws_average_each_steps_move_over_coarse_subsamples() {
    use gpcd_model::fit::StepBuffers;
    let mut noisy = sphere(12_000);
    add_noise(&mut noisy, NoiseKind::Gaussian, 0.03, 5);
    let moves = |method: &str| -> Vec<[f32; 3]> {
        let m = FitDenoiser::from_spec(&spec(method)).unwrap();
        let mut out = Vec::new();
        m.moves(
            0,
            &noisy,
            &noisy,
            0..noisy.len(),
            &mut StepBuffers::default(),
            &mut out,
        );
        out
    };
    let one = moves("gpcd-fit:coarse_draws=1");
    let two = moves("gpcd-fit:coarse_draws=2");
    assert_eq!(
        FitDenoiser::from_spec(&spec("gpcd-fit"))
            .unwrap()
            .coarse_draws,
        4
    );
    // Draw 1 alone is not a parameter, so recover it: two = (one + d1) / 2, and draw 1's
    // move must be a move of the same size as draw 0's, not a different field.
    let (mut differ, mut size0, mut size1) = (0usize, 0.0f64, 0.0f64);
    for (a, b) in one.iter().zip(&two) {
        let d1: Vec<f64> = (0..3).map(|k| 2.0 * b[k] as f64 - a[k] as f64).collect();
        size0 += (0..3).map(|k| (a[k] as f64).powi(2)).sum::<f64>().sqrt();
        size1 += d1.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (0..3).any(|k| (a[k] - b[k]).abs() > 1e-6) {
            differ += 1;
        }
    }
    assert!(
        differ > one.len() / 2,
        "{differ} of {} moves changed",
        one.len()
    );
    assert!(
        (size1 / size0 - 1.0).abs() < 0.1,
        "mean move draw 0 {size0}, draw 1 {size1}"
    );
    for bad in [
        "gpcd-fit:coarse_draws=0",
        "gpcd-fit:coarse_draws=17",
        "gpcd-fit:coarse_draws=x",
    ] {
        assert!(FitDenoiser::from_spec(&spec(bad)).is_err(), "{bad}");
    }
}
