//! Method names → denoisers. The CLI (`--method`), the daemon config and the benches all
//! build methods here, so adding a method is one entry in [`build`] and [`METHODS`].

use crate::protocol::{CloudMethod, EngineMethod, Protocol};
use gpcd_core::error::{Error, Result};
use gpcd_denoise::Denoiser;
pub use gpcd_denoise::MethodSpec;
use gpcd_denoise::classical::{
    BeamSmooth, Bilateral, Jet, RadiusOutliers, Resample, StatisticalOutliers,
};
use gpcd_denoise::laplacian::Laplacian;

/// Every method name [`build`] knows, with a one-line description.
pub const METHODS: &[(&str, &str)] = &[
    (
        "laplacian",
        "Laplacian smoothing towards the k-NN centroid (k=10, lambda=0.5, iterations=3)",
    ),
    (
        "bilateral",
        "bilateral filter along PCA normals (k=20, sigma_d=, sigma_n= [cloud units; auto from spacing], iterations=3)",
    ),
    (
        "beam",
        "beam-aware smoothing for surveys with a trajectory (gpcd clean --trajectory): each point moves only along its own beam onto a robust, depth-seeded plane fit of its k-NN (the scan line where they span no plane); points on no neighbouring surface are left and flagged as mixed pixels (k=24, rounds=3, tukey=3, seed_sigmas=6, edge_sigmas=5, min_cos=0.1, plane_ratio=4, iterations=2, flag_mixed=true)",
    ),
    (
        "jet",
        "jet smoothing: project onto a fitted osculating jet (k=24, degree=2, max_radius= [cloud units], iterations=1)",
    ),
    (
        "outlier-stat",
        "flag points whose mean k-NN distance > mean + alpha*std (k=16, alpha=1); does not move points",
    ),
    (
        "outlier-radius",
        "flag points with fewer than min_neighbours within radius (radius= [cloud units; auto 5x NN spacing], min_neighbours=4)",
    ),
    (
        "resample",
        "denoise (denoise=jet|bilateral|none) then spread points over the result with WLOP repulsion, keeping the count (k=16, k_proj=8, h= [cloud units; auto 4x spacing], mu=0.45, iterations=10)",
    ),
    (
        "score",
        "Score-based gradient field (Luo & Hu 2021; --weights, default: the published weights in ../shared/models, or ours with --weights embedded:score-scratch.safetensors; steps=30, iterations=1, precision=f32|bf16, tile=2000, halo=0.1)",
    ),
    (
        "psr",
        "PSR gradient field (Chen et al. 2022; --weights, default: the published weights in ../shared/models, or ours with --weights embedded:psr-scratch.safetensors; steps=50, iterations=1, precision=f32|bf16, tile=10000, halo=0.1)",
    ),
    (
        "gpcd-psr",
        "GPCD++(PSR): PSR steps + UniNet (--weights = UniNet, default: embedded uninet-psr.safetensors on the published PSR of ../shared; --weights embedded:uninet-psr-scratch.safetensors = all our own weights, no files needed, UniNet from step 25 above 20,000 points; under --protocol paper, a dense-cloud rule only if the UniNet file carries one or dense_above= / dense_activation= are given; backbone_weights=, activation=, steps=50, iterations, precision, tile, halo)",
    ),
    (
        "gpcd-score",
        "GPCD++(Score): Score steps + UniNet from the step it was trained from (--weights = UniNet, default: embedded uninet-score.safetensors on the published Score of ../shared; --weights embedded:uninet-score-scratch.safetensors = all our own weights; under --protocol paper, clouds above dense_above=20000 points from dense_activation=20 unless the UniNet file carries its own rule; backbone_weights=, activation=, steps=30, iterations, precision, tile, halo)",
    ),
    (
        "gpcd-fit",
        "our learned few-step gradient field for clouds in any unit (the default without ../shared): each step moves every point by an MLP's mix of multi-scale jet, plane, centroid and two-sheet moves (16/32/64 neighbours and a 1-in-8 subsample), invariant to rotation and scale (--weights, default: embedded gpcd-fit.safetensors, trained by us; under gpcd clean embedded gpcd-fit-survey.safetensors, also ours; steps= [default: all of the model's under the stop rule, the trainer's choice without it], stop_below=0.2 [no further step once a step's mean move over a tile's own points is below this many local spacings; 0 = no stop rule], stop_ratio=0.1 [a step after the first stops the run only if it also moved less than this fraction of the step before; 0 = the move alone decides], stop_floor=0.05 [a step after the first that moved less than this many local spacings stops the run whatever the ratio; 0 = the ratio alone], bound=2 [x the RMS distance to 16 neighbours], coarse_draws=4 [average each step's move over this many draws of the 1-in-8 subsample, 1-16; 1 = the trained draw alone; each further draw adds about a fifth of a one-draw run's time; 1 under gpcd clean], precision, tile=20000, halo=0.1 [x the tile's largest extent], halo_neighbours=512 [but no farther than a typical point's 512th nearest; 0 = the fraction alone], pool_halo=on|off [a model with pooled neighbour features computes a tile's owned and halo points in one table; off: the owned points alone, their halo neighbours left out of the pooling, the last step skipping the halo; off under gpcd clean], uninet=on|off [tangential UniNet passes after the steps, on by default (off under gpcd clean); uninet_weights=embedded:uninet-fit.safetensors (ours, trained on this field's steps), uninet_step, uninet_passes, uninet_bound: default what the UniNet file was trained with, for uninet-fit 1, 4 and 0.75 x the local spacing over all passes; uninet_passes_low=2 [passes instead when the stop rule ends a tile after a first step that moved its points less than uninet_low_below=0.25 (at most stop_below) local spacings: thin noise; default uninet_passes where that is given]])",
    ),
    (
        "gpcd-scan",
        "learned range-image gradient field for LiDAR/depth frames in the sensor frame: moves points only along their beams, at most bias_bound + bound x the estimated range noise (--weights, default: embedded gpcd-scan.safetensors, trained by us; steps=1 (of 2), sigma= [metres; auto from the frame], bound=3 [sigma], max_move= [metres], bias_rounds=3, bias_bound=0.3 [metres], origin=0,0,0, half_rows=1, half_cols=3, half_cols_row=8, k=16 [k-NN without a grid], edge_sigmas=6, edge_fraction=0.02, wrap=true [windows across the seam of a full 360° sweep], precision, uninet=off [cloud|image|cloud+image: a tangential UniNet pass after the steps, never on sweeps; uninet_weights=embedded:uninet-psr.safetensors, uninet_step=1, uninet_passes=1, uninet_bound=0.5 x the local spacing])",
    ),
];

