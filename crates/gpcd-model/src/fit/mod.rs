//! `gpcd-fit`: a learned few-step gradient field of our own design for object clouds and
//! surface scans in any unit.
//!
//! Each step moves every point by a learned mix of classical surface-fit moves: per point,
//! [`features`] fits jets (quadric height functions over PCA frames) to its 16, 32 and 64
//! nearest current points and to its 64 nearest points of a 1-in-8 subsample (the coarse
//! scale, which sees past noise that is thick against the spacing), and one small MLP per
//! step ([`net::FitNet`]) maps the fits' dimensionless, rotation-invariant features (for a
//! model trained with pooling, also the mean of its 16 (and, with more scales, more)
//! nearest neighbours' features, [`features::pool`]) to
//! weights `α` of eighteen candidate moves (per scale onto the jet, onto the PCA plane,
//! towards the centroid within the tangent plane and onto the nearer residual mode; back
//! towards the noisy input; towards the centroid of the 8 nearest points). The move `Σ α_c · candidate_c` is bounded by `bound` times the
//! point's RMS distance to its 16 nearest neighbours. Steps run until one's mean move over the
//! tile's owned points is below [`STOP_BELOW`] local spacings (one step at low noise, up to all
//! at thick noise); the last step moves no halo point unless the passes follow (or the model
//! pools its neighbours' features: its tables hold owned and halo points together). After the
//! steps, tangential UniNet
//! passes (`uninet=on`; [`UNINET_WEIGHTS`], trained on these steps' outputs, run as its file
//! says: 4 passes) slide the points along the surface towards even spacing.
//!
//! Because every input is a ratio of lengths and every output a combination of vectors
//! measured on the cloud, the field is equivariant to rotation, translation and uniform
//! scaling: the same weights run on unit-sphere objects and on scans in metres or feet.
//! The trainers are `gpcd train fit` (crates/gpcd-train/src/fit_field.rs) and, for the
//! passes' UniNet, `gpcd train fit-uninet` (crates/gpcd-train/src/fit_uninet.rs); the shipped weights are
//! models/gpcd-fit.safetensors (model card beside them).

pub mod features;
pub mod net;

use crate::kernels::Precision;
use crate::methods::{non_negative, on_off};
use crate::weights::WeightFile;
use features::{K_MAX, N_CANDIDATES};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_denoise::{Denoiser, MethodSpec, Patch, PatchReport, StepControl, TileSpec};
use net::FitNet;
use rayon::prelude::*;

/// Parameter keys of `gpcd-fit`.
pub const PARAMS: &[&str] = &[
    "steps",
    "bound",
    "precision",
    "tile",
    "halo",
    "halo_neighbours",
    "uninet",
    "uninet_weights",
    "uninet_step",
    "uninet_passes",
    "uninet_passes_low",
    "uninet_low_below",
    "uninet_bound",
    "stop_below",
    "stop_ratio",
    "stop_floor",
    "coarse_draws",
    "pool_halo",
];

/// The UniNet of the tangential passes unless `uninet_weights` names another: ours, trained
/// on this field's own steps (`gpcd train fit-uninet`, models/uninet-fit.md). Its file says
/// how it was trained to run (4 passes, at most 0.75 local spacings in all), which are the
/// defaults of `uninet_passes` / `uninet_bound`.
pub const UNINET_WEIGHTS: &str = "embedded:uninet-fit.safetensors";

/// Passes of the tangential UniNet after the steps for a UniNet file that does not say
/// (the earlier default with `uninet-psr`: 3 passes beat 1 on held-out shapes).
pub const UNINET_PASSES: usize = 3;

/// Default of `uninet_passes_low`: UniNet passes after a run the stop rule ended after its
/// first step, that step having moved the points less than [`UNINET_LOW_BELOW`] local
/// spacings (noise thin against the spacing: the points are nearly even already, and the
/// passes trained for thick noise overshoot). Chosen on the held-out shapes (10K, 1 %, four
/// passes / three / two / one: CD 2.382 / 2.341 / 2.310 / 2.312, uniformity 2.685 / 2.463 /
/// 2.356 / 2.487 ×1e3; BENCHMARKS.md, "Fewer UniNet passes where the noise is thin").
pub const UNINET_PASSES_LOW: usize = 2;

