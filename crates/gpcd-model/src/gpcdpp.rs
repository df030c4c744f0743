//! GPCD++: a gradient-field backbone step followed by a UniNet step (shared/spec/gpcdpp.md).
//!
//! ```text
//! X'(t)   = X(t) + s_t · grad_backbone(X(t))          (backbone.step)
//! X(t+1)  = X'(t) + s_t · UniNet(X'(t))               (from the activation step on)
//! ```
//!
//! Before the activation step `X(t+1) = X'(t)`. Activation: 20 of 30 for GPCD++(Score), 0 for
//! GPCD++(PSR) (paper); a UniNet file that records the step it was trained from
//! (`activation` metadata) runs from that step instead (the shipped Score UniNet: 0).
//! [`gpcd_step`] is the one implementation of this rule: inference
//! ([`GpcdPlusPlus`], itself a [`GradientField`], so every protocol of
//! [`crate::protocol`] — the papers' whole-cloud ones and the point-preserving engine
//! tiles — runs GPCD++ unchanged) passes a UniNet refinement; the trainer passes one that
//! also records the step on the reverse-mode tape and accumulates the EMD loss.
//!
//! Registry methods `gpcd-score` and `gpcd-psr` ([`build_denoiser`], [`build_paper`]): the
//! UniNet weights come from `--weights` or the shipped `models/uninet-<backbone>.safetensors`;
//! the backbone weights from the `backbone_weights=PATH` parameter, else the file the UniNet
//! was trained with (its `backbone_file` metadata, looked up in `models/`), else the published
//! weights in ../shared/models.

use crate::backbone::GradientField;
use crate::kernels::Precision;
use crate::methods::{positive, tile_spec};
use crate::protocol::{
    CloudMethod, CloudOutput, FieldDenoiser, PaperConfig, PaperMethod, Progress, run_paper,
};
use crate::psr::PsrModel;
use crate::score::ScoreModel;
use crate::uninet::UniNet;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_denoise::MethodSpec;
use gpcd_denoise::{Denoiser, StepControl};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The published activation step of GPCD++ for a backbone name (`score` 20, otherwise 0).
pub fn default_activation(backbone: &str) -> u32 {
    if backbone == "score" { 20 } else { 0 }
}

/// A later activation step for dense clouds under the published protocols (ours; the paper
/// has one step per backbone): a cloud of more than `above` finite points runs UniNet from
/// `activation` (or the usual step, if that is later).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DenseActivation {
    /// Finite points above which the rule applies.
    pub above: usize,
    /// First UniNet step (0-based) for such clouds.
    pub activation: u32,
}

/// Points above which a cloud counts as dense (GPCD++(Score)'s rule, and the default
/// `dense_above` when a rule is asked for by parameter).
pub const DENSE_ABOVE: usize = 20_000;

/// GPCD++(Score)'s dense-cloud rule: above 20,000 points, UniNet from the paper's step 20.
/// Chosen on held-out shapes (BENCHMARKS.md, "Dense clouds"): the shipped Score UniNet runs
/// from step 0, which is better at 10K points but worse than Score on uniformity at 50K,
/// where starting at step 20 is better. `None` for other backbones.
pub fn default_dense_activation(backbone: &str) -> Option<DenseActivation> {
    (backbone == "score").then_some(DenseActivation {
        above: DENSE_ABOVE,
        activation: 20,
    })
}

/// One GPCD++ step `t` in place: the backbone step, then — from `activation` on —
/// `refine(t, X'(t), s_t)`, which must leave `X(t+1)` in `points`.
pub fn gpcd_step<B, F>(
    backbone: &B,
    ctx: &B::Context,
    points: &mut [Point3],
    t: u32,
    activation: u32,
    refine: &mut F,
) -> Result<()>
where
    B: GradientField + ?Sized,
    F: FnMut(u32, &mut [Point3], f32) -> Result<()>,
{
    backbone.step(ctx, points, t)?;
    if t >= activation {
        refine(t, points, backbone.step_size(t))?;
    }
    Ok(())
}