/// What `--method auto` tries, best first (measured: BENCHMARKS.md, "Defaults without
/// ../shared"): GPCD++ and the backbones on the published weights when `../shared/models` has
/// them, else `gpcd-fit`, our own learned field (embedded, so it always builds; it beats
/// bilateral on every noise level of our held-out shapes and of PU-Net). Bilateral stays last
/// as the fallback of a build without the embedded model.
pub const AUTO: &[&str] = &[
    "gpcd-psr",
    "gpcd-score",
    "psr",
    "score",
    "gpcd-fit",
    "bilateral",
];

/// The first method of [`AUTO`] that builds here (its weights found), and lines saying why
/// the ones before it were passed over: one line per reason (methods whose weights are
/// missing for the same reason, as the published ones are without ../shared, share a line
/// that names each file once).
pub fn auto() -> Result<(String, Vec<String>)> {
    let mut failed = Vec::new();
    for name in AUTO {
        match build(&MethodSpec::named(name)) {
            Ok(_) => return Ok((name.to_string(), passed_over(&failed))),
            Err(e) => failed.push((*name, e)),
        }
    }
    Err(Error::Other(format!(
        "no method of {AUTO:?} could be built: {}",
        passed_over(&failed).join("; ")
    )))
}

/// One line per distinct reason in `failed` (method, its build error), in first-seen order.
fn passed_over(failed: &[(&str, Error)]) -> Vec<String> {
    // (reason, methods, weight files)
    let mut groups: Vec<(String, Vec<&str>, Vec<String>)> = Vec::new();
    for (name, e) in failed {
        let (reason, file) = match e {
            Error::Weights { path, reason } => (reason.clone(), Some(path.display().to_string())),
            other => (other.to_string(), None),
        };
        let at = match groups.iter().position(|g| g.0 == reason) {
            Some(i) => i,
            None => {
                groups.push((reason, Vec::new(), Vec::new()));
                groups.len() - 1
            }
        };
        let g = &mut groups[at];
        g.1.push(name);
        if let Some(f) = file
            && !g.2.contains(&f)
        {
            g.2.push(f);
        }
    }
    groups
        .into_iter()
        .map(|(reason, names, files)| {
            let names = names.join(", ");
            if files.is_empty() {
                format!("{names} unavailable ({reason})")
            } else {
                format!(
                    "{names} unavailable (weights {}: {reason})",
                    files.join(", ")
                )
            }
        })
        .collect()
}