/// Default of `uninet_low_below` (local spacings): below the stop rule's 0.3, so that clouds
/// at 2 % whose first step already stops keep the full passes (held-out shapes, 10K: 0.3 /
/// 0.25 / 0.2 / 0.15 gave CD 2.310 / 2.319 / 2.317 / 2.365 at 1 % and 3.359 / 3.344 / 3.344 /
/// 3.344 at 2 %, where four passes everywhere give 3.344). Its default is capped at
/// `stop_below` (a run that a first step of that size does not stop is not thin noise): with
/// the default stop rule since the twenty-second sitting (0.2) it is 0.2.
pub const UNINET_LOW_BELOW: f64 = 0.25;

/// Default of `stop_below`: no further step runs once a step's mean move over the tile's
/// owned points is below this many local spacings (RMS distance to the 16 nearest neighbours), and with it every
/// trained step may run (4 for the shipped weights). Low noise against the spacing moves
/// points little and a further step there costs more CD than it gains; thick noise in a
/// dense cloud (50K points, 3 %) still moves them 0.26–0.36 spacings in the second step and
/// gains from a third. Chosen on the held-out shapes for run f's weights (10K: 0.25 /
/// 0.3 / 0.35 gave CD 2.397 / 2.382 / 2.382 at 1 %, 3.458 / 3.344 / 3.344 at 2 %; 50K at 3 %:
/// up to 4 steps 1.522 against 1.622 for at most 2; BENCHMARKS.md); for run h (shipped since
/// 2026-12-24) 0.25 / 0.2 gave 10K CD 2.137 / 2.157, 3.104 / 3.132, 4.161 / 4.175 against
/// 2.139 / 3.150 / 4.146, kept with [`STOP_RATIO`]. For run k with four coarse draws
/// (twenty-second sitting) 0.2 with a [`STOP_RATIO`] of 0.1: held-out 10K CD 2.085 / 2.912 /
/// 3.898 against 2.090 / 2.991 / 3.950 with 0.3 and 0.35 (0.25: 2.087 / 2.937 / 3.898; 0.15:
/// 2.156 / 2.912 / 3.898), 50K 0.529 / 0.816 / 1.386 against 0.544 / 0.832 / 1.404 (BENCHMARKS.md,
/// "A stop rule for run k"); re-checked for run q (pooled features, shipped 2026-12-25) on the same
/// shapes: 0.25 gave 2.072 / 2.908 / 3.679 against 2.065 / 2.880 / 3.679. Surveys keep 0.3 and 0.35
/// ([`crate::registry::SURVEY_PARAMS`]).
pub const STOP_BELOW: f64 = 0.2;

/// Default of `stop_ratio`: a step after the first that moved less than `stop_below` ends the
/// run only if it also moved less than this fraction of the step before it. A field that
/// converges in one or two steps shrinks its moves four- to eightfold per step; one still
/// working through thick noise in a dense cloud (not cut by its bound: `bound=3` changes
/// nothing there) halves them and still gains from the next step. 0 = the move alone decides
/// (the rule before this parameter). Chosen on the held-out shapes for run h (50K, 3 %: CD 1.769 without, 1.658 with 0.35, 1.675 with
/// 0.45, 1.648 with every step; 10K 1 / 2 / 3 %: 2.139 / 3.150 / 4.146 without, 2.139 /
/// 3.129 / 4.158 with 0.35; BENCHMARKS.md, "Run h"). For run k, 0.1 with a [`STOP_BELOW`]
/// of 0.2 (its wider steps still gain from a third and fourth step at 2 and 3 %: held-out 10K
/// with 0.3 as before, ratio 0.35 / 0.2 / 0.1 / 0.01 gave 2 % CD 2.991 / 2.983 / 2.973 /
/// 2.973, 3 % 3.950 / 3.904 / 3.898 / 3.898).
pub const STOP_RATIO: f64 = 0.1;

