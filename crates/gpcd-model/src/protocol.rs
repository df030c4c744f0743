//! Running a [`GradientField`] over whole clouds: the published protocols of the papers and
//! the point-preserving [`Denoiser`] used by streams, LAS and the daemon. Both are written once
//! over the step interface, so every backbone (and GPCD++ built on them) gets both.
//!
//! - [`FieldDenoiser`]: a `Denoiser` for [`gpcd_denoise::Engine`]: each engine tile (owned
//!   points + halo) is one patch; features once, then the step schedule, checking
//!   [`StepControl::may_start`] before every step. Points keep their index and attributes.
//! - [`run_paper`]: normalise the cloud to the unit sphere, then per iteration either the
//!   whole cloud as one patch (PSR), or FPS seeds → k-NN patches → steps → concatenation →
//!   FPS back to N points (Score, and PSR's large-cloud variant), or k-means clusters each
//!   normalised on its own (Score's large-cloud variant). Output: N points, *new order*.
//! - [`CloudMethod`]: the whole-cloud interface the CLI and `bench-quality` use for every
//!   registry method (paper protocols here, the Engine for everything else).

use crate::backbone::{GradientField, PatchFrame};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{KnnIndex, Normalization, Point3, bbox_centre, farthest_point_sampling};
use gpcd_core::util::Rng;
use gpcd_denoise::{Denoiser, Engine, EngineConfig, Patch, PatchReport, StepControl, TileSpec};
use rayon::prelude::*;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Runs up to `steps` steps of `field` on `current` (prepared from the noisy patch), checking
/// `control` before each. Returns the steps completed.
pub fn run_steps<G: GradientField + ?Sized>(
    field: &G,
    ctx: &G::Context,
    current: &mut [Point3],
    steps: u32,
    control: &StepControl,
) -> Result<u32> {
    let planned = control.planned(steps);
    let mut done = 0;
    while done < planned && control.may_start(done) {
        field.step(ctx, current, done)?;
        done += 1;
    }
    Ok(done)
}

/// Point-preserving denoising with a gradient field, for the [`Engine`].
pub struct FieldDenoiser<G> {
    /// The backbone (shared, e.g. between the engine and a paper-protocol runner).
    pub field: Arc<G>,
    /// Steps per patch and iteration.
    pub steps: u32,
    /// Times the schedule runs, features recomputed from the previous output each time.
    pub iterations: u32,
    /// Tiling the engine should use.
    pub tile: TileSpec,
}

impl<G: GradientField> Denoiser for FieldDenoiser<G> {
    fn name(&self) -> &str {
        self.field.name()
    }

    fn tile_spec(&self) -> TileSpec {
        self.tile
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let planned = self.steps * self.iterations.max(1);
        let mut done = 0;
        // A tile's centre: the bounding-box centre of the points it owns.
        let c = bbox_centre(&patch.points[..patch.n_owned]);
        let origin = [c[0] as f32, c[1] as f32, c[2] as f32];
        in_patch_frame(&*self.field, patch.points, origin, |points| {
            for _ in 0..self.iterations.max(1) {
                if done >= control.planned(planned) || !control.may_start(done) {
                    break;
                }
                let ctx = self.field.prepare(points)?;
                let mut t = 0;
                while t < self.steps && done < control.planned(planned) && control.may_start(done) {
                    self.field.step(&ctx, points, t)?;
                    t += 1;
                    done += 1;
                }
            }
            Ok(())
        })?;
        Ok(PatchReport {
            steps_done: done,
            steps_planned: planned,
        })
    }
}