/// Runs `steps` GPCD++ steps ([`gpcd_step`]) on `points` (model frame) from a context the
/// backbone prepared on the noisy patch, stopping early when `control` forbids the next
/// step. Returns the steps completed.
pub fn iterate<B, F>(
    backbone: &B,
    ctx: &B::Context,
    points: &mut [Point3],
    steps: u32,
    activation: u32,
    control: &StepControl,
    mut refine: F,
) -> Result<u32>
where
    B: GradientField + ?Sized,
    F: FnMut(u32, &mut [Point3], f32) -> Result<()>,
{
    let mut done = 0;
    while done < steps && control.may_start(done) {
        gpcd_step(backbone, ctx, points, done, activation, &mut refine)?;
        done += 1;
    }
    Ok(done)
}

/// `X ← X + s · UniNet(X)`.
pub fn apply_uninet(uninet: &UniNet, points: &mut [Point3], s: f32) -> Result<()> {
    let d = uninet.forward(points)?;
    for (p, d) in points.iter_mut().zip(&d) {
        for a in 0..3 {
            p[a] += s * d[a];
        }
    }
    Ok(())
}

/// GPCD++ with a backbone `B` and a UniNet, as a step-wise field.
pub struct GpcdPlusPlus<B: GradientField> {
    /// The frozen gradient-field backbone.
    pub backbone: B,
    /// The refinement network.
    pub uninet: UniNet,
    /// First step at which UniNet runs (0-based).
    pub activation: u32,
    /// Under the published protocols, a later first step for dense clouds.
    pub dense: Option<DenseActivation>,
    name: String,
}

impl<B: GradientField> GpcdPlusPlus<B> {
    /// GPCD++ with the published activation step; named `gpcd-<backbone>`.
    pub fn new(backbone: B, uninet: UniNet) -> Self {
        let activation = default_activation(backbone.name());
        let name = format!("gpcd-{}", backbone.name());
        GpcdPlusPlus {
            backbone,
            uninet,
            activation,
            dense: None,
            name,
        }
    }

    /// Overrides the activation step.
    pub fn with_activation(mut self, activation: u32) -> Self {
        self.activation = activation;
        self
    }

    /// Sets (or, with `None`, removes) the dense-cloud activation rule.
    pub fn with_dense(mut self, dense: Option<DenseActivation>) -> Self {
        self.dense = dense;
        self
    }

    /// The activation step for a whole cloud of `n` finite points: `activation`, or for a
    /// cloud above the dense rule's size the later of it and the rule's step.
    pub fn activation_for(&self, n: usize) -> u32 {
        match self.dense {
            Some(d) if n > d.above => self.activation.max(d.activation),
            _ => self.activation,
        }
    }

    /// This GPCD++ with the activation step `activation`.
    pub fn activated(&self, activation: u32) -> Activated<'_, B> {
        Activated {
            gpcd: self,
            activation,
        }
    }
}

impl<B: GradientField> GradientField for GpcdPlusPlus<B> {
    type Context = B::Context;

    fn name(&self) -> &str {
        &self.name
    }

    fn default_steps(&self) -> u32 {
        self.backbone.default_steps()
    }

    fn step_size(&self, t: u32) -> f32 {
        self.backbone.step_size(t)
    }

    fn prepare(&self, noisy: &[Point3]) -> Result<B::Context> {
        self.backbone.prepare(noisy)
    }

    fn patch_frame(&self) -> crate::PatchFrame {
        self.backbone.patch_frame()
    }

    fn step(&self, ctx: &B::Context, current: &mut [Point3], t: u32) -> Result<()> {
        self.activated(self.activation).step(ctx, current, t)
    }
}

/// A GPCD++ run with its activation step fixed (borrowing the networks): what
/// [`GpcdPaperMethod`] runs once it has chosen the step for a cloud.
pub struct Activated<'a, B: GradientField> {
    gpcd: &'a GpcdPlusPlus<B>,
    activation: u32,
}

impl<B: GradientField> GradientField for Activated<'_, B> {
    type Context = B::Context;

    fn name(&self) -> &str {
        &self.gpcd.name
    }

    fn default_steps(&self) -> u32 {
        self.gpcd.backbone.default_steps()
    }

    fn step_size(&self, t: u32) -> f32 {
        self.gpcd.backbone.step_size(t)
    }

    fn prepare(&self, noisy: &[Point3]) -> Result<B::Context> {
        self.gpcd.backbone.prepare(noisy)
    }

    fn patch_frame(&self) -> crate::PatchFrame {
        self.gpcd.backbone.patch_frame()
    }

    fn step(&self, ctx: &B::Context, current: &mut [Point3], t: u32) -> Result<()> {
        gpcd_step(
            &self.gpcd.backbone,
            ctx,
            current,
            t,
            self.activation,
            &mut |_, x, s| apply_uninet(&self.gpcd.uninet, x, s),
        )
    }
}