/// Default of `stop_floor` (local spacings): a step after the first that moved less than this
/// ends the run, however little its move shrank against the step before. With [`STOP_RATIO`]
/// 0.1 alone, thin noise (a first step of 0.20–0.26 spacings, then 0.02–0.05 per step: 13 of
/// the 24 held-out clouds at 10K 1 %) ran all four steps for moves of a few hundredths of a
/// spacing. Chosen on the held-out shapes (10K 1 / 2 / 3 %, CD ×1e4: 0 / 0.05 / 0.1 gave 2.085 /
/// 2.912 / 3.898, 2.082 / 2.917 / 3.899, 2.081 / 2.944 / 3.913; uniformity ×1e3 at 0.05 2.24 /
/// 4.97 / 9.00 against 2.30 / 5.11 / 9.10; 20K 1 / 1.5 % 1.217 / 1.423 against 1.213 / 1.419),
/// and for speed: a 10K torus at 2 % runs two steps instead of four (BENCHMARKS.md, "A stop rule
/// for run k").
pub const STOP_FLOOR: f64 = 0.05;

/// Default of `coarse_draws`: each step's move is the mean of the moves the field gives with this
/// many draws of its coarse subsample (draw 0 the one it was trained on). Chosen on held-out
/// shapes (valset-h, preserve; CD ×1e4): 10K 1 / 2 / 3 % 2.099 / 3.034 / 4.003 with one draw,
/// 2.090 / 2.991 / 3.950 with 4, 2.088 / 2.983 / 3.961 with 8; 50K 0.550 / 0.854 / 1.464 →
/// 0.544 / 0.832 / 1.404 with 4 (BENCHMARKS.md, "Four draws of the coarse subsample"). Each
/// further draw costs one coarse k-NN, the coarse scale's fit
/// ([`features::redraw_coarse_inputs`]) and a forward pass per step; surveys keep one
/// ([`crate::registry::SURVEY_PARAMS`]).
pub const COARSE_DRAWS: usize = 4;

/// Default of `halo_neighbours`: the halo reaches no farther than the distance at which a
/// typical point has this many neighbours. One step's widest view is the coarse scale, the
/// [`K_MAX`] nearest points of a 1-in-[`features::COARSE_STRIDE`] subsample (about 512
/// points' area).
pub const HALO_NEIGHBOURS: usize = 512;

/// The surface-fit field as a [`Denoiser`].
pub struct FitDenoiser {
    pub net: FitNet,
    /// Steps run (≤ the model's).
    pub steps: usize,
    /// Largest move per step, in units of the point's RMS distance to its 16 nearest
    /// neighbours.
    pub bound: f32,
    pub precision: Precision,
    /// Most owned points per engine tile.
    pub tile: usize,
    /// Halo width as a fraction of the tile's largest extent.
    pub halo: f32,
    /// The halo's cap in neighbours ([`TileSpec::halo_neighbours`]; 0 = none).
    pub halo_neighbours: usize,
    /// Where the weights came from (for `gpcd methods` and logs).
    pub source: String,
    /// The tangential UniNet pass after the steps (`uninet=on`, the default; measured
    /// better in CD, P2M and uniformity on held-out shapes, models/gpcd-fit.md): GPCD++'s
    /// uniformity step on this field, points slide along the surface towards even spacing.
    pub uniform: Option<crate::scan::uniform::TangentialUniNet>,
    /// The same UniNet with `uninet_passes_low` passes ([`UNINET_PASSES_LOW`]), run instead
    /// when the stop rule ends a patch's run after a first step that moved less than
    /// `low_below` spacings.
    pub uniform_low: Option<crate::scan::uniform::TangentialUniNet>,
    /// No further step runs once a step's mean move over the owned points is below this
    /// many local spacings ([`STOP_BELOW`]; 0 = always run `steps`).
    pub stop_below: f64,
    /// A later step below `stop_below` stops the run only when it moved less than this
    /// fraction of the previous step ([`STOP_RATIO`]; 0 = the move alone decides), or less
    /// than `stop_floor` spacings ([`STOP_FLOOR`]).
    pub stop_ratio: f64,
    /// A later step that moved less than this many local spacings stops the run whatever
    /// the step before it moved ([`STOP_FLOOR`]; 0 = the ratio alone decides).
    pub stop_floor: f64,
    /// `uniform_low` runs when the first step's mean move was below this (and the stop
    /// rule ended the run there).
    pub low_below: f64,
    /// Coarse subsamples each step's move is averaged over (`coarse_draws`, [`COARSE_DRAWS`]; 1 = the one
    /// the field was trained on; each further one costs a coarse k-NN, the coarse fit and a forward
    /// pass).
    pub coarse_draws: usize,
    /// For a model with pooled features: compute a tile's owned and halo points in one table
    /// (`pool_halo=on`, the default), so an owned point's pooled features read its halo
    /// neighbours as in training, at the cost of the halo's moves in the last step too; `off`
    /// computes the owned points alone (halo neighbours left out of their pooling) and lets
    /// the last step skip the halo, as for a model without pooling (surveys,
    /// [`crate::registry::SURVEY_PARAMS`]).
    pub pool_halo: bool,
}