/// How a (normalised) cloud is split into patches by the published protocols.
#[derive(Clone, Debug, PartialEq)]
pub enum Layout {
    /// The whole cloud is one patch (PSR).
    Whole,
    /// `⌊seeds_per_point · N⌋` FPS seeds (at least one), each patch = the `patch_size`
    /// nearest points of its seed; outputs concatenated and FPS-sampled back to N (Score:
    /// 3/1000 and 1000; PSR large clouds: 3/10000 and 10000).
    FpsPatches {
        seeds_per_point: f64,
        patch_size: usize,
    },
    /// k-means into `⌈N / cluster_size⌉` clusters (seeded), each normalised to its own unit
    /// sphere and run with `inner`, then concatenated (Score large clouds: 30000 and
    /// FPS patches with 5 seeds per 1000 points).
    Clusters {
        cluster_size: usize,
        inner: Box<Layout>,
        seed: u64,
    },
}

/// A published whole-cloud protocol.
#[derive(Clone, Debug, PartialEq)]
pub struct PaperConfig {
    /// Steps per patch.
    pub steps: u32,
    /// Times the whole procedure runs, output fed back in (Score at σ = 3 %: 2).
    pub iterations: u32,
    /// Layout for ordinary clouds.
    pub layout: Layout,
    /// Layout for clouds with more than `.0` points.
    pub large: Option<(usize, Layout)>,
}

impl PaperConfig {
    /// The Score-based protocol: 30 steps, FPS patches (3 seeds per 1000 points, 1000-point
    /// patches); above 100,000 points k-means clusters of 30,000 with 5 seeds per 1000.
    pub fn score() -> PaperConfig {
        PaperConfig {
            steps: 30,
            iterations: 1,
            layout: Layout::FpsPatches {
                seeds_per_point: 3.0 / 1000.0,
                patch_size: 1000,
            },
            large: Some((
                100_000,
                Layout::Clusters {
                    cluster_size: 30_000,
                    inner: Box::new(Layout::FpsPatches {
                        seeds_per_point: 5.0 / 1000.0,
                        patch_size: 1000,
                    }),
                    seed: 2020,
                },
            )),
        }
    }

    /// The PSR protocol: 50 steps on the whole cloud; above 100,000 points FPS patches
    /// (3 seeds per 10,000 points, 10,000-point patches).
    pub fn psr() -> PaperConfig {
        PaperConfig {
            steps: 50,
            iterations: 1,
            layout: Layout::Whole,
            large: Some((
                100_000,
                Layout::FpsPatches {
                    seeds_per_point: 3.0 / 10_000.0,
                    patch_size: 10_000,
                },
            )),
        }
    }
}

/// What a whole-cloud run did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CloudReport {
    /// Patches (or engine tiles) processed over all iterations.
    pub patches: usize,
    /// Fewest steps any patch completed.
    pub steps_min: u32,
    /// Most steps any patch completed.
    pub steps_max: u32,
    /// Steps each patch would have run.
    pub steps_planned: u32,
    /// Points the model evaluated in total (patch overlap / halo included), per iteration.
    pub points_processed: usize,
    /// Non-finite input points passed through unchanged.
    pub skipped_nonfinite: usize,
    /// Wall time.
    pub elapsed: Duration,
}

/// The result of a whole-cloud method.
#[derive(Clone, Debug, Default)]
pub struct CloudOutput {
    /// Output positions (same count as the input).
    pub points: Vec<Point3>,
    /// True when `points[i]` is the moved input point `i` (attributes stay valid); false for
    /// protocols that resample (FPS merge).
    pub preserves_order: bool,
    /// Points the method flagged (outliers, mixed pixels), one per output point; empty for
    /// methods and protocols that flag nothing.
    pub flags: Vec<bool>,
    /// What happened.
    pub report: CloudReport,
}

/// Which whole-cloud protocol a learned method runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Protocol {
    /// The published protocol (FPS patches + merge, whole cloud, …); resamples the output.
    Paper,
    /// Point-preserving engine tiles: same points, same order, attributes kept.
    #[default]
    Preserve,
}

impl std::str::FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "paper" => Ok(Protocol::Paper),
            "preserve" => Ok(Protocol::Preserve),
            _ => Err(format!("unknown protocol {s:?} (paper, preserve)")),
        }
    }
}