/// GPCD++ under a published whole-cloud protocol ([`run_paper`]), the activation step chosen
/// per cloud by [`GpcdPlusPlus::activation_for`] (its finite point count).
pub struct GpcdPaperMethod<B: GradientField>(pub PaperMethod<GpcdPlusPlus<B>>);

impl<B: GradientField> CloudMethod for GpcdPaperMethod<B> {
    fn name(&self) -> &str {
        self.0.name()
    }

    fn protocol(&self) -> &str {
        self.0.protocol()
    }

    fn run(
        &self,
        points: &[Point3],
        control: &StepControl,
        progress: &Progress,
    ) -> Result<CloudOutput> {
        let n = points
            .iter()
            .filter(|p| p.iter().all(|c| c.is_finite()))
            .count();
        let activation = self.0.field.activation_for(n);
        tracing::debug!(n, activation, "gpcd activation step");
        let field = self.0.field.activated(activation);
        run_paper(&field, points, &self.0.cfg, control, progress)
    }
}

/// Parameter keys `gpcd-score` / `gpcd-psr` accept: the backbone's plus `activation`
/// (first UniNet step), `dense_above` / `dense_activation` (the dense-cloud rule of the
/// published protocols, [`DenseActivation`]; `dense_above=0` turns it off; a UniNet file's
/// metadata of the same names sets its default) and
/// `backbone_weights` (a backbone safetensors file).
pub const KEYS: &[&str] = &[
    "steps",
    "iterations",
    "precision",
    "tile",
    "halo",
    "activation",
    "dense_above",
    "dense_activation",
    "backbone_weights",
];

/// The default UniNet of a backbone: `uninet-<backbone>.safetensors`, ours, trained on the
/// published backbone (whose weights come from `../shared/models`), embedded in the binary
/// unless `$GPCD_MODELS_DIR` is set ([`crate::shipped::default_file`]). The all-our-own pairs
/// (`uninet-<backbone>-scratch` on `<backbone>-scratch`) are an explicit choice:
/// `--weights embedded:uninet-psr-scratch.safetensors`.
pub fn shipped_uninet(backbone: &str) -> Result<PathBuf> {
    crate::shipped::default_file(&format!("uninet-{backbone}.safetensors"))
}

/// The backbone file for a UniNet: explicit, else its `backbone_file` metadata (next to the
/// UniNet file, or embedded when the UniNet is), else `None` (the published weights).
fn backbone_file(
    spec: &MethodSpec,
    uninet_path: &Path,
    meta: &BTreeMap<String, String>,
) -> Result<Option<PathBuf>> {
    if let Some(p) = spec.param_opt::<String>("backbone_weights")? {
        return Ok(Some(PathBuf::from(p)));
    }
    if let Some(f) = meta.get("backbone_file").filter(|f| !f.is_empty()) {
        let local = crate::shipped::sibling(uninet_path, f);
        if local.is_file() || crate::shipped::lookup(&local).is_some_and(|r| r.is_ok()) {
            return Ok(Some(local));
        }
        return Err(Error::Weights {
            path: uninet_path.to_path_buf(),
            reason: format!("its backbone file {f} is not next to it; pass backbone_weights="),
        });
    }
    Ok(None)
}

/// A number in a UniNet file's metadata (`activation`, written by `gpcd train uninet`;
/// `dense_above` / `dense_activation`, set with `gpcd weights --set`); `None` when absent.
fn meta_number<T: std::str::FromStr>(
    meta: &BTreeMap<String, String>,
    key: &str,
    path: &Path,
) -> Result<Option<T>> {
    meta.get(key)
        .map(|a| {
            a.parse::<T>().map_err(|_| Error::Weights {
                path: path.to_path_buf(),
                reason: format!("bad {key} metadata {a:?}"),
            })
        })
        .transpose()
}

