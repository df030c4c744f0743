//! [`ScanNet`]: the scan model's gradient steps, one small MLP per step.
//!
//! Step `s` maps the [`N_FEATURES`](super::features::N_FEATURES) features of a beam to its
//! range update in units of σ: `fc1 (F→H) → ReLU → fc2 (H→H) → ReLU → fc3 (H→1)`. Weight
//! names in the safetensors file: `step.{s}.fc{1,2,3}.{weight,bias}` (PyTorch layout,
//! weight `(out, in)`); metadata `format = "gpcd-scan/1"`, `steps`, `hidden`, `features`.

use super::features::N_FEATURES;
use crate::epilogue::Epilogue;
use crate::head_mlp::HeadMlp;
use crate::kernels::{Dense, Precision};
use crate::weights::WeightFile;
use gpcd_core::error::{Error, Result};
use rayon::prelude::*;

/// Value of the `format` metadata key.
pub const FORMAT: &str = "gpcd-scan/1";

/// One step's MLP: the layers (for the bf16 path through [`Dense`]) and the same weights as
/// one fused [`HeadMlp`] (the f32 path).
#[derive(Clone, Debug)]
pub struct StepNet {
    pub fc1: Dense,
    pub fc2: Dense,
    pub fc3: Dense,
    pub head: HeadMlp,
}

/// The steps of a scan model.
#[derive(Clone, Debug)]
pub struct ScanNet {
    pub steps: Vec<StepNet>,
    pub hidden: usize,
    /// The file's metadata (training command, seed, data, metrics).
    pub metadata: std::collections::BTreeMap<String, String>,
}

/// Rows per block of the batched forward pass.
const BLOCK: usize = 1024;

impl ScanNet {
    /// Loads a scan model from a parsed weight file.
    pub fn load(mut w: WeightFile) -> Result<ScanNet> {
        let what = "scan weights";
        w.require_format(FORMAT, what)?;
        let meta = w.metadata().clone();
        let bad = |m: String| Error::invalid(what, m);
        let num = |k: &str| w.metadata_number(k, what);
        let (steps, hidden, features) = (num("steps")?, num("hidden")?, num("features")?);
        if features != N_FEATURES || !(1..=8).contains(&steps) || !(1..=512).contains(&hidden) {
            return Err(bad(format!(
                "unsupported shape: steps {steps}, hidden {hidden}, features {features} (this build reads {N_FEATURES} features, 1–8 steps)"
            )));
        }
        let mut layer = |name: String, n_in: usize, n_out: usize| w.take_linear(&name, n_in, n_out);
        let mut out = Vec::with_capacity(steps);
        for s in 0..steps {
            let fc1 = layer(format!("step.{s}.fc1"), N_FEATURES, hidden)?;
            let fc2 = layer(format!("step.{s}.fc2"), hidden, hidden)?;
            let fc3 = layer(format!("step.{s}.fc3"), hidden, 1)?;
            let head = HeadMlp::new(
                N_FEATURES,
                hidden,
                (&fc1.weight, fc1.bias()),
                (&fc2.weight, fc2.bias()),
                (&fc3.weight, fc3.bias()),
            )?;
            out.push(StepNet {
                fc1,
                fc2,
                fc3,
                head,
            });
        }
        w.finish()?;
        Ok(ScanNet {
            steps: out,
            hidden,
            metadata: meta,
        })
    }

    /// Runs step `s` on `features` (`n × N_FEATURES`): one output (range update / σ) per row,
    /// and the instruction path that ran (`f32`: the fused head on AVX-512, AVX2 or scalar
    /// code; `bf16`: the layers' bf16 path where the CPU has one).
    pub fn forward(&self, s: usize, features: &[f32], prec: Precision) -> (Vec<f32>, &'static str) {
        let net = &self.steps[s];
        let n = features.len() / N_FEATURES;
        let h = self.hidden;
        let mut out = vec![0f32; n];
        if prec == Precision::F32 {
            let path = crate::head_mlp::HeadPath::detect();
            out.par_chunks_mut(BLOCK)
                .zip(features.par_chunks(BLOCK * N_FEATURES))
                .for_each(|(y, x)| net.head.forward_on(path, x, y));
            return (out, path.name());
        }
        out.par_chunks_mut(BLOCK)
            .zip(features.par_chunks(BLOCK * N_FEATURES))
            .for_each(|(y, x)| {
                let rows = y.len();
                let mut h1 = vec![0f32; rows * h];
                let mut h2 = vec![0f32; rows * h];
                net.fc1
                    .forward_prec(prec, x, N_FEATURES, rows, &mut h1, h, Epilogue::RELU);
                net.fc2
                    .forward_prec(prec, &h1, h, rows, &mut h2, h, Epilogue::RELU);
                net.fc3
                    .forward_prec(prec, &h2, h, rows, y, 1, Epilogue::LINEAR);
            });
        (out, "dense-bf16")
    }
}