impl FitDenoiser {
    /// Builds from `spec` (`--weights`: the model file; default: the embedded
    /// models/gpcd-fit.safetensors, or `$GPCD_MODELS_DIR/gpcd-fit.safetensors` when set).
    pub fn from_spec(spec: &MethodSpec) -> Result<FitDenoiser> {
        spec.check_keys(PARAMS)?;
        let (file, source) = match &spec.weights {
            Some(p) => (WeightFile::open(p)?, p.display().to_string()),
            None => {
                let path = crate::shipped::default_file(crate::shipped::GPCD_FIT.name)?;
                (WeightFile::open(&path)?, path.display().to_string())
            }
        };
        Self::from_file(file, source, spec)
    }

    /// Builds from an opened weight file with the parameters of `spec`.
    pub fn from_file(file: WeightFile, source: String, spec: &MethodSpec) -> Result<FitDenoiser> {
        let net = FitNet::load(file)?;
        let stop_below = non_negative(
            spec,
            "stop_below",
            STOP_BELOW,
            " (0 = always run every step)",
        )?;
        // With the stop rule every trained step may run (the rule ends the run); without
        // it, the trainer's choice (`default_steps`: the lowest mean validation CD).
        let default_steps = if stop_below > 0.0 {
            net.steps.len()
        } else {
            net.metadata
                .get("default_steps")
                .and_then(|v| v.parse().ok())
                .unwrap_or(net.steps.len())
                .min(net.steps.len())
        };
        let steps: usize = spec.param("steps", default_steps)?;
        if steps == 0 || steps > net.steps.len() {
            return Err(Error::invalid(
                "steps",
                format!("{steps}: this model has 1..={} steps", net.steps.len()),
            ));
        }
        let bound: f32 = spec.param("bound", 2.0f32)?;
        if !(bound.is_finite() && bound > 0.0) {
            return Err(Error::invalid(
                "bound",
                format!("{bound}: must be a positive number"),
            ));
        }
        let precision = match spec.param("precision", "f32".to_string())?.as_str() {
            "f32" => Precision::F32,
            "bf16" => Precision::Bf16,
            p => return Err(Error::invalid("precision", format!("{p:?}: f32 or bf16"))),
        };
        let tile: usize = spec.param("tile", 20_000usize)?;
        let halo: f32 = spec.param("halo", 0.1f32)?;
        let halo_neighbours: usize = spec.param("halo_neighbours", HALO_NEIGHBOURS)?;
        if tile < 100 || !(halo.is_finite() && (0.0..=1.0).contains(&halo)) {
            return Err(Error::invalid(
                "tile/halo",
                format!("tile {tile} (≥ 100), halo {halo} (0–1)"),
            ));
        }
        let uniform = if on_off(spec, "uninet", true)? {
            Some(crate::scan::uniform::TangentialUniNet::from_spec(
                spec,
                UNINET_WEIGHTS,
                UNINET_PASSES,
            )?)
        } else {
            None
        };
        // An explicit `uninet_passes` holds for every run unless `uninet_passes_low` says
        // otherwise.
        let passes_given = spec.params.iter().any(|(k, _)| k == "uninet_passes");
        let uniform_low = match &uniform {
            Some(u) => {
                let low: usize = spec.param(
                    "uninet_passes_low",
                    if passes_given {
                        u.passes
                    } else {
                        UNINET_PASSES_LOW.min(u.passes)
                    },
                )?;
                if low > 8 {
                    return Err(Error::invalid(
                        "uninet_passes_low",
                        format!("{low}: at most 8"),
                    ));
                }
                Some(crate::scan::uniform::TangentialUniNet {
                    passes: low,
                    ..u.clone()
                })
            }
            None => None,
        };
        let stop_ratio = non_negative(
            spec,
            "stop_ratio",
            STOP_RATIO,
            " (0 = the move alone decides)",
        )?;
        let low_below = non_negative(
            spec,
            "uninet_low_below",
            UNINET_LOW_BELOW.min(stop_below),
            "",
        )?;
        let coarse_draws: usize = spec.param("coarse_draws", COARSE_DRAWS)?;
        if !(1..=16).contains(&coarse_draws) {
            return Err(Error::invalid(
                "coarse_draws",
                format!("{coarse_draws}: 1 to 16"),
            ));
        }
        let stop_floor = non_negative(spec, "stop_floor", STOP_FLOOR, "")?;
        let pool_halo = on_off(spec, "pool_halo", true)?;
        Ok(FitDenoiser {
            pool_halo,
            coarse_draws,
            stop_below,
            stop_ratio,
            stop_floor,
            low_below,
            uniform,
            uniform_low,
            net,
            steps,
            bound,
            precision,
            tile,
            halo,
            halo_neighbours,
            source,
        })
    }