/// Work counters a long run updates so a caller can draw a progress bar (patches done out
/// of patches planned; `total` stays 0 when the method cannot tell).
#[derive(Debug, Default)]
pub struct Progress {
    /// Units finished.
    pub done: std::sync::atomic::AtomicU64,
    /// Units planned (0 = unknown).
    pub total: std::sync::atomic::AtomicU64,
}

impl Progress {
    fn add_total(&self, n: u64) {
        self.total
            .fetch_add(n, std::sync::atomic::Ordering::Relaxed);
    }
    fn tick(&self) {
        self.done.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
}

/// A denoising method run on a whole cloud (any frame and unit).
pub trait CloudMethod: Send + Sync {
    /// Method name (`score`, `psr`, `bilateral`, …).
    fn name(&self) -> &str;
    /// Protocol name (`paper`, `preserve`).
    fn protocol(&self) -> &str;
    /// Denoises `points` under `control`, counting finished patches in `progress`.
    fn run(
        &self,
        points: &[Point3],
        control: &StepControl,
        progress: &Progress,
    ) -> Result<CloudOutput>;

    /// [`CloudMethod::run`] with the cloud's range-image grid (one cell per point), for
    /// methods that use scan structure; others ignore it.
    fn run_grid(
        &self,
        points: &[Point3],
        grid: Option<&[gpcd_core::geometry::GridPos]>,
        control: &StepControl,
        progress: &Progress,
    ) -> Result<CloudOutput> {
        let _ = grid;
        self.run(points, control, progress)
    }
}

/// Any [`Denoiser`] through the point-preserving [`Engine`].
pub struct EngineMethod {
    /// The method.
    pub denoiser: Box<dyn Denoiser>,
    /// Engine settings (the deadline in `cfg.control` is replaced by the one passed to `run`).
    pub cfg: EngineConfig,
}

impl CloudMethod for EngineMethod {
    fn name(&self) -> &str {
        self.denoiser.name()
    }

    fn protocol(&self) -> &str {
        "preserve"
    }

    fn run(
        &self,
        points: &[Point3],
        control: &StepControl,
        progress: &Progress,
    ) -> Result<CloudOutput> {
        self.run_grid(points, None, control, progress)
    }

    fn run_grid(
        &self,
        points: &[Point3],
        grid: Option<&[gpcd_core::geometry::GridPos]>,
        control: &StepControl,
        _progress: &Progress,
    ) -> Result<CloudOutput> {
        let cfg = EngineConfig {
            control: *control,
            ..self.cfg
        };
        let out = Engine::run_grid(&*self.denoiser, points, grid, &cfg)?;
        let r = &out.report;
        Ok(CloudOutput {
            preserves_order: true,
            report: CloudReport {
                patches: r.tiles,
                steps_min: if r.tiles == 0 { 0 } else { r.steps_min },
                steps_max: r.steps_max,
                steps_planned: r.steps_max.max(r.steps_min),
                points_processed: r.points + r.halo_points,
                skipped_nonfinite: r.skipped_nonfinite,
                elapsed: r.elapsed,
            },
            points: out.points,
            flags: out.flags,
        })
    }
}

/// A gradient field run with a published protocol.
pub struct PaperMethod<G> {
    /// The backbone.
    pub field: Arc<G>,
    /// The protocol.
    pub cfg: PaperConfig,
}

impl<G: GradientField> CloudMethod for PaperMethod<G> {
    fn name(&self) -> &str {
        self.field.name()
    }

    fn protocol(&self) -> &str {
        "paper"
    }

