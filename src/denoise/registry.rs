//! Method names → denoisers. The CLI (`--method`), the daemon config and the benches all
//! build methods here, so adding a method is one entry in [`build`] and [`METHODS`].

use crate::denoise::Denoiser;
use crate::denoise::laplacian::Laplacian;
use crate::error::{Error, Result};
use crate::model::protocol::{CloudMethod, EngineMethod, Protocol};
use std::path::PathBuf;

/// A method request: its name plus optional weights and `key=value` parameters.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MethodSpec {
    /// Method name, e.g. `laplacian`, `score`, `gpcd-psr`.
    pub name: String,
    /// Weights file overriding the method's default, for learned methods.
    pub weights: Option<PathBuf>,
    /// Method parameters as `key=value` strings (units documented per method).
    pub params: Vec<(String, String)>,
}

impl MethodSpec {
    /// A spec with just a name.
    pub fn named(name: &str) -> Self {
        MethodSpec {
            name: name.to_string(),
            ..MethodSpec::default()
        }
    }

    /// Parameter `key` parsed as `T`, or `default` when absent.
    pub fn param<T: std::str::FromStr>(&self, key: &str, default: T) -> Result<T> {
        match self.params.iter().rev().find(|(k, _)| k == key) {
            None => Ok(default),
            Some((_, v)) => v.parse().map_err(|_| {
                Error::invalid(
                    format!("{}.{key}", self.name),
                    format!("cannot parse {v:?}"),
                )
            }),
        }
    }
}

/// Every method name [`build`] knows, with a one-line description.
pub const METHODS: &[(&str, &str)] = &[
    (
        "laplacian",
        "Laplacian smoothing towards the k-NN centroid (k=10, lambda=0.5, iterations=3)",
    ),
    (
        "score",
        "Score-based gradient field (Luo & Hu 2021, published weights; steps=30, iterations=1, precision=f32|bf16, tile=2000, halo=0.1)",
    ),
    (
        "psr",
        "PSR gradient field (Chen et al. 2022, published weights; steps=50, iterations=1, precision=f32|bf16, tile=10000, halo=0.1)",
    ),
];

/// Builds the denoiser named by `spec`.
pub fn build(spec: &MethodSpec) -> Result<Box<dyn Denoiser>> {
    match spec.name.as_str() {
        "laplacian" => Ok(Box::new(Laplacian {
            k: spec.param("k", 10)?,
            lambda: spec.param("lambda", 0.5)?,
            iterations: spec.param("iterations", 3)?,
        })),
        "score" | "psr" => crate::model::methods::build_denoiser(spec)?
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
/// [`Engine`]: crate::denoise::Engine
pub fn build_cloud(spec: &MethodSpec, protocol: Protocol) -> Result<Box<dyn CloudMethod>> {
    if protocol == Protocol::Paper
        && let Some(m) = crate::model::methods::build_paper(spec)?
    {
        return Ok(m);
    }
    Ok(Box::new(EngineMethod {
        denoiser: build(spec)?,
        cfg: crate::denoise::EngineConfig::default(),
    }))
}