/// Parameters a method runs with on surveys (`gpcd clean`, `gpcd bench-las`) unless the
/// user gives them, per method name. `gpcd-fit` runs without its tangential UniNet passes:
/// on simulated street surveys (validation seeds 2001 and 2002, `examples/las_street_quality.rs`)
/// the passes raised the distance to the true surface (RMS × input 0.816 → 0.915 on VLP-16 at
/// σ 1 cm, 0.725 → 0.807 at 3 cm; BENCHMARKS.md "gpcd-fit on surveys") — a ring scanner's
/// spacing is uneven by design, and evening it out is not what a survey needs — and took half
/// of the method's time.
///
/// It also runs with one draw of its coarse subsample (`coarse_draws=1`, not [`crate::fit::COARSE_DRAWS`]):
/// four draws would cost the learned survey rate about 2× (issue 21 asks ≥ 100 K points/s; one
/// draw gives 184 K on 2 cores). And with the stop rule chosen before run k's
/// (`stop_below=0.3`, `stop_ratio=0.35`): the later rule ([`crate::fit::STOP_BELOW`]) runs more
/// steps, which on the simulated street surveys (validation seeds 2001, 2002) lowered RMS ×
/// input by at most 0.025 (0.717 → 0.694 on VLP-16 at σ 3 cm) and cut the 10M-point street
/// LAZ from 161 K to 54 K points/s (BENCHMARKS.md, "A stop rule for run k"); the rule's
/// `stop_floor` is off there too (`stop_floor=0`), so survey output stays as measured.
/// Since run q (pooled features), `pool_halo=off`: a tile's owned points are computed alone
/// and its last step skips the halo (with one table for both, the 10M-point street LAZ ran at
/// 89 K points/s against 123 K for run k on the same VM; BENCHMARKS.md, "Pooled features: run q").
pub const SURVEY_PARAMS: &[(&str, &[(&str, &str)])] = &[(
    "gpcd-fit",
    &[
        ("uninet", "off"),
        ("coarse_draws", "1"),
        ("stop_below", "0.3"),
        ("stop_ratio", "0.35"),
        ("stop_floor", "0"),
        ("pool_halo", "off"),
    ],
)];

/// Weights a method loads on surveys unless `spec` names some, per method name: files of
/// ours, found as every default is ([`crate::shipped::default_file`]: embedded, or
/// `$GPCD_MODELS_DIR`). `gpcd-fit` runs run k ([`crate::shipped::GPCD_FIT_SURVEY`]), not the
/// object default: on the simulated street surveys (`examples/las_street_quality.rs`,
/// validation seed 2001) its RMS × input is at most that of the pooled runs q and r in every
/// row (0.817 / 0.717 / 0.795 / 0.924 against run r's 0.817 / 0.728 / 0.815 / 0.930), and it
/// needs no pooling pass (BENCHMARKS.md, "Survey weights of their own").
pub const SURVEY_WEIGHTS: &[(&str, &str)] = &[("gpcd-fit", crate::shipped::GPCD_FIT_SURVEY.name)];

/// `spec` as surveys run it: its method's [`SURVEY_PARAMS`] first, so a parameter given in
/// `spec` (which comes later: the last occurrence wins) overrides them, and its
/// [`SURVEY_WEIGHTS`] unless `spec` names weights. An error only where `$GPCD_MODELS_DIR`
/// is set and lacks the survey weights.
pub fn for_surveys(spec: &MethodSpec) -> Result<MethodSpec> {
    let defaults = SURVEY_PARAMS
        .iter()
        .find(|(name, _)| *name == spec.name)
        .map_or(&[][..], |(_, params)| params);
    let mut out = spec.with_defaults(defaults);
    let file = SURVEY_WEIGHTS.iter().find(|(name, _)| *name == spec.name);
    if let (None, Some((_, file))) = (&out.weights, file) {
        out.weights = Some(crate::shipped::default_file(file)?);
    }
    Ok(out)
}

/// Builds the denoiser named by `spec`.
pub fn build(spec: &MethodSpec) -> Result<Box<dyn Denoiser>> {
    match spec.name.as_str() {
        "laplacian" => Ok(Box::new(Laplacian {
            k: spec.param("k", 10)?,
            lambda: spec.param("lambda", 0.5)?,
            iterations: spec.param("iterations", 3)?,
        })),
        "bilateral" => Ok(Box::new(Bilateral::from_spec(spec)?)),
        "jet" => Ok(Box::new(Jet::from_spec(spec)?)),
        "beam" => Ok(Box::new(BeamSmooth::from_spec(spec)?)),
        "outlier-stat" => Ok(Box::new(StatisticalOutliers::from_spec(spec)?)),
        "outlier-radius" => Ok(Box::new(RadiusOutliers::from_spec(spec)?)),
        "resample" => Ok(Box::new(Resample::from_spec(spec)?)),
        "score" | "psr" => crate::methods::build_denoiser(spec)?
            .ok_or_else(|| Error::Other(format!("{} not built", spec.name))),
        "gpcd-scan" => Ok(Box::new(crate::scan::ScanDenoiser::from_spec(spec)?)),
        "gpcd-fit" => Ok(Box::new(crate::fit::FitDenoiser::from_spec(spec)?)),
        "gpcd-score" | "gpcd-psr" => crate::gpcdpp::build_denoiser(spec)?
            .ok_or_else(|| Error::Other(format!("{} not built", spec.name))),
        other => Err(Error::invalid(
            "method",
            format!(
                "unknown method {other:?} (known: {})",
                METHODS.iter().map(|m| m.0).collect::<Vec<_>>().join(", ")
            ),
        )),
    }
}

