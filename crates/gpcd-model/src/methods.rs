//! Registry glue for the learned backbones: `score` and `psr` built from a
//! [`MethodSpec`] as point-preserving [`Denoiser`]s or as whole-cloud [`CloudMethod`]s with
//! the published protocol.
//!
//! Parameters (`key=value`): `steps` (default 30 / 50), `iterations` (whole-procedure
//! repeats, default 1; the Score paper uses 2 at σ = 3 %), `precision` (`f32` default, `bf16`
//! = AMX bf16 tiles with f32 accumulation where the CPU has them), `tile` (most owned points
//! per engine tile in the point-preserving protocol), `halo` (halo as a fraction of the tile's
//! largest extent). The weights come from `MethodSpec::weights` or
//! `../shared/models/{score,psr}-denoise.safetensors`.

use crate::backbone::GradientField;
use crate::kernels::Precision;
use crate::protocol::{CloudMethod, FieldDenoiser, PaperConfig, PaperMethod};
use crate::psr::PsrModel;
use crate::score::ScoreModel;
use gpcd_core::error::{Error, Result};
use gpcd_denoise::MethodSpec;
use gpcd_denoise::{Denoiser, TileSpec};
use std::sync::Arc;

/// Parameter keys the backbones accept.
pub const KEYS: &[&str] = &["steps", "iterations", "precision", "tile", "halo"];

/// Default engine tiling for the point-preserving protocol.
pub fn default_tile(name: &str) -> TileSpec {
    match name {
        "psr" => TileSpec {
            max_owned: 10_000,
            halo: 0.1,
            min_points: 32,
        },
        _ => TileSpec {
            max_owned: 2_000,
            halo: 0.1,
            min_points: 32,
        },
    }
}

fn check_keys(spec: &MethodSpec) -> Result<()> {
    match spec
        .params
        .iter()
        .find(|(k, _)| !KEYS.contains(&k.as_str()))
    {
        None => Ok(()),
        Some((k, _)) => Err(Error::invalid(
            format!("{}.{k}", spec.name),
            format!("unknown parameter (known: {})", KEYS.join(", ")),
        )),
    }
}

fn precision(spec: &MethodSpec) -> Result<Precision> {
    let p: String = spec.param("precision", "f32".to_string())?;
    p.parse()
        .map_err(|e: String| Error::invalid(format!("{}.precision", spec.name), e))
}

fn positive(spec: &MethodSpec, key: &str, v: u32) -> Result<u32> {
    if v == 0 {
        return Err(Error::invalid(
            format!("{}.{key}", spec.name),
            "must be at least 1",
        ));
    }
    Ok(v)
}

fn denoiser<G: GradientField + 'static>(spec: &MethodSpec, field: G) -> Result<Box<dyn Denoiser>> {
    let steps = positive(spec, "steps", spec.param("steps", field.default_steps())?)?;
    let iterations = positive(spec, "iterations", spec.param("iterations", 1)?)?;
    let mut tile = default_tile(&spec.name);
    tile.max_owned = spec.param("tile", tile.max_owned)?;
    tile.halo = spec.param("halo", tile.halo)?;
    if tile.max_owned < tile.min_points || !(0.0..=10.0).contains(&tile.halo) {
        return Err(Error::invalid(
            format!("{}.tile/halo", spec.name),
            format!(
                "need tile >= {} points and 0 <= halo <= 10",
                tile.min_points
            ),
        ));
    }
    Ok(Box::new(FieldDenoiser {
        field: Arc::new(field),
        steps,
        iterations,
        tile,
    }))
}

fn paper<G: GradientField + 'static>(
    spec: &MethodSpec,
    field: G,
    base: PaperConfig,
) -> Result<Box<dyn CloudMethod>> {
    let steps = positive(spec, "steps", spec.param("steps", field.default_steps())?)?;
    let iterations = positive(spec, "iterations", spec.param("iterations", 1)?)?;
    Ok(Box::new(PaperMethod {
        field: Arc::new(field),
        cfg: PaperConfig {
            steps,
            iterations,
            ..base
        },
    }))
}

/// The point-preserving denoiser for `score` / `psr`, or `None` for other names.
pub fn build_denoiser(spec: &MethodSpec) -> Result<Option<Box<dyn Denoiser>>> {
    let w = spec.weights.as_deref();
    match spec.name.as_str() {
        "score" => {
            check_keys(spec)?;
            Ok(Some(denoiser(
                spec,
                ScoreModel::load_default(w, precision(spec)?)?,
            )?))
        }
        "psr" => {
            check_keys(spec)?;
            Ok(Some(denoiser(
                spec,
                PsrModel::load_default(w, precision(spec)?)?,
            )?))
        }
        _ => Ok(None),
    }
}

/// The published whole-cloud protocol for `score` / `psr`, or `None` for methods that have
/// none (they run through the engine).
pub fn build_paper(spec: &MethodSpec) -> Result<Option<Box<dyn CloudMethod>>> {
    let w = spec.weights.as_deref();
    match spec.name.as_str() {
        "score" => {
            check_keys(spec)?;
            let m = ScoreModel::load_default(w, precision(spec)?)?;
            Ok(Some(paper(spec, m, PaperConfig::score())?))
        }
        "psr" => {
            check_keys(spec)?;
            let m = PsrModel::load_default(w, precision(spec)?)?;
            Ok(Some(paper(spec, m, PaperConfig::psr())?))
        }
        _ => Ok(None),
    }
}
