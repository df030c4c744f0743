//! [`MethodSpec`]: a method request by name, with weights and `key=value` parameters — what
//! the CLI's `--method`, the daemon config and the benches hand to a method registry.

use gpcd_core::error::{Error, Result};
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

    /// This spec with `defaults` placed before its own parameters, so a parameter it already
    /// gives (later: the last occurrence wins) overrides the default of the same key.
    pub fn with_defaults(&self, defaults: &[(&str, &str)]) -> Self {
        MethodSpec {
            params: defaults
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .chain(self.params.iter().cloned())
                .collect(),
            ..self.clone()
        }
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