/// Builds `spec` as a whole-cloud method: with [`Protocol::Paper`] the published protocol of
/// methods that have one (`score`, `psr`), otherwise the point-preserving [`Engine`] over
/// [`build`] (classical methods run the same way under either protocol).
///
/// [`Engine`]: gpcd_denoise::Engine
pub fn build_cloud(spec: &MethodSpec, protocol: Protocol) -> Result<Box<dyn CloudMethod>> {
    if protocol == Protocol::Paper {
        if let Some(m) = crate::methods::build_paper(spec)? {
            return Ok(m);
        }
        if let Some(m) = crate::gpcdpp::build_paper(spec)? {
            return Ok(m);
        }
    }
    Ok(Box::new(EngineMethod {
        denoiser: build(spec)?,
        cfg: gpcd_denoise::EngineConfig::default(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn survey_defaults_apply_to_their_method_and_a_given_parameter_wins() {
        let fit = for_surveys(&MethodSpec::named("gpcd-fit")).unwrap();
        assert_eq!(fit.param("uninet", String::new()).unwrap(), "off");
        // Surveys run their own weights (run k, unpooled); weights that are given win.
        let survey_file = crate::shipped::default_file(crate::shipped::GPCD_FIT_SURVEY.name);
        assert_eq!(fit.weights, Some(survey_file.unwrap()));
        let given = MethodSpec {
            weights: Some("embedded:gpcd-fit.safetensors".into()),
            ..MethodSpec::named("gpcd-fit")
        };
        assert_eq!(for_surveys(&given).unwrap().weights, given.weights);
        assert_eq!(fit.param("coarse_draws", 0usize).unwrap(), 1);
        // Surveys keep the stop rule measured on them, not the objects' later one.
        let rule = crate::fit::FitDenoiser::from_spec(&fit).unwrap();
        assert_eq!(
            (rule.stop_below, rule.stop_ratio, rule.stop_floor),
            (0.3, 0.35, 0.0)
        );
        let objects = crate::fit::FitDenoiser::from_spec(&MethodSpec::named("gpcd-fit")).unwrap();
        assert_eq!(
            (objects.stop_below, objects.stop_ratio, objects.stop_floor),
            (
                crate::fit::STOP_BELOW,
                crate::fit::STOP_RATIO,
                crate::fit::STOP_FLOOR
            )
        );
        assert_ne!(objects.stop_below, rule.stop_below);
        assert!(objects.net.pooled() && !rule.net.pooled());
        let on = for_surveys(&MethodSpec::parse("gpcd-fit:uninet=on").unwrap()).unwrap();
        assert_eq!(on.param("uninet", String::new()).unwrap(), "on");
        let lap = MethodSpec::parse("laplacian:k=12").unwrap();
        assert_eq!(for_surveys(&lap).unwrap(), lap);
        // Every survey default is a parameter its method knows.
        for (name, params) in SURVEY_PARAMS {
            assert!(METHODS.iter().any(|m| m.0 == *name), "{name}");
            build(&for_surveys(&MethodSpec::named(name)).unwrap()).unwrap();
            assert!(!params.is_empty());
        }
    }

    #[test]
    fn methods_passed_over_for_one_reason_share_one_line_naming_each_file_once() {
        let missing = |file: &str| Error::Weights {
            path: file.into(),
            reason: "not found (hint)".into(),
        };
        let failed = [
            ("gpcd-psr", missing("m/psr.safetensors")),
            ("gpcd-score", missing("m/score.safetensors")),
            ("psr", missing("m/psr.safetensors")),
            ("other", Error::Other("broken".into())),
        ];
        assert_eq!(
            passed_over(&failed),
            [
                "gpcd-psr, gpcd-score, psr unavailable (weights m/psr.safetensors, \
                 m/score.safetensors: not found (hint))",
                "other unavailable (broken)",
            ]
        );
    }
}