/// The dense-cloud rule a UniNet file carries (`dense_above`, `dense_activation` metadata;
/// `dense_above = 0` means none): `None` when the file names neither, so the backbone's
/// default applies.
fn file_dense_rule(
    meta: &BTreeMap<String, String>,
    path: &Path,
    backbone: &str,
) -> Result<Option<Option<DenseActivation>>> {
    let above = meta_number::<usize>(meta, "dense_above", path)?;
    let step = meta_number::<u32>(meta, "dense_activation", path)?;
    Ok(match (above, step) {
        (None, None) => None,
        (Some(0), _) => Some(None),
        (above, step) => {
            let default = fallback_dense(backbone);
            Some(Some(DenseActivation {
                above: above.unwrap_or(default.above),
                activation: step.unwrap_or(default.activation),
            }))
        }
    })
}

/// The backbone's dense rule, or (for backbones without one) the values a partly given rule
/// is completed with: [`DENSE_ABOVE`] points and the backbone's activation step.
fn fallback_dense(backbone: &str) -> DenseActivation {
    default_dense_activation(backbone).unwrap_or(DenseActivation {
        above: DENSE_ABOVE,
        activation: default_activation(backbone),
    })
}

/// The dense-cloud rule of `spec`: `dense_above` (0 = none) and `dense_activation` when
/// given, completed from `base`; else none when an explicit `activation` was given; else
/// `base` — the UniNet file's rule, or the backbone's default when the file has none.
fn dense_rule(
    spec: &MethodSpec,
    base: Option<DenseActivation>,
    backbone: &str,
    explicit_activation: bool,
) -> Result<Option<DenseActivation>> {
    let fill = base.unwrap_or_else(|| fallback_dense(backbone));
    let above = spec.param_opt::<usize>("dense_above")?;
    let step = spec.param_opt::<u32>("dense_activation")?;
    Ok(match (above, step) {
        (Some(0), _) => None,
        (None, None) if explicit_activation => None,
        (None, None) => base,
        (above, step) => Some(DenseActivation {
            above: above.unwrap_or(fill.above),
            activation: step.unwrap_or(fill.activation),
        }),
    })
}

fn check(spec: &MethodSpec) -> Result<()> {
    spec.check_keys(KEYS)
}

/// The backbone name of a `gpcd-*` method.
fn backbone_of(spec: &MethodSpec) -> Option<&'static str> {
    match spec.name.as_str() {
        "gpcd-score" => Some("score"),
        "gpcd-psr" => Some("psr"),
        _ => None,
    }
}

/// Loads the UniNet and the backbone of `spec` and hands the assembled GPCD++ to `f`.
fn with_gpcd<T>(
    spec: &MethodSpec,
    backbone: &str,
    f: &dyn Fn(&MethodSpec, Arc<dyn AnyGpcd>) -> Result<T>,
) -> Result<T> {
    check(spec)?;
    let uni_path = match &spec.weights {
        Some(p) => p.clone(),
        None => shipped_uninet(backbone)?,
    };
    let file = crate::params::TensorFile::read(&uni_path)?;
    let uninet = UniNet::from_file(&file, &uni_path)?;
    let meta = file.metadata;
    let bfile = backbone_file(spec, &uni_path, &meta)?;
    let prec: Precision = spec
        .param("precision", "f32".to_string())?
        .parse()
        .map_err(|e: String| Error::invalid(format!("{}.precision", spec.name), e))?;
    // The `activation` parameter, else the step the UniNet was trained from (its
    // `activation` metadata), else the paper's for the backbone.
    let explicit = spec.param_opt::<u32>("activation")?;
    let activation = match explicit {
        Some(a) => Some(a),
        None => meta_number::<u32>(&meta, "activation", &uni_path)?,
    };
    // The dense-cloud rule: the file's (its metadata), else the backbone's default.
    let base = match file_dense_rule(&meta, &uni_path, backbone)? {
        Some(rule) => rule,
        None => default_dense_activation(backbone),
    };
    let dense = dense_rule(spec, base, backbone, explicit.is_some())?;
    match backbone {
        "score" => {
            let b = ScoreModel::load_default(bfile.as_deref(), prec)?;
            let mut g = GpcdPlusPlus::new(b, uninet).with_dense(dense);
            if let Some(a) = activation {
                g = g.with_activation(a);
            }
            f(spec, Arc::new(g))
        }
        _ => {
            let b = PsrModel::load_default(bfile.as_deref(), prec)?;
            let mut g = GpcdPlusPlus::new(b, uninet).with_dense(dense);
            if let Some(a) = activation {
                g = g.with_activation(a);
            }
            f(spec, Arc::new(g))
        }
    }
}

