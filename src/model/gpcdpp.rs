//! GPCD++: a gradient-field backbone step followed by a UniNet step (shared/spec/gpcdpp.md).
//!
//! ```text
//! X'(t)   = X(t) + s_t · grad_backbone(X(t))          (backbone.step)
//! X(t+1)  = X'(t) + s_t · UniNet(X'(t))               (from the activation step on)
//! ```
//!
//! Before the activation step `X(t+1) = X'(t)`. Activation: 20 of 30 for GPCD++(Score), 0 for
//! GPCD++(PSR) (paper). [`iterate`] is the one implementation of this schedule: inference
//! ([`GpcdPlusPlus`]) passes a UniNet refinement, the trainer passes a refinement that also
//! records the step on the reverse-mode tape and accumulates the EMD loss.

use crate::denoise::{Denoiser, Patch, PatchReport, StepControl, TileSpec};
use crate::error::{Error, Result};
use crate::geometry::knn::KnnIndex;
use crate::geometry::{Normalization, Point3, farthest_point_sampling};
use crate::model::backbone::GradientField;
use crate::model::uninet::UniNet;
use rayon::prelude::*;

/// The published activation step of GPCD++ for a backbone name (`score` 20, otherwise 0).
pub fn default_activation(backbone: &str) -> u32 {
    if backbone == "score" { 20 } else { 0 }
}

/// Runs `steps` GPCD++ iterations on `points` (model frame) in place, from a context the
/// backbone prepared on the noisy patch. After the backbone step of every `t ≥ activation`,
/// `refine(t, points, s_t)` is called with `points = X'(t)` and must leave `X(t+1)` there.
/// Stops early when `control` forbids the next step. Returns the steps completed.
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
        let t = done;
        backbone.step(ctx, points, t)?;
        if t >= activation {
            refine(t, points, backbone.step_size(t))?;
        }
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

/// GPCD++ with a backbone `B` and a UniNet.
pub struct GpcdPlusPlus<B: GradientField> {
    /// The frozen gradient-field backbone.
    pub backbone: B,
    /// The refinement network.
    pub uninet: UniNet,
    /// First step after which UniNet runs (0-based).
    pub activation: u32,
    /// Steps per patch (default: the backbone's published schedule).
    pub steps: u32,
    name: String,
}

impl<B: GradientField> GpcdPlusPlus<B> {
    /// GPCD++ with the published activation step and the backbone's step count.
    pub fn new(backbone: B, uninet: UniNet) -> Self {
        let activation = default_activation(backbone.name());
        let steps = backbone.default_steps();
        let name = format!("gpcd-{}", backbone.name());
        GpcdPlusPlus {
            backbone,
            uninet,
            activation,
            steps,
            name,
        }
    }

    /// Overrides the activation step.
    pub fn with_activation(mut self, activation: u32) -> Self {
        self.activation = activation;
        self
    }

    /// Overrides the number of steps.
    pub fn with_steps(mut self, steps: u32) -> Self {
        self.steps = steps;
        self
    }

    /// Denoises one patch (model frame) in place; the patch is also the backbone's context.
    pub fn run_patch(&self, points: &mut [Point3], control: &StepControl) -> Result<u32> {
        let _span =
            tracing::debug_span!("gpcd_patch", method = %self.name, n = points.len()).entered();
        let ctx = self.backbone.prepare(points)?;
        iterate(
            &self.backbone,
            &ctx,
            points,
            control.planned(self.steps),
            self.activation,
            control,
            |_, x, s| apply_uninet(&self.uninet, x, s),
        )
    }

    /// The paper's whole-cloud protocol (see [`Protocol`]): normalise the cloud to the unit
    /// sphere, denoise per `protocol`, undo the normalisation. Output has the input's length.
    pub fn denoise_paper(&self, cloud: &[Point3], protocol: &Protocol) -> Result<Vec<Point3>> {
        paper_protocol(cloud, protocol, |patch| {
            self.run_patch(patch, &StepControl::UNLIMITED).map(|_| ())
        })
    }
}

impl<B: GradientField> Denoiser for GpcdPlusPlus<B> {
    fn name(&self) -> &str {
        &self.name
    }

    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            min_points: 64.max(self.uninet.cfg.k + 1),
            ..TileSpec::default()
        }
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let done = self.run_patch(patch.points, control)?;
        Ok(PatchReport {
            steps_done: done,
            steps_planned: self.steps,
        })
    }
}