    fn run(
        &self,
        points: &[Point3],
        control: &StepControl,
        progress: &Progress,
    ) -> Result<CloudOutput> {
        run_paper(&*self.field, points, &self.cfg, control, progress)
    }
}

#[derive(Default)]
struct Tally {
    patches: usize,
    steps_min: u32,
    steps_max: u32,
    processed: usize,
}

impl Tally {
    fn add(&mut self, steps: u32, points: usize) {
        if self.patches == 0 {
            self.steps_min = steps;
        }
        self.patches += 1;
        self.steps_min = self.steps_min.min(steps);
        self.steps_max = self.steps_max.max(steps);
        self.processed += points;
    }
}

/// Runs a published protocol on a cloud (any frame). Non-finite input points are passed
/// through unchanged at the end of the output; the finite ones are denoised in the
/// unit-sphere frame of their bounding box and mapped back.
pub fn run_paper<G: GradientField + ?Sized>(
    field: &G,
    points: &[Point3],
    cfg: &PaperConfig,
    control: &StepControl,
    progress: &Progress,
) -> Result<CloudOutput> {
    let started = Instant::now();
    let _s = tracing::info_span!("paper", method = field.name(), n = points.len()).entered();
    let finite: Vec<Point3> = points
        .iter()
        .copied()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .collect();
    let nonfinite: Vec<Point3> = points
        .iter()
        .copied()
        .filter(|p| !p.iter().all(|c| c.is_finite()))
        .collect();
    if finite.is_empty() {
        return Err(Error::Empty {
            what: "input cloud (finite points)".into(),
        });
    }
    let norm = Normalization::unit_sphere(&finite)?;
    let mut cur = norm.applied(&finite);
    let layout = match &cfg.large {
        Some((above, l)) if finite.len() > *above => l,
        _ => &cfg.layout,
    };
    let mut tally = Tally::default();
    for it in 0..cfg.iterations.max(1) {
        let _i = tracing::debug_span!("iteration", it).entered();
        cur = run_layout(
            field, &cur, layout, cfg.steps, control, &mut tally, progress,
        )?;
    }
    norm.invert(&mut cur);
    let skipped = nonfinite.len();
    cur.extend(nonfinite);
    Ok(CloudOutput {
        points: cur,
        flags: Vec::new(),
        preserves_order: matches!(layout, Layout::Whole),
        report: CloudReport {
            patches: tally.patches,
            steps_min: tally.steps_min,
            steps_max: tally.steps_max,
            steps_planned: control.planned(cfg.steps),
            points_processed: tally.processed / cfg.iterations.max(1) as usize,
            skipped_nonfinite: skipped,
            elapsed: started.elapsed(),
        },
    })
}

/// Denoises one patch; `origin` is its centre (see [`in_patch_frame`]).
fn run_patch<G: GradientField + ?Sized>(
    field: &G,
    noisy: &[Point3],
    origin: Point3,
    steps: u32,
    control: &StepControl,
) -> Result<(Vec<Point3>, u32)> {
    let mut cur = noisy.to_vec();
    if !control.may_start(0) {
        return Ok((cur, 0));
    }
    let done = in_patch_frame(field, &mut cur, origin, |cur| {
        let ctx = field.prepare(cur)?;
        run_steps(field, &ctx, cur, steps, control)
    })?;
    Ok((cur, done))
}

/// Runs `f` on `points` in the field's [`PatchFrame`]: translated by `−origin` (the patch's
/// centre) for a seed-frame field and back afterwards; as given for a cloud-frame one.
pub fn in_patch_frame<G: GradientField + ?Sized, T>(
    field: &G,
    points: &mut [Point3],
    origin: Point3,
    f: impl FnOnce(&mut [Point3]) -> Result<T>,
) -> Result<T> {
    if field.patch_frame() == PatchFrame::Cloud {
        return f(points);
    }
    let shift = |points: &mut [Point3], sign: f32| {
        for p in points.iter_mut() {
            for a in 0..3 {
                p[a] += sign * origin[a];
            }
        }
    };
    shift(points, -1.0);
    let out = f(points);
    shift(points, 1.0);
    out
}

fn run_layout<G: GradientField + ?Sized>(
    field: &G,
    pts: &[Point3],
    layout: &Layout,
    steps: u32,
    control: &StepControl,
    tally: &mut Tally,
    progress: &Progress,
) -> Result<Vec<Point3>> {
    let n = pts.len();
    match layout {
        Layout::Whole => {
            progress.add_total(1);
            // The cloud is in its unit-sphere frame: its centre is the origin already.
            let (out, done) = run_patch(field, pts, [0.0; 3], steps, control)?;
            tally.add(done, n);
            progress.tick();
            Ok(out)
        }
        Layout::FpsPatches {
            seeds_per_point,
            patch_size,
        } => {
            let n_seeds = ((seeds_per_point * n as f64).floor() as usize).max(1);
            let seeds = {
                let _s = tracing::debug_span!("fps_seeds", n_seeds).entered();
                farthest_point_sampling(pts, n_seeds)
            };
            let index = KnnIndex::new(pts);
            let k = (*patch_size).min(n);
            let seed_pts: Vec<Point3> = seeds.iter().map(|&i| pts[i]).collect();
            let nb = index.knn_batch(&seed_pts, k, false);
            progress.add_total(seeds.len() as u64);
            let results: Vec<(Vec<Point3>, u32)> = (0..seeds.len())
                .into_par_iter()
                .map(|s| {
                    let patch: Vec<Point3> = nb.row(s).iter().map(|&j| pts[j as usize]).collect();
                    // A seed's nearest neighbour is itself: the seed-centred frame of training.
                    let r = run_patch(field, &patch, seed_pts[s], steps, control);
                    progress.tick();
                    r
                })
                .collect::<Result<_>>()?;
            let mut all = Vec::with_capacity(seeds.len() * k);
            for (p, done) in &results {
                tally.add(*done, p.len());
                all.extend_from_slice(p);
            }
            let _s = tracing::debug_span!("fps_merge", from = all.len(), to = n).entered();
            let keep = farthest_point_sampling(&all, n);
            Ok(keep.into_iter().map(|i| all[i]).collect())
        }
        Layout::Clusters {
            cluster_size,
            inner,
            seed,
        } => {
            let k = n.div_ceil((*cluster_size).max(1));
            let labels = kmeans(pts, k, *seed, 50);
            let mut out = Vec::with_capacity(n);
            for c in 0..k {
                let part: Vec<Point3> = (0..n)
                    .filter(|&i| labels[i] == c as u32)
                    .map(|i| pts[i])
                    .collect();
                if part.is_empty() {
                    continue;
                }
                let cn = Normalization::unit_sphere(&part)?;
                let mut res = run_layout(
                    field,
                    &cn.applied(&part),
                    inner,
                    steps,
                    control,
                    tally,
                    progress,
                )?;
                cn.invert(&mut res);
                out.extend(res);
            }
            Ok(out)
        }
    }
}

/// Lloyd's k-means with k-means++ seeding (seeded, deterministic). Returns a cluster label per
/// point (`0..k`).
pub fn kmeans(points: &[Point3], k: usize, seed: u64, iterations: usize) -> Vec<u32> {
    let n = points.len();
    let k = k.clamp(1, n.max(1));
    if n == 0 {
        return Vec::new();
    }
    let mut rng = Rng::new(seed);
    let d2 = |a: &Point3, b: &[f64; 3]| {
        let d = [a[0] as f64 - b[0], a[1] as f64 - b[1], a[2] as f64 - b[2]];
        d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    };
    let to64 = |p: &Point3| [p[0] as f64, p[1] as f64, p[2] as f64];
    let mut centres = vec![to64(&points[rng.below(n)])];
    let mut best: Vec<f64> = points.iter().map(|p| d2(p, &centres[0])).collect();
    while centres.len() < k {
        let total: f64 = best.iter().sum();
        let pick = if total > 0.0 {
            let mut u = rng.uniform() * total;
            let mut idx = n - 1;
            for (i, &b) in best.iter().enumerate() {
                if u < b {
                    idx = i;
                    break;
                }
                u -= b;
            }
            idx
        } else {
            rng.below(n)
        };
        let c = to64(&points[pick]);
        for (b, p) in best.iter_mut().zip(points) {
            *b = b.min(d2(p, &c));
        }
        centres.push(c);
    }
    let mut labels = vec![0u32; n];
    for _ in 0..iterations {
        let new: Vec<u32> = points
            .par_iter()
            .map(|p| {
                let mut bi = 0;
                let mut bd = f64::INFINITY;
                for (ci, c) in centres.iter().enumerate() {
                    let d = d2(p, c);
                    if d < bd {
                        bd = d;
                        bi = ci;
                    }
                }
                bi as u32
            })
            .collect();
        let changed = new != labels;
        labels = new;
        let mut sum = vec![[0f64; 4]; k];
        for (p, &l) in points.iter().zip(&labels) {
            let s = &mut sum[l as usize];
            s[0] += p[0] as f64;
            s[1] += p[1] as f64;
            s[2] += p[2] as f64;
            s[3] += 1.0;
        }
        for (c, s) in centres.iter_mut().zip(&sum) {
            if s[3] > 0.0 {
                *c = [s[0] / s[3], s[1] / s[3], s[2] / s[3]];
            }
        }
        if !changed {
            break;
        }
    }
    labels
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backbone::SphereField;

    /// A toy field: pulls points towards the sphere of radius 0.5 about the model-frame origin.
    const SHRINK: SphereField = SphereField {
        name: "shrink",
        radius: 0.5,
        steps: 10,
        step0: 0.5,
        decay: 1.0,
    };

    fn noisy_sphere(n: usize, seed: u64) -> Vec<Point3> {
        let mut r = Rng::new(seed);
        (0..n)
            .map(|_| {
                let u = r.unit_vector();
                let rad = 3.0 * (1.0 + 0.05 * r.normal());
                [
                    (u[0] * rad + 7.0) as f32,
                    (u[1] * rad) as f32,
                    (u[2] * rad - 2.0) as f32,
                ]
            })
            .collect()
    }

    /// Spread of the distances to `c` (the input's bounding-box centre, the model-frame origin).
    fn radial_spread(p: &[Point3], c: [f64; 3]) -> f64 {
        let rs: Vec<f64> = p
            .iter()
            .map(|q| {
                ((q[0] as f64 - c[0]).powi(2)
                    + (q[1] as f64 - c[1]).powi(2)
                    + (q[2] as f64 - c[2]).powi(2))
                .sqrt()
            })
            .collect();
        let m = rs.iter().sum::<f64>() / rs.len() as f64;
        (rs.iter().map(|r| (r - m).powi(2)).sum::<f64>() / rs.len() as f64).sqrt()
    }

    #[test]
    fn paper_layouts_keep_count_and_denoise() {
        let pts = noisy_sphere(3000, 1);
        let c = Normalization::unit_sphere(&pts).unwrap().center;
        let before = radial_spread(&pts, c);
        for layout in [
            Layout::Whole,
            Layout::FpsPatches {
                seeds_per_point: 3.0 / 1000.0,
                patch_size: 1000,
            },
            Layout::Clusters {
                cluster_size: 1000,
                inner: Box::new(Layout::Whole),
                seed: 3,
            },
        ] {
            let cfg = PaperConfig {
                steps: 10,
                iterations: 2,
                layout: layout.clone(),
                large: None,
            };
            let out = run_paper(
                &SHRINK,
                &pts,
                &cfg,
                &StepControl::UNLIMITED,
                &Progress::default(),
            )
            .unwrap();
            assert_eq!(out.points.len(), pts.len(), "{layout:?}");
            assert_eq!(out.report.steps_min, 10);
            let after = radial_spread(&out.points, c);
            // Whole/FPS patches share the cloud frame: every point lands on one sphere.
            if !matches!(layout, Layout::Clusters { .. }) {
                assert!(after < 0.01 * before, "{layout:?}: {before} -> {after}");
            }
        }
        // A deadline in the past: nothing runs, the input comes back (as a set).
        let cfg = PaperConfig {
            steps: 10,
            iterations: 1,
            layout: Layout::Whole,
            large: None,
        };
        let ctl = StepControl {
            deadline: Some(Instant::now()),
            max_steps: None,
        };
        let out = run_paper(&SHRINK, &pts, &cfg, &ctl, &Progress::default()).unwrap();
        assert_eq!(out.report.steps_max, 0);
        for (a, b) in out.points.iter().zip(&pts) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn nonfinite_points_pass_through_and_empty_is_an_error() {
        let mut pts = noisy_sphere(500, 2);
        pts[10] = [f32::NAN, 0.0, 0.0];
        let cfg = PaperConfig {
            steps: 3,
            iterations: 1,
            layout: Layout::Whole,
            large: None,
        };
        let out = run_paper(
            &SHRINK,
            &pts,
            &cfg,
            &StepControl::UNLIMITED,
            &Progress::default(),
        )
        .unwrap();
        assert_eq!(out.points.len(), 500);
        assert_eq!(out.report.skipped_nonfinite, 1);
        assert!(out.points[499][0].is_nan());
        let e = run_paper(
            &SHRINK,
            &[[f32::INFINITY; 3]],
            &cfg,
            &StepControl::UNLIMITED,
            &Progress::default(),
        )
        .unwrap_err();
        assert!(matches!(e, Error::Empty { .. }));
    }

    #[test]
    fn kmeans_separates_blobs() {
        let mut r = Rng::new(5);
        let mut pts = Vec::new();
        for c in [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]] {
            for _ in 0..200 {
                pts.push([
                    (c[0] + r.normal()) as f32,
                    (c[1] + r.normal()) as f32,
                    (c[2] + r.normal()) as f32,
                ]);
            }
        }
        let l = kmeans(&pts, 3, 1, 50);
        for b in 0..3 {
            let first = l[b * 200];
            assert!(l[b * 200..(b + 1) * 200].iter().all(|&x| x == first));
        }
        let mut uniq = vec![l[0], l[200], l[400]];
        uniq.dedup();
        assert_eq!(uniq.len(), 3);
    }

    /// [`SHRINK`] declared as trained on seed-centred patches: it pulls each patch towards
    /// the sphere of radius 0.5 about the patch's centre instead of the frame's origin.
    struct SeedShrink;
    impl GradientField for SeedShrink {
        type Context = ();
        fn name(&self) -> &str {
            "seed-shrink"
        }
        fn default_steps(&self) -> u32 {
            SHRINK.default_steps()
        }
        fn step_size(&self, t: u32) -> f32 {
            SHRINK.step_size(t)
        }
        fn prepare(&self, noisy: &[Point3]) -> Result<()> {
            SHRINK.prepare(noisy)
        }
        fn step(&self, ctx: &(), cur: &mut [Point3], t: u32) -> Result<()> {
            SHRINK.step(ctx, cur, t)
        }
        fn patch_frame(&self) -> PatchFrame {
            PatchFrame::Seed
        }
    }

    /// SHRINK's steps on `pts` translated by −`origin`, translated back.
    fn shrunk_about(pts: &[Point3], origin: Point3, steps: u32) -> Vec<Point3> {
        let mut x: Vec<Point3> = pts
            .iter()
            .map(|p| [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]])
            .collect();
        for t in 0..steps {
            SHRINK.step(&(), &mut x, t).unwrap();
        }
        x.iter()
            .map(|p| [p[0] + origin[0], p[1] + origin[1], p[2] + origin[2]])
            .collect()
    }