    /// Runs step `s` on all of `points` in place, given the noisy positions they started
    /// from. Returns the mean move relative to the local spacing.
    pub fn step(
        &self,
        s: usize,
        points: &mut [Point3],
        noisy: &[Point3],
        buf: &mut StepBuffers,
    ) -> f64 {
        let mut moves = Vec::with_capacity(points.len());
        let moved = self.moves(s, points, noisy, 0..points.len(), buf, &mut moves);
        apply(points, &moves);
        moved / points.len().max(1) as f64
    }

    /// The moves of step `s` for the points of `range`, from the positions before the step
    /// (all of `points` are neighbours) and the noisy positions they started from (same
    /// length): appended to `moves` (cloud units). Returns the sum over the range of each
    /// move's length relative to the point's local spacing.
    pub fn moves(
        &self,
        s: usize,
        points: &[Point3],
        noisy: &[Point3],
        range: std::ops::Range<usize>,
        buf: &mut StepBuffers,
        moves: &mut Vec<[f32; 3]>,
    ) -> f64 {
        let counted = range.len();
        self.moves_counting(s, points, noisy, range, counted, buf, moves)
    }

    /// [`Self::moves`], returning the sum over the range's first `counted` points only.
    #[allow(clippy::too_many_arguments)]
    fn moves_counting(
        &self,
        s: usize,
        points: &[Point3],
        noisy: &[Point3],
        range: std::ops::Range<usize>,
        counted: usize,
        buf: &mut StepBuffers,
        moves: &mut Vec<[f32; 3]>,
    ) -> f64 {
        if range.is_empty() {
            return 0.0;
        }
        let mut nb = features::neighbourhoods_of(points, range);
        let unit = features::unit_lengths(&nb.fine);
        let bound = self.bound;
        let start = moves.len();
        moves.resize(start + unit.len(), [0.0; 3]);
        let share = 1.0 / self.coarse_draws as f32;
        for draw in 0..self.coarse_draws {
            if draw == 0 {
                features::inputs(
                    points,
                    noisy,
                    &nb,
                    &mut buf.features,
                    &mut buf.candidates,
                    &mut buf.references,
                );
            } else {
                nb.redraw_coarse(points, draw as u64);
                features::redraw_coarse_inputs(
                    points,
                    &nb,
                    &buf.references,
                    &mut buf.features,
                    &mut buf.candidates,
                );
            }
            let x = if self.net.pooled() {
                let (refs, f, pooling) = (&buf.references, &buf.features, &self.net.pool);
                if draw == 0 {
                    features::pool(&nb, refs, f, pooling, &mut buf.pooled);
                } else {
                    // A redraw changes the coarse scale's columns only.
                    features::repool_coarse(&nb, refs, f, pooling, &mut buf.pooled);
                }
                &buf.pooled
            } else {
                &buf.features
            };
            self.net.forward(s, x, self.precision, &mut buf.alpha);
            let (alpha, cand) = (&buf.alpha, &buf.candidates);
            moves[start..]
                .par_iter_mut()
                .enumerate()
                .with_min_len(1024)
                .for_each(|(r, d)| {
                    let m = features::mix(
                        &alpha[r * N_CANDIDATES..(r + 1) * N_CANDIDATES],
                        &cand[r * N_CANDIDATES * 3..(r + 1) * N_CANDIDATES * 3],
                        bound * unit[r],
                    );
                    for a in 0..3 {
                        d[a] += share * m[a];
                    }
                });
        }
        moves[start..start + counted.min(unit.len())]
            .par_iter()
            .enumerate()
            .with_min_len(1024)
            .map(|(r, d)| {
                if unit[r] > 0.0 {
                    ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() / unit[r]) as f64
                } else {
                    0.0
                }
            })
            .sum()
    }

    /// The stop rule: no further step after one whose mean move over the owned points was
    /// `moved` local spacings, the step before it `previous`.
    pub fn stops_after(&self, moved: f64, previous: Option<f64>) -> bool {
        moved < self.stop_below
            && (self.stop_ratio <= 0.0
                || previous.is_none_or(|p| moved < self.stop_ratio * p || moved < self.stop_floor))
    }
}