/// How a whole cloud is split for a backbone in the papers' evaluation protocol.
#[derive(Clone, Debug, PartialEq)]
pub enum Protocol {
    /// The whole normalised cloud is one patch (PSR, up to ≈50K points).
    WholeCloud,
    /// Score-based: `⌊seeds_per_1000 · N / 1000⌋` FPS seeds (from index 0), a patch of the
    /// `patch_size` nearest points around each, each patch centred on its seed and denoised
    /// alone; outputs concatenated and reduced back to N points by FPS. `passes` > 1 feeds
    /// the output back in (the published setting at σ = 3 % is 2).
    Patches {
        /// Points per patch (1000).
        patch_size: usize,
        /// Seeds per 1000 points (3).
        seeds_per_1000: usize,
        /// Whole-procedure repetitions (1, or 2 at 3 % noise).
        passes: u32,
    },
}

impl Protocol {
    /// The published protocol of a backbone name.
    pub fn published(backbone: &str) -> Protocol {
        match backbone {
            "score" => Protocol::Patches {
                patch_size: 1000,
                seeds_per_1000: 3,
                passes: 1,
            },
            _ => Protocol::WholeCloud,
        }
    }
}

/// Runs `per_patch` (points in the model frame, moved in place) over `cloud` as `protocol`
/// prescribes; the result has `cloud.len()` points in the input's frame.
pub fn paper_protocol<F>(cloud: &[Point3], protocol: &Protocol, per_patch: F) -> Result<Vec<Point3>>
where
    F: Fn(&mut [Point3]) -> Result<()> + Sync,
{
    let norm = Normalization::unit_sphere(cloud)?;
    let mut x = norm.applied(cloud);
    match protocol {
        Protocol::WholeCloud => per_patch(&mut x)?,
        Protocol::Patches {
            patch_size,
            seeds_per_1000,
            passes,
        } => {
            if *patch_size == 0 || *seeds_per_1000 == 0 {
                return Err(Error::invalid(
                    "protocol",
                    "patch_size and seeds_per_1000 must be positive",
                ));
            }
            for _ in 0..(*passes).max(1) {
                let n = x.len();
                let n_seeds = (seeds_per_1000 * n / 1000).max(1);
                let seeds = farthest_point_sampling(&x, n_seeds);
                let index = KnnIndex::new(&x);
                let patches: Vec<Vec<Point3>> = seeds
                    .par_iter()
                    .map(|&s| -> Result<Vec<Point3>> {
                        let c = x[s];
                        let mut patch: Vec<Point3> = index
                            .knn(&c, *patch_size)
                            .into_iter()
                            .map(|(j, _)| {
                                let p = x[j as usize];
                                [p[0] - c[0], p[1] - c[1], p[2] - c[2]]
                            })
                            .collect();
                        per_patch(&mut patch)?;
                        for p in &mut patch {
                            for a in 0..3 {
                                p[a] += c[a];
                            }
                        }
                        Ok(patch)
                    })
                    .collect::<Result<_>>()?;
                let all: Vec<Point3> = patches.into_iter().flatten().collect();
                x = farthest_point_sampling(&all, n)
                    .into_iter()
                    .map(|i| all[i])
                    .collect();
            }
        }
    }
    norm.invert(&mut x);
    Ok(x)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::uninet::UniNetConfig;

    /// Stand-in backbone: the gradient of −½(‖x‖ − 1)², pulling points onto the unit sphere,
    /// with the Score schedule (30 steps, 0.2·0.95^t).
    pub struct SphereField;

    impl GradientField for SphereField {
        type Context = ();
        fn name(&self) -> &str {
            "score"
        }
        fn default_steps(&self) -> u32 {
            30
        }
        fn step_size(&self, t: u32) -> f32 {
            0.2 * 0.95f32.powi(t as i32)
        }
        fn prepare(&self, _noisy: &[Point3]) -> Result<()> {
            Ok(())
        }
        fn step(&self, _ctx: &(), current: &mut [Point3], t: u32) -> Result<()> {
            let s = self.step_size(t);
            for p in current {
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().max(1e-12);
                let g = (1.0 - r) / r;
                for a in 0..3 {
                    p[a] += s * g * p[a];
                }
            }
            Ok(())
        }
    }

    /// Translation- and rotation-invariant stand-in backbone for training tests: each point
    /// moves towards the centroid of its 8 nearest neighbours among the current points
    /// (Laplacian smoothing as a "gradient field"), 10 steps of 0.5·0.9^t.
    pub struct LaplacianField;

    impl GradientField for LaplacianField {
        type Context = ();
        fn name(&self) -> &str {
            "laplacian"
        }
        fn default_steps(&self) -> u32 {
            10
        }
        fn step_size(&self, t: u32) -> f32 {
            0.5 * 0.9f32.powi(t as i32)
        }
        fn prepare(&self, _noisy: &[Point3]) -> Result<()> {
            Ok(())
        }
        fn step(&self, _ctx: &(), current: &mut [Point3], t: u32) -> Result<()> {
            let s = self.step_size(t);
            let nb = crate::geometry::knn::knn_self(current, 8, false);
            let old = current.to_vec();
            for (i, p) in current.iter_mut().enumerate() {
                let mut c = [0f32; 3];
                for &j in nb.row(i) {
                    for a in 0..3 {
                        c[a] += old[j as usize][a] / 8.0;
                    }
                }
                for a in 0..3 {
                    p[a] += s * (c[a] - old[i][a]);
                }
            }
            Ok(())
        }
    }

    fn noisy_sphere(n: usize, sigma: f64, seed: u64) -> Vec<Point3> {
        let mut r = crate::util::Rng::new(seed);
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

    #[test]
    fn untrained_gpcd_equals_its_backbone_and_honours_step_caps() {
        let net = UniNet::init(UniNetConfig::default(), 1).unwrap();
        let g = GpcdPlusPlus::new(SphereField, net).with_activation(0);
        assert_eq!(g.name(), "gpcd-score");
        let noisy = noisy_sphere(400, 0.05, 2);
        let mut a = noisy.clone();
        assert_eq!(g.run_patch(&mut a, &StepControl::UNLIMITED).unwrap(), 30);
        let mut b = noisy.clone();
        for t in 0..30 {
            SphereField.step(&(), &mut b, t).unwrap();
        }
        assert_eq!(
            a, b,
            "identity UniNet must leave the backbone trajectory unchanged"
        );
        let cap = StepControl {
            deadline: None,
            max_steps: Some(7),
        };
        let mut c = noisy.clone();
        let mut flags = vec![false; c.len()];
        let mut patch = Patch {
            points: &mut c,
            n_owned: 400,
            units_per_model_unit: 1.0,
            flags: &mut flags,
        };
        let rep = g.denoise_patch(&mut patch, &cap).unwrap();
        assert_eq!((rep.steps_done, rep.steps_planned), (7, 30));
        assert!(rep.was_cut());
    }

    #[test]
    fn refinement_runs_only_from_the_activation_step() {
        let mut seen = Vec::new();
        let mut pts = noisy_sphere(50, 0.01, 3);
        let done = iterate(
            &SphereField,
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
    fn patch_protocol_keeps_count_and_frame() {
        let net = UniNet::init(UniNetConfig::default(), 1).unwrap();
        let g = GpcdPlusPlus::new(SphereField, net);
        // A sphere of radius 5 centred at (10, 0, 0): the protocol normalises, the stand-in
        // field pulls onto the unit sphere of the normalised frame, the output comes back.
        let noisy: Vec<Point3> = noisy_sphere(3000, 0.02, 4)
            .into_iter()
            .map(|p| [10.0 + 5.0 * p[0], 5.0 * p[1], 5.0 * p[2]])
            .collect();
        let out = g.denoise_paper(&noisy, &Protocol::WholeCloud).unwrap();
        assert_eq!(out.len(), noisy.len());
        // The stand-in field's fixed set is the unit sphere of the normalised frame.
        let norm = Normalization::unit_sphere(&noisy).unwrap();
        let err = |pts: &[Point3]| -> f64 {
            pts.iter()
                .map(|&p| {
                    let q = norm.forward(p);
                    ((q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() as f64 - 1.0).abs()
                })
                .sum::<f64>()
                / pts.len() as f64
        };
        let (e_in, e_out) = (err(&noisy), err(&out));
        assert!(e_out < 0.5 * e_in, "{e_out} vs {e_in}");
        // Patches with an identity per-patch step: centring and un-centring cancel, and the
        // FPS merge returns N of the input points (in the input frame).
        let out = paper_protocol(&noisy, &Protocol::published("score"), |_| Ok(())).unwrap();
        assert_eq!(out.len(), noisy.len());
        let index = KnnIndex::new(&noisy);
        for p in &out {
            let (_, d2) = index.nearest(p).unwrap();
            assert!(d2 < 1e-8, "output point {p:?} is not an input point ({d2})");
        }
        let zero = Protocol::Patches {
            patch_size: 0,
            seeds_per_1000: 3,
            passes: 1,
        };
        assert!(paper_protocol(&noisy, &zero, |_| Ok(())).is_err());
        assert!(paper_protocol(&[], &Protocol::WholeCloud, |_| Ok(())).is_err());
    }
}
