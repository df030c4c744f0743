//! [`FitNet`]: the surface-fit field's steps, one small MLP per step.
//!
//! Step `s` maps a point's features (its own [`N_FEATURES`], or with them its neighbours'
//! means over each pooling scale, [`pooled_width`]: the file's `features` and `pool` say
//! which) to the [`N_CANDIDATES`]
//! weights of its candidate moves: `fc1 (F→H) → ReLU → fc2 (H→H) → ReLU → fc3 (H→C)`. Weight names in the
//! safetensors file: `step.{s}.fc{1,2,3}.{weight,bias}` (PyTorch layout, weight
//! `(out, in)`); metadata `format = "gpcd-fit/1"`, `steps`, `hidden`, `features`,
//! `candidates` and, for a pooled model, `pool` (its scales, e.g. `16,63`; a file with
//! [`N_FEATURES_POOLED`] features and no `pool` pools over [`POOL_K`], as run q's) and, with a
//! second hop, `pool_hop2` (its neighbour count), with a third, `pool_hop3`.

use super::features::{N_CANDIDATES, N_FEATURES, N_FEATURES_POOLED, POOL_K, Pooling};
use crate::epilogue::Epilogue;
use crate::kernels::{Dense, Precision};
use crate::weights::WeightFile;
use gpcd_core::error::{Error, Result};
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Value of the `format` metadata key.
pub const FORMAT: &str = "gpcd-fit/1";

/// One step's layers.
#[derive(Clone, Debug)]
pub struct FitStep {
    pub fc1: Dense,
    pub fc2: Dense,
    pub fc3: Dense,
}

/// The steps of a surface-fit model.
#[derive(Clone, Debug)]
pub struct FitNet {
    pub steps: Vec<FitStep>,
    pub hidden: usize,
    /// Features per point: `pool.width()`.
    pub features: usize,
    /// What the steps read beside a point's own features ([`super::features::pool`]): no
    /// scales for a model that reads a point's own features only.
    pub pool: Pooling,
    /// The file's metadata (training command, seed, data, metrics).
    pub metadata: BTreeMap<String, String>,
}

/// Rows per block of the batched forward pass.
const BLOCK: usize = 512;

impl FitNet {
    /// Loads a model from a parsed weight file (checks the format and every tensor shape).
    pub fn load(mut w: WeightFile) -> Result<FitNet> {
        let what = "fit weights";
        w.require_format(FORMAT, what)?;
        let meta = w.metadata().clone();
        let bad = |m: String| Error::invalid(what, m);
        let num = |k: &str| w.metadata_number(k, what);
        let (steps, hidden) = (num("steps")?, num("hidden")?);
        let (features, candidates) = (num("features")?, num("candidates")?);
        let scales = match meta.get("pool") {
            Some(v) => v
                .split(',')
                .map(|k| k.trim().parse::<usize>())
                .collect::<std::result::Result<Vec<_>, _>>()
                .map_err(|e| bad(format!("pool {v:?}: {e}")))?,
            None if features == N_FEATURES_POOLED => vec![POOL_K],
            None => Vec::new(),
        };
        let hop = |key: &str| match meta.get(key) {
            Some(v) => v
                .trim()
                .parse::<usize>()
                .map_err(|e| bad(format!("{key} {v:?}: {e}"))),
            None => Ok(0),
        };
        let (hop2, hop3) = (hop("pool_hop2")?, hop("pool_hop3")?);
        if hop3 > 0 && hop2 == 0 {
            return Err(bad(format!(
                "pool_hop3 {hop3} without a second hop (pool_hop2)"
            )));
        }
        let pool = Pooling::with_hops(&scales, &[hop2, hop3]);
        pool.check().map_err(bad)?;
        if features != pool.width()
            || candidates != N_CANDIDATES
            || !(1..=16).contains(&steps)
            || !(1..=512).contains(&hidden)
        {
            return Err(bad(format!(
                "unsupported shape: steps {steps}, hidden {hidden}, features {features}, {pool}, candidates {candidates} (this build reads {N_FEATURES} features per point and as many per pooling scale and further hop, {N_CANDIDATES} candidates, 1–16 steps)"
            )));
        }
        let mut layer = |name: String, n_in: usize, n_out: usize| w.take_linear(&name, n_in, n_out);
        let mut out = Vec::with_capacity(steps);
        for s in 0..steps {
            out.push(FitStep {
                fc1: layer(format!("step.{s}.fc1"), features, hidden)?,
                fc2: layer(format!("step.{s}.fc2"), hidden, hidden)?,
                fc3: layer(format!("step.{s}.fc3"), hidden, N_CANDIDATES)?,
            });
        }
        w.finish()?;
        Ok(FitNet {
            steps: out,
            hidden,
            features,
            pool,
            metadata: meta,
        })
    }

    /// Whether the model reads pooled features ([`super::features::pool`]).
    pub fn pooled(&self) -> bool {
        self.pool.is_pooled()
    }

    /// Runs step `s` on `features` (`n × self.features`) into `alpha` (`n × N_CANDIDATES`,
    /// resized): the weights of each point's candidate moves.
    pub fn forward(&self, s: usize, features: &[f32], prec: Precision, alpha: &mut Vec<f32>) {
        let net = &self.steps[s];
        let f = self.features;
        let n = features.len() / f;
        let h = self.hidden;
        alpha.resize(n * N_CANDIDATES, 0.0);
        alpha
            .par_chunks_mut(BLOCK * N_CANDIDATES)
            .zip(features.par_chunks(BLOCK * f))
            .for_each(|(y, x)| {
                let rows = x.len() / f;
                let mut h1 = vec![0f32; rows * h];
                let mut h2 = vec![0f32; rows * h];
                net.fc1
                    .forward_prec(prec, x, f, rows, &mut h1, h, Epilogue::RELU);
                net.fc2
                    .forward_prec(prec, &h1, h, rows, &mut h2, h, Epilogue::RELU);
                net.fc3
                    .forward_prec(prec, &h2, h, rows, y, N_CANDIDATES, Epilogue::LINEAR);
            });
    }
}