/// Object-safe view of a GPCD++ over any backbone, so one builder serves both.
trait AnyGpcd: Send + Sync {
    fn denoiser(
        self: Arc<Self>,
        steps: u32,
        iterations: u32,
        tile: gpcd_denoise::TileSpec,
    ) -> Box<dyn Denoiser>;
    fn paper(self: Arc<Self>, cfg: PaperConfig) -> Box<dyn CloudMethod>;
    fn steps(&self) -> u32;
    #[cfg(test)]
    fn activation(&self) -> u32;
    #[cfg(test)]
    fn dense(&self) -> Option<DenseActivation>;
    #[cfg(test)]
    fn patch_frame(&self) -> crate::PatchFrame;
}

impl<B: GradientField + 'static> AnyGpcd for GpcdPlusPlus<B> {
    fn denoiser(
        self: Arc<Self>,
        steps: u32,
        iterations: u32,
        tile: gpcd_denoise::TileSpec,
    ) -> Box<dyn Denoiser> {
        Box::new(FieldDenoiser {
            field: self,
            steps,
            iterations,
            tile,
        })
    }

    fn paper(self: Arc<Self>, cfg: PaperConfig) -> Box<dyn CloudMethod> {
        Box::new(GpcdPaperMethod(PaperMethod { field: self, cfg }))
    }

    fn steps(&self) -> u32 {
        self.default_steps()
    }

    #[cfg(test)]
    fn activation(&self) -> u32 {
        self.activation
    }

    #[cfg(test)]
    fn dense(&self) -> Option<DenseActivation> {
        self.dense
    }

    #[cfg(test)]
    fn patch_frame(&self) -> crate::PatchFrame {
        GradientField::patch_frame(self)
    }
}

/// The point-preserving denoiser for `gpcd-score` / `gpcd-psr` (engine tiles), or `None`
/// for other names.
pub fn build_denoiser(spec: &MethodSpec) -> Result<Option<Box<dyn Denoiser>>> {
    let Some(b) = backbone_of(spec) else {
        return Ok(None);
    };
    with_gpcd(spec, b, &|spec, g| {
        let steps = positive(spec, "steps", g.steps())?;
        let iterations = positive(spec, "iterations", 1)?;
        let tile = tile_spec(spec, b)?;
        Ok(g.denoiser(steps, iterations, tile))
    })
    .map(Some)
}

