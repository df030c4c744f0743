//! Method names → denoisers. The CLI (`--method`), the daemon config and the benches all
//! build methods here, so adding a method is one entry in [`build`] and [`METHODS`].

use crate::denoise::Denoiser;
use crate::denoise::classical::{Bilateral, Jet, RadiusOutliers, Resample, StatisticalOutliers};
use crate::denoise::laplacian::Laplacian;
use crate::error::{Error, Result};
use crate::model::protocol::{CloudMethod, EngineMethod, Protocol};
use std::path::{Path, PathBuf};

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
    /// The file a parameter value names, if it names one: it contains a path separator or
    /// ends in `.safetensors` (e.g. `backbone_weights=models/psr-scratch.safetensors`).
    pub fn path_param(value: &str) -> Option<&Path> {
        (value.contains(['/', '\\']) || value.ends_with(".safetensors")).then(|| Path::new(value))
    }

    /// `key-value` for folder names and labels; a value that names a file
    /// ([`Self::path_param`]) contributes its file stem only.
    pub fn param_label(key: &str, value: &str) -> String {
        let v = Self::path_param(value)
            .and_then(Path::file_stem)
            .map_or(value.into(), |s| s.to_string_lossy().into_owned());
        format!("{key}-{v}")
    }

    /// A spec with just a name.
    pub fn named(name: &str) -> Self {
        MethodSpec {
            name: name.to_string(),
            ..MethodSpec::default()
        }
    }

    /// Parses `name[:key=value,...]` (the command-line and bench form, e.g.
    /// `laplacian:k=4,iterations=3`); the key `weights` sets [`MethodSpec::weights`].
    pub fn parse(text: &str) -> Result<Self> {
        let (name, rest) = text.split_once(':').unwrap_or((text, ""));
        let name = name.trim();
        if name.is_empty() || name.contains('=') {
            return Err(Error::invalid(
                "method",
                format!("{text:?} is not name[:key=value,...]"),
            ));
        }
        let mut spec = MethodSpec::named(name);
        for kv in rest.split(',').filter(|x| !x.trim().is_empty()) {
            let Some((k, v)) = kv.split_once('=') else {
                return Err(Error::invalid(
                    "method",
                    format!("parameter {kv:?} in {text:?} is not key=value"),
                ));
            };
            let (k, v) = (k.trim(), v.trim());
            if k == "weights" {
                spec.weights = Some(PathBuf::from(v));
            } else {
                spec.params.push((k.to_string(), v.to_string()));
            }
        }
        Ok(spec)
    }

    /// Parses a comma-separated list of [`MethodSpec::parse`] forms, where a `key=value`
    /// item continues the method before it: `psr,gpcd-psr:weights=u.safetensors,steps=40`.
    pub fn parse_list(text: &str) -> Result<Vec<Self>> {
        let mut items: Vec<String> = Vec::new();
        for part in text.split(',') {
            match items.last_mut() {
                Some(last) if part.contains('=') && !part.contains(':') => {
                    last.push(',');
                    last.push_str(part);
                }
                _ => items.push(part.to_string()),
            }
        }
        items.iter().map(|t| MethodSpec::parse(t)).collect()
    }

    /// Parameter `key` parsed as `T`, or `default` when absent.
    pub fn param<T: std::str::FromStr>(&self, key: &str, default: T) -> Result<T> {
        Ok(self.param_opt(key)?.unwrap_or(default))
    }

    /// Parameter `key` parsed as `T`, or `None` when absent (the last occurrence wins).
    pub fn param_opt<T: std::str::FromStr>(&self, key: &str) -> Result<Option<T>> {
        match self.params.iter().rev().find(|(k, _)| k == key) {
            None => Ok(None),
            Some((_, v)) => v.parse().map(Some).map_err(|_| {
                Error::invalid(
                    format!("{}.{key}", self.name),
                    format!("cannot parse {v:?}"),
                )
            }),
        }
    }

    /// Fails when a parameter other than `allowed` was given (catches typos such as
    /// `sigma=` for `sigma_d=`).
    pub fn check_keys(&self, allowed: &[&str]) -> Result<()> {
        match self
            .params
            .iter()
            .find(|(k, _)| !allowed.contains(&k.as_str()))
        {
            None => Ok(()),
            Some((k, _)) => Err(Error::invalid(
                format!("{}.{k}", self.name),
                format!("unknown parameter (known: {})", allowed.join(", ")),
            )),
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
        "bilateral",
        "bilateral filter along PCA normals (k=20, sigma_d=, sigma_n= [cloud units; auto from spacing], iterations=3)",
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
        "Score-based gradient field (Luo & Hu 2021, published weights; steps=30, iterations=1, precision=f32|bf16, tile=2000, halo=0.1)",
    ),
    (
        "psr",
        "PSR gradient field (Chen et al. 2022, published weights; steps=50, iterations=1, precision=f32|bf16, tile=10000, halo=0.1)",
    ),
    (
        "gpcd-psr",
        "GPCD++(PSR): PSR steps + UniNet from step 0; under --protocol paper, a dense-cloud rule only if the UniNet file carries one or dense_above= / dense_activation= are given (--weights = UniNet, default models/uninet-psr.safetensors; backbone_weights=, activation=0, steps=50, iterations, precision, tile, halo)",
    ),
    (
        "gpcd-score",
        "GPCD++(Score): Score steps + UniNet from the step it was trained from (shipped: 0; paper: 20); under --protocol paper, clouds above dense_above=20000 points from dense_activation=20 unless the UniNet file carries its own rule (--weights = UniNet, default models/uninet-score.safetensors; backbone_weights=, activation=, steps=30, iterations, precision, tile, halo)",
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
        "bilateral" => Ok(Box::new(Bilateral::from_spec(spec)?)),
        "jet" => Ok(Box::new(Jet::from_spec(spec)?)),
        "outlier-stat" => Ok(Box::new(StatisticalOutliers::from_spec(spec)?)),
        "outlier-radius" => Ok(Box::new(RadiusOutliers::from_spec(spec)?)),
        "resample" => Ok(Box::new(Resample::from_spec(spec)?)),
        "score" | "psr" => crate::model::methods::build_denoiser(spec)?
            .ok_or_else(|| Error::Other(format!("{} not built", spec.name))),
        "gpcd-score" | "gpcd-psr" => crate::model::gpcdpp::build_denoiser(spec)?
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
    if protocol == Protocol::Paper {
        if let Some(m) = crate::model::methods::build_paper(spec)? {
            return Ok(m);
        }
        if let Some(m) = crate::model::gpcdpp::build_paper(spec)? {
            return Ok(m);
        }
    }
    Ok(Box::new(EngineMethod {
        denoiser: build(spec)?,
        cfg: crate::denoise::EngineConfig::default(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_labels_keep_file_stems_only() {
        assert_eq!(MethodSpec::param_label("k", "30"), "k-30");
        assert_eq!(
            MethodSpec::param_label("backbone_weights", "/a/b/psr-scratch.safetensors"),
            "backbone_weights-psr-scratch"
        );
        assert_eq!(MethodSpec::param_label("w", "x.safetensors"), "w-x");
        assert_eq!(MethodSpec::param_label("sigma", "0.5"), "sigma-0.5");
    }

    #[test]
    fn method_specs_parse_with_parameters_and_weights() {
        let s = MethodSpec::parse("laplacian:k=4, iterations=3").unwrap();
        assert_eq!(s.name, "laplacian");
        assert_eq!(
            s.params,
            vec![("k".into(), "4".into()), ("iterations".into(), "3".into())]
        );
        let l =
            MethodSpec::parse_list("psr,gpcd-psr:weights=/tmp/u.safetensors,steps=40,jet").unwrap();
        assert_eq!(l.len(), 3);
        assert_eq!(
            l[1].weights.as_deref(),
            Some(std::path::Path::new("/tmp/u.safetensors"))
        );
        assert_eq!(l[1].params, vec![("steps".into(), "40".into())]);
        assert_eq!(l[2].name, "jet");
        assert!(MethodSpec::parse("k=3").is_err());
        assert!(MethodSpec::parse("jet:k").is_err());
        assert!(MethodSpec::parse("").is_err());
    }
}
