//! Weights shipped inside the binary: every file of `models/` our trainer wrote, embedded at
//! build time so that a copied binary, `cargo install --path .` and a container carry them.
//!
//! An embedded file is named by the pseudo-path `embedded:<file name>` (e.g.
//! `embedded:uninet-psr-scratch.safetensors`), accepted wherever a weights path is
//! (`weights::WeightFile::open`). Its model card is `models/<name>.md`. The published weights
//! of `../shared/models` are never embedded.

use gpcd_core::error::{Error, Result};
use std::path::{Path, PathBuf};

/// One embedded weights file.
#[derive(Clone, Copy, Debug)]
pub struct Shipped {
    /// File name in `models/`.
    pub name: &'static str,
    /// The safetensors bytes.
    pub bytes: &'static [u8],
    /// What it is, one line.
    pub what: &'static str,
}

macro_rules! shipped {
    ($name:literal, $what:literal) => {
        Shipped {
            name: $name,
            bytes: include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/", $name)),
            what: $what,
        }
    };
}

/// The scan model (`gpcd-scan`).
pub const GPCD_SCAN: Shipped = shipped!(
    "gpcd-scan.safetensors",
    "range-image gradient field for LiDAR/depth frames"
);

/// The surface-fit field (`gpcd-fit`), the default learned method where ../shared is absent.
pub const GPCD_FIT: Shipped = shipped!(
    "gpcd-fit.safetensors",
    "few-step field of learned mixes of multi-scale jet moves, for clouds in any unit (gpcd-fit)"
);

/// The surface-fit field `gpcd-fit` runs on surveys (`gpcd clean`, `gpcd bench-las`) unless
/// weights are given: run k, unpooled ([`crate::registry::SURVEY_WEIGHTS`]).
pub const GPCD_FIT_SURVEY: Shipped = shipped!(
    "gpcd-fit-survey.safetensors",
    "gpcd-fit's field on surveys (gpcd clean): run k, without pooled features"
);

/// Every embedded file.
pub const FILES: &[Shipped] = &[
    GPCD_SCAN,
    GPCD_FIT,
    GPCD_FIT_SURVEY,
    shipped!(
        "uninet-fit.safetensors",
        "UniNet of gpcd-fit's tangential passes, trained on gpcd-fit's own steps (gpcd-fit's default)"
    ),
    shipped!(
        "uninet-psr.safetensors",
        "UniNet on the published PSR backbone (gpcd-psr's default; the backbone from ../shared)"
    ),
    shipped!(
        "uninet-score.safetensors",
        "UniNet on the published Score backbone (gpcd-score's default; the backbone from ../shared)"
    ),
    shipped!(
        "psr-scratch.safetensors",
        "PSR backbone trained from scratch by our trainer"
    ),
    shipped!(
        "uninet-psr-scratch.safetensors",
        "UniNet on psr-scratch (GPCD++(PSR) of our own weights)"
    ),
    shipped!(
        "score-scratch.safetensors",
        "Score backbone trained from scratch by our trainer"
    ),
    shipped!(
        "uninet-score-scratch.safetensors",
        "UniNet on score-scratch (GPCD++(Score) of our own weights)"
    ),
];

/// The pseudo-path prefix of embedded files.
pub const PREFIX: &str = "embedded:";

/// The pseudo-path of the embedded file `name`.
pub fn path(name: &str) -> PathBuf {
    PathBuf::from(format!("{PREFIX}{name}"))
}

/// Whether `path` names an embedded file (`embedded:…`).
pub fn is_embedded(path: &Path) -> bool {
    path.to_str().is_some_and(|s| s.starts_with(PREFIX))
}

/// The bytes behind an `embedded:<name>` path; `None` for ordinary paths, an error for an
/// unknown name.
pub fn lookup(path: &Path) -> Option<Result<&'static [u8]>> {
    let name = path.to_str()?.strip_prefix(PREFIX)?;
    Some(
        FILES
            .iter()
            .find(|f| f.name == name)
            .map(|f| f.bytes)
            .ok_or_else(|| Error::Weights {
                path: path.to_path_buf(),
                reason: format!(
                    "no embedded weights of that name (embedded: {})",
                    FILES.iter().map(|f| f.name).collect::<Vec<_>>().join(", ")
                ),
            }),
    )
}

/// A default weights file of ours: `$GPCD_MODELS_DIR/<name>` when that variable is set (an
/// explicit choice, e.g. freshly trained weights), else the embedded copy.
pub fn default_file(name: &str) -> Result<PathBuf> {
    match std::env::var_os("GPCD_MODELS_DIR") {
        Some(d) => {
            let p = PathBuf::from(d).join(name);
            if p.is_file() {
                Ok(p)
            } else {
                Err(Error::Weights {
                    path: p,
                    reason: "not found in $GPCD_MODELS_DIR (unset it to use the embedded copy)"
                        .into(),
                })
            }
        }
        None => Ok(path(name)),
    }
}

/// A file next to `base`: in the same folder, or embedded when `base` is.
pub fn sibling(base: &Path, name: &str) -> PathBuf {
    if is_embedded(base) {
        path(name)
    } else {
        base.parent()
            .map(Path::to_path_buf)
            .unwrap_or_default()
            .join(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_paths_resolve_and_unknown_names_are_refused() {
        for f in FILES {
            let p = path(f.name);
            assert!(is_embedded(&p));
            assert_eq!(lookup(&p).unwrap().unwrap().len(), f.bytes.len());
        }
        let e = lookup(Path::new("embedded:nope.safetensors"))
            .unwrap()
            .unwrap_err();
        assert!(e.to_string().contains("psr-scratch"), "{e}");
        assert!(lookup(Path::new("models/psr-scratch.safetensors")).is_none());
        assert_eq!(
            sibling(
                &path("uninet-psr-scratch.safetensors"),
                "psr-scratch.safetensors"
            ),
            path("psr-scratch.safetensors")
        );
        assert_eq!(
            sibling(Path::new("m/uninet.safetensors"), "b.safetensors"),
            Path::new("m/b.safetensors")
        );
    }
}