/// The backbone's published whole-cloud protocol with GPCD++ steps, or `None` for other
/// names.
pub fn build_paper(spec: &MethodSpec) -> Result<Option<Box<dyn CloudMethod>>> {
    let Some(b) = backbone_of(spec) else {
        return Ok(None);
    };
    with_gpcd(spec, b, &|spec, g| {
        let base = if b == "score" {
            PaperConfig::score()
        } else {
            PaperConfig::psr()
        };
        let steps = positive(spec, "steps", g.steps())?;
        let iterations = positive(spec, "iterations", 1)?;
        Ok(g.paper(PaperConfig {
            steps,
            iterations,
            ..base
        }))
    })
    .map(Some)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::backbone::SphereField;
    use crate::protocol::{Progress, run_paper};
    use crate::uninet::UniNetConfig;
    use gpcd_denoise::Patch;

    /// Stand-in backbone: the unit sphere with the Score schedule.
    pub const SPHERE: SphereField = SphereField::UNIT_SCORE;

    fn noisy_sphere(n: usize, sigma: f64, seed: u64) -> Vec<Point3> {
        let mut r = gpcd_core::util::Rng::new(seed);
        (0..n)
            .map(|_| {
                let v = r.unit_vector();
                [
                    (v[0] + sigma * r.normal()) as f32,
                    (v[1] + sigma * r.normal()) as f32,
                    (v[2] + sigma * r.normal()) as f32,
                ]
            })
            .collect()
    }

    fn random_uninet() -> UniNet {
        let mut net = UniNet::init(UniNetConfig::default(), 1).unwrap();
        let mut r = gpcd_core::util::Rng::new(2);
        let last = net.ids.mlp_out[1].0;
        for v in &mut net.params.get_mut(last).data {
            *v = r.range(-0.3, 0.3) as f32;
        }
        net
    }

    #[test]
    fn untrained_gpcd_equals_its_backbone_and_honours_step_caps() {
        let net = UniNet::init(UniNetConfig::default(), 1).unwrap();
        let g = GpcdPlusPlus::new(SPHERE, net).with_activation(0);
        assert_eq!(g.name(), "gpcd-score");
        assert_eq!(g.default_steps(), 30);
        let noisy = noisy_sphere(400, 0.05, 2);
        let mut a = noisy.clone();
        for t in 0..30 {
            g.step(&(), &mut a, t).unwrap();
        }
        let mut b = noisy.clone();
        for t in 0..30 {
            SPHERE.step(&(), &mut b, t).unwrap();
        }
        assert_eq!(
            a, b,
            "identity UniNet must leave the backbone trajectory unchanged"
        );
        // Through the engine's denoiser: the step cap is honoured.
        let d = Arc::new(g).denoiser(30, 1, gpcd_denoise::TileSpec::default());
        let cap = StepControl {
            deadline: None,
            max_steps: Some(7),
        };
        let mut c = noisy.clone();
        let mut flags = vec![false; c.len()];
        let mut patch = Patch::new(&mut c, 400, &mut flags);
        let rep = d.denoise_patch(&mut patch, &cap).unwrap();
        assert_eq!((rep.steps_done, rep.steps_planned), (7, 30));
    }

    #[test]
    fn refinement_runs_only_from_the_activation_step() {
        let mut seen = Vec::new();
        let mut pts = noisy_sphere(50, 0.01, 3);
        let done = iterate(
            &SPHERE,
            &(),
            &mut pts,
            30,
            20,
            &StepControl::UNLIMITED,
            |t, _, s| {
                seen.push((t, s));
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(done, 30);
        assert_eq!(seen.len(), 10);
        assert_eq!(seen[0].0, 20);
        assert!((seen[0].1 - 0.2 * 0.95f32.powi(20)).abs() < 1e-7);
    }

    #[test]
    fn gpcd_steps_add_the_scaled_uninet_displacement() {
        let net = random_uninet();
        let g = GpcdPlusPlus::new(SPHERE, net.clone()).with_activation(0);
        let x = noisy_sphere(300, 0.03, 5);
        let mut a = x.clone();
        g.step(&(), &mut a, 3).unwrap();
        let mut b = x.clone();
        SPHERE.step(&(), &mut b, 3).unwrap();
        let d = net.forward(&b).unwrap();
        let s = SPHERE.step_size(3);
        for i in 0..x.len() {
            for k in 0..3 {
                assert!((a[i][k] - (b[i][k] + s * d[i][k])).abs() < 1e-6);
            }
        }
        assert!(a != b);
    }

    #[test]
    fn gpcd_runs_under_the_paper_protocols() {
        let g = GpcdPlusPlus::new(SPHERE, random_uninet());
        let noisy: Vec<Point3> = noisy_sphere(3000, 0.02, 4)
            .into_iter()
            .map(|p| [10.0 + 5.0 * p[0], 5.0 * p[1], 5.0 * p[2]])
            .collect();
        let progress = Progress::default();
        for cfg in [PaperConfig::psr(), PaperConfig::score()] {
            let out = run_paper(&g, &noisy, &cfg, &StepControl::UNLIMITED, &progress).unwrap();
            assert_eq!(out.points.len(), noisy.len());
            assert!(out.points.iter().flatten().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn dense_clouds_start_uninet_later_under_the_paper_protocols() {
        let rule = Some(DenseActivation {
            above: 2000,
            activation: 20,
        });
        let g = GpcdPlusPlus::new(SPHERE, random_uninet())
            .with_activation(0)
            .with_dense(rule);
        assert_eq!((g.activation_for(2000), g.activation_for(2001)), (0, 20));
        let late = GpcdPlusPlus::new(SPHERE, random_uninet())
            .with_activation(25)
            .with_dense(rule);
        assert_eq!(late.activation_for(5000), 25);
        let method = GpcdPaperMethod(PaperMethod {
            field: Arc::new(g),
            cfg: PaperConfig::psr(),
        });
        let progress = Progress::default();
        let run = |f: &dyn Fn(&[Point3]) -> Vec<Point3>, n: usize| f(&noisy_sphere(n, 0.03, 9));
        for (n, expected) in [(1500, 0), (3000, 20)] {
            let got = run(
                &|x| {
                    method
                        .run(x, &StepControl::UNLIMITED, &progress)
                        .unwrap()
                        .points
                },
                n,
            );
            let with = |a: u32| {
                run(
                    &|x| {
                        run_paper(
                            &method.0.field.activated(a),
                            x,
                            &method.0.cfg,
                            &StepControl::UNLIMITED,
                            &progress,
                        )
                        .unwrap()
                        .points
                    },
                    n,
                )
            };
            assert_eq!(got, with(expected), "{n} points");
            assert_ne!(got, with(20 - expected), "{n} points");
        }
    }

    #[test]
    fn the_dense_rule_comes_from_the_file_the_backbone_and_the_parameters() {
        let spec = |params: &[(&str, &str)]| {
            let mut s = MethodSpec::named("gpcd-score");
            for (k, v) in params {
                s.params.push((k.to_string(), v.to_string()));
            }
            s
        };
        let rule = |above, activation| Some(DenseActivation { above, activation });
        let score = default_dense_activation("score");
        assert_eq!(score, rule(20_000, 20));
        assert_eq!(default_dense_activation("psr"), None);
        assert_eq!(
            dense_rule(&spec(&[]), score, "score", false).unwrap(),
            score
        );
        // An explicit activation step applies to every cloud ...
        assert_eq!(dense_rule(&spec(&[]), score, "score", true).unwrap(), None);
        // ... unless a dense parameter is given too.
        let both = spec(&[("dense_activation", "10")]);
        assert_eq!(
            dense_rule(&both, score, "score", true).unwrap(),
            rule(20_000, 10)
        );
        let off = spec(&[("dense_above", "0")]);
        assert_eq!(dense_rule(&off, score, "score", false).unwrap(), None);
        assert_eq!(dense_rule(&spec(&[]), None, "psr", false).unwrap(), None);
        let psr = spec(&[("dense_above", "5000")]);
        assert_eq!(dense_rule(&psr, None, "psr", false).unwrap(), rule(5000, 0));
        // A file's rule is the base that parameters complete or override.
        let file = rule(30_000, 25);
        assert_eq!(dense_rule(&spec(&[]), file, "psr", false).unwrap(), file);
        let step = spec(&[("dense_activation", "5")]);
        assert_eq!(
            dense_rule(&step, file, "psr", false).unwrap(),
            rule(30_000, 5)
        );
        assert_eq!(dense_rule(&off, file, "psr", false).unwrap(), None);
        assert!(dense_rule(&spec(&[("dense_above", "many")]), score, "score", false).is_err());
        // What a file's metadata says.
        let p = Path::new("u.safetensors");
        let meta = |kv: &[(&str, &str)]| -> BTreeMap<String, String> {
            kv.iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        };
        assert_eq!(file_dense_rule(&meta(&[]), p, "psr").unwrap(), None);
        assert_eq!(
            file_dense_rule(&meta(&[("dense_activation", "25")]), p, "psr").unwrap(),
            Some(rule(DENSE_ABOVE, 25))
        );
        assert_eq!(
            file_dense_rule(&meta(&[("dense_above", "0")]), p, "score").unwrap(),
            Some(None)
        );
        assert_eq!(
            file_dense_rule(&meta(&[("dense_above", "9000")]), p, "score").unwrap(),
            Some(rule(9000, 20))
        );
        let e = file_dense_rule(&meta(&[("dense_above", "lots")]), p, "psr").unwrap_err();
        assert!(e.to_string().contains("dense_above"), "{e}");
    }

    #[test]
    fn a_uninet_finds_its_backbone_file_next_to_it() {
        let dir = std::env::temp_dir().join(format!("gpcd-bbfile-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let uni = dir.join("uninet-x.safetensors");
        let mut meta = std::collections::BTreeMap::new();
        meta.insert("backbone_file".to_string(), "psr-x.safetensors".to_string());
        random_uninet().save(&uni, &meta).unwrap();
        let mut spec = MethodSpec::named("gpcd-psr");
        spec.weights = Some(uni.clone());
        // Named but absent: a clear error naming the file.
        let err = build_denoiser(&spec).err().expect("missing backbone file");
        assert!(err.to_string().contains("psr-x.safetensors"), "{err}");
        // Present: loads (the PSR backbone our trainer wrote, models/psr-scratch).
        std::fs::copy(
            models_file("psr-scratch.safetensors"),
            dir.join("psr-x.safetensors"),
        )
        .unwrap();
        let d = build_denoiser(&spec)
            .unwrap()
            .expect("gpcd-psr is a GPCD++ method");
        assert_eq!(d.name(), "gpcd-psr");
        // Activation: the paper's (PSR 0) without metadata, the trained one from the file's
        // `activation` metadata, an explicit parameter above both.
        let act = |spec: &MethodSpec| with_gpcd(spec, "psr", &|_, g| Ok(g.activation())).unwrap();
        assert_eq!(act(&spec), 0);
        meta.insert("activation".to_string(), "5".to_string());
        random_uninet().save(&uni, &meta).unwrap();
        assert_eq!(act(&spec), 5);
        let mut explicit = spec.clone();
        explicit.params.push(("activation".into(), "7".into()));
        assert_eq!(act(&explicit), 7);
        // The dense-cloud rule: none for PSR unless asked for.
        let dense = |spec: &MethodSpec| with_gpcd(spec, "psr", &|_, g| Ok(g.dense())).unwrap();
        assert_eq!(dense(&spec), None);
        let mut asked = spec.clone();
        asked.params.push(("dense_above".into(), "3000".into()));
        let rule = DenseActivation {
            above: 3000,
            activation: 0,
        };
        assert_eq!(dense(&asked), Some(rule));
        // A file that carries a rule uses it; an explicit activation still turns it off.
        meta.insert("dense_activation".to_string(), "25".to_string());
        random_uninet().save(&uni, &meta).unwrap();
        let from_file = DenseActivation {
            above: DENSE_ABOVE,
            activation: 25,
        };
        assert_eq!(dense(&spec), Some(from_file));
        assert_eq!(dense(&explicit), None);
        meta.remove("dense_activation");
        meta.insert("activation".to_string(), "soon".to_string());
        random_uninet().save(&uni, &meta).unwrap();
        assert!(with_gpcd(&spec, "psr", &|_, g| Ok(g.activation())).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// `models/<file>` of this repository.
    fn models_file(file: &str) -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models")
            .join(file)
    }

    /// `method` with the UniNet file `models/<file>` of this repository.
    fn shipped(method: &str, file: &str) -> MethodSpec {
        let mut spec = MethodSpec::named(method);
        spec.weights = Some(models_file(file));
        spec
    }

    #[test]
    fn our_score_pair_runs_in_its_backbones_seed_frame() {
        // models/uninet-score-scratch names score-scratch (trained on seed-centred patches)
        // as its backbone file: the whole GPCD++ step must see centred patches.
        let mut spec = shipped("gpcd-score", "uninet-score-scratch.safetensors");
        let frame = with_gpcd(&spec, "score", &|_, g| Ok(g.patch_frame())).unwrap();
        assert_eq!(frame, crate::PatchFrame::Seed);
        // A trainer-written backbone without the key (older files) runs as cut.
        let dir = std::env::temp_dir().join(format!("gpcd-pframe-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let uni = dir.join("uninet-y.safetensors");
        let meta = std::collections::BTreeMap::from([(
            "backbone_file".to_string(),
            "score-y.safetensors".to_string(),
        )]);
        random_uninet().save(&uni, &meta).unwrap();
        // models/score-scratch without its `patch_frame` key (tensors unchanged).
        let file = models_file("score-scratch.safetensors");
        let bytes = std::fs::read(&file).unwrap();
        let unkeyed =
            crate::weights::with_metadata(&file, &bytes, &[("patch_frame".into(), None)]).unwrap();
        std::fs::write(dir.join("score-y.safetensors"), unkeyed).unwrap();
        spec.weights = Some(uni);
        let frame = with_gpcd(&spec, "score", &|_, g| Ok(g.patch_frame())).unwrap();
        assert_eq!(frame, crate::PatchFrame::Cloud);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn our_psr_pair_starts_uninet_at_step_25_on_dense_clouds() {
        // models/uninet-psr-scratch carries `dense_activation = 25` (chosen on the held-out
        // sets, BENCHMARKS.md "Our own pair at 50K"): step 0 below 20,000 points, 25 above.
        let spec = shipped("gpcd-psr", "uninet-psr-scratch.safetensors");
        let rule = with_gpcd(&spec, "psr", &|_, g| Ok((g.activation(), g.dense()))).unwrap();
        let dense = DenseActivation {
            above: DENSE_ABOVE,
            activation: 25,
        };
        assert_eq!(rule, (0, Some(dense)));
    }
}