    fn max_gap(a: &[Point3], b: &[Point3]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs()))
            .fold(0.0, f32::max)
    }

    #[test]
    fn seed_frame_fields_get_patches_centred_on_their_seed() {
        let patch: Vec<Point3> = noisy_sphere(300, 5)
            .iter()
            .map(|p| [p[0] * 0.1, p[1] * 0.1, p[2] * 0.1])
            .collect();
        let seed = patch[0];
        let want = shrunk_about(&patch, seed, 10);
        let (got, done) =
            run_patch(&SeedShrink, &patch, seed, 10, &StepControl::UNLIMITED).unwrap();
        assert_eq!(done, 10);
        assert!(max_gap(&got, &want) < 1e-5, "{}", max_gap(&got, &want));
        // A cloud-frame field ignores the centre: the same steps about the frame's origin.
        let (cloud, _) = run_patch(&SHRINK, &patch, seed, 10, &StepControl::UNLIMITED).unwrap();
        assert!(max_gap(&cloud, &shrunk_about(&patch, [0.0; 3], 10)) < 1e-6);
        assert!(max_gap(&cloud, &want) > 0.1);
        // The engine's tiles are centred on the bounding box of the points they own.
        let d = FieldDenoiser {
            field: Arc::new(SeedShrink),
            steps: 10,
            iterations: 1,
            tile: TileSpec::default(),
        };
        let owned = 200;
        let c = bbox_centre(&patch[..owned]);
        let want = shrunk_about(&patch, [c[0] as f32, c[1] as f32, c[2] as f32], 10);
        let mut points = patch.clone();
        let mut flags = vec![false; points.len()];
        let mut tile = Patch::new(&mut points, owned, &mut flags);
        d.denoise_patch(&mut tile, &StepControl::UNLIMITED).unwrap();
        assert!(
            max_gap(&points, &want) < 1e-5,
            "{}",
            max_gap(&points, &want)
        );
    }

    #[test]
    fn field_denoiser_through_engine_preserves_points() {
        let pts = noisy_sphere(5000, 3);
        let c = Normalization::unit_sphere(&pts).unwrap().center;
        let d = FieldDenoiser {
            field: Arc::new(SHRINK),
            steps: 10,
            iterations: 1,
            tile: TileSpec {
                max_owned: 1000,
                halo: 0.1,
                halo_neighbours: 0,
                min_points: 4,
            },
        };
        let m = EngineMethod {
            denoiser: Box::new(d),
            cfg: EngineConfig::default(),
        };
        let out = m
            .run(&pts, &StepControl::UNLIMITED, &Progress::default())
            .unwrap();
        assert!(out.preserves_order);
        assert_eq!(out.points.len(), pts.len());
        assert!(out.report.patches >= 5);
        // Each output point is its input point moved radially.
        for (a, b) in out.points.iter().zip(&pts) {
            let da = [a[0] - c[0] as f32, a[1] - c[1] as f32, a[2] - c[2] as f32];
            let db = [b[0] - c[0] as f32, b[1] - c[1] as f32, b[2] - c[2] as f32];
            let cross = [
                da[1] * db[2] - da[2] * db[1],
                da[2] * db[0] - da[0] * db[2],
                da[0] * db[1] - da[1] * db[0],
            ];
            let c = (cross[0].powi(2) + cross[1].powi(2) + cross[2].powi(2)).sqrt();
            assert!(c < 1e-3 * 9.0, "not radial: {a:?} {b:?}");
        }
        assert!(radial_spread(&out.points, c) < 0.01 * radial_spread(&pts, c));
        let ctl = StepControl {
            deadline: None,
            max_steps: Some(2),
        };
        let out = m.run(&pts, &ctl, &Progress::default()).unwrap();
        assert_eq!(out.report.steps_max, 2);
    }
}