/// Adds `moves[i]` to `points[i]` (the first `moves.len()` points).
fn apply(points: &mut [Point3], moves: &[[f32; 3]]) {
    for (p, d) in points.iter_mut().zip(moves) {
        for a in 0..3 {
            p[a] += d[a];
        }
    }
}

/// Buffers reused between steps: the rows' features, candidates and references
/// ([`features::inputs`]), their pooled features for a model that reads them
/// ([`features::pool`]) and the network's candidate weights.
#[derive(Default)]
pub struct StepBuffers {
    pub features: Vec<f32>,
    pub pooled: Vec<f32>,
    pub candidates: Vec<f32>,
    pub references: Vec<features::Reference>,
    pub alpha: Vec<f32>,
}

impl Denoiser for FitDenoiser {
    fn name(&self) -> &str {
        "gpcd-fit"
    }

    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            max_owned: self.tile,
            halo: self.halo,
            halo_neighbours: self.halo_neighbours,
            min_points: K_MAX,
        }
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let planned = control.planned(self.steps as u32);
        let n = patch.points.len();
        let _span = tracing::debug_span!("gpcd_fit", points = n, steps = planned).entered();
        let mut done = 0u32;
        if n < K_MAX {
            return Ok(PatchReport {
                steps_done: 0,
                steps_planned: self.steps as u32,
            });
        }
        let noisy = patch.points.to_vec();
        let owned = patch.n_owned.min(n);
        let mut buf = StepBuffers::default();
        let mut moves = Vec::with_capacity(n);
        let mut stopped_first = false;
        let mut previous: Option<f64> = None;
        while done < planned && control.may_start(done) {
            let t = std::time::Instant::now();
            // The owned points' moves decide whether another step runs; the halo's are
            // needed only by that step and by the UniNet pass, so a tile's last step
            // without the pass skips them.
            moves.clear();
            let s = done as usize;
            let moved = if self.net.pooled() && self.pool_halo {
                // One table over owned and halo points: an owned point's pooled features read
                // its neighbours in the halo too, as in training, where a cloud is one table.
                self.moves_counting(s, patch.points, &noisy, 0..n, owned, &mut buf, &mut moves)
            } else {
                self.moves(s, patch.points, &noisy, 0..owned, &mut buf, &mut moves)
            } / owned.max(1) as f64;
            let stop = self.stops_after(moved, previous);
            let last = stop || done + 1 >= planned;
            if moves.len() < n && (!last || self.uniform.is_some()) {
                self.moves(s, patch.points, &noisy, owned..n, &mut buf, &mut moves);
            }
            apply(patch.points, &moves);
            tracing::debug!(
                step = done,
                mean_move_per_spacing = moved,
                moved_points = moves.len(),
                ms = t.elapsed().as_secs_f64() * 1e3,
                "gpcd-fit step"
            );
            done += 1;
            previous = Some(moved);
            if stop {
                stopped_first = done == 1 && moved < self.low_below;
                break;
            }
        }
        // Thin noise (the rule stopped the run after a small first step) takes fewer passes.
        let uniform = if stopped_first {
            self.uniform_low.as_ref()
        } else {
            self.uniform.as_ref()
        };
        if let Some(u) = uniform
            && done > 0
        {
            u.apply(patch.points, None, control)?;
        }
        Ok(PatchReport {
            steps_done: done,
            steps_planned: self.steps as u32,
        })
    }
}
