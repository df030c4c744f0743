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
use std::path::Path;
use std::sync::Arc;

/// Parameter keys the backbones accept.
pub const KEYS: &[&str] = &["steps", "iterations", "precision", "tile", "halo"];

/// Default engine tiling for the point-preserving protocol.
pub fn default_tile(name: &str) -> TileSpec {
    match name {
        "psr" => TileSpec {
            max_owned: 10_000,
            halo: 0.1,
            halo_neighbours: 0,
            min_points: 32,
        },
        _ => TileSpec {
            max_owned: 2_000,
            halo: 0.1,
            halo_neighbours: 0,
            min_points: 32,
        },
    }
}

fn precision(spec: &MethodSpec) -> Result<Precision> {
    let p: String = spec.param("precision", "f32".to_string())?;
    p.parse()
        .map_err(|e: String| Error::invalid(format!("{}.precision", spec.name), e))
}

/// Parameter `key` (default `default`) of `spec`, which must be at least 1.
pub(crate) fn positive(spec: &MethodSpec, key: &str, default: u32) -> Result<u32> {
    let v = spec.param(key, default)?;
    if v == 0 {
        return Err(Error::invalid(
            format!("{}.{key}", spec.name),
            "must be at least 1",
        ));
    }
    Ok(v)
}

/// Parameter `key` (default `default`) of `spec`, which must be finite and at least 0;
/// `zero` (e.g. `" (0 = no stop rule)"`) is added to the error to say what 0 means.
pub(crate) fn non_negative(spec: &MethodSpec, key: &str, default: f64, zero: &str) -> Result<f64> {
    let v: f64 = spec.param(key, default)?;
    check_non_negative(key, v, zero)?;
    Ok(v)
}

/// Switch `key` of `spec`: `on` or `off` (default `default`).
pub(crate) fn on_off(spec: &MethodSpec, key: &str, default: bool) -> Result<bool> {
    let given = spec.param(key, if default { "on" } else { "off" }.to_string())?;
    match given.as_str() {
        "on" => Ok(true),
        "off" => Ok(false),
        other => Err(Error::invalid(key, format!("{other:?}: on or off"))),
    }
}

/// `value` of parameter `key` must be finite and at least 0; `zero` as in [`non_negative`].
pub(crate) fn check_non_negative<T>(key: &str, value: T, zero: &str) -> Result<()>
where
    T: Into<f64> + Copy + std::fmt::Display,
{
    let v: f64 = value.into();
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(key, format!("{value}: must be ≥ 0{zero}")))
    }
}

/// The engine tiles of `backbone`'s methods with `spec`'s `tile` / `halo` parameters.
pub(crate) fn tile_spec(spec: &MethodSpec, backbone: &str) -> Result<TileSpec> {
    let mut tile = default_tile(backbone);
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
    Ok(tile)
}

fn denoiser<G: GradientField + 'static>(spec: &MethodSpec, field: G) -> Result<Box<dyn Denoiser>> {
    let steps = positive(spec, "steps", field.default_steps())?;
    let iterations = positive(spec, "iterations", 1)?;
    let tile = tile_spec(spec, &spec.name)?;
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
    let steps = positive(spec, "steps", field.default_steps())?;
    let iterations = positive(spec, "iterations", 1)?;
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
    let Some((w, p)) = weights_and_precision(spec)? else {
        return Ok(None);
    };
    Ok(Some(match spec.name.as_str() {
        "score" => denoiser(spec, ScoreModel::load_default(w, p)?)?,
        _ => denoiser(spec, PsrModel::load_default(w, p)?)?,
    }))
}

/// The published whole-cloud protocol for `score` / `psr`, or `None` for methods that have
/// none (they run through the engine).
pub fn build_paper(spec: &MethodSpec) -> Result<Option<Box<dyn CloudMethod>>> {
    let Some((w, p)) = weights_and_precision(spec)? else {
        return Ok(None);
    };
    Ok(Some(match spec.name.as_str() {
        "score" => paper(spec, ScoreModel::load_default(w, p)?, PaperConfig::score())?,
        _ => paper(spec, PsrModel::load_default(w, p)?, PaperConfig::psr())?,
    }))
}

/// For `score` / `psr` (after checking the parameter names): the weights file asked for and
/// the precision; `None` for other methods.
fn weights_and_precision(spec: &MethodSpec) -> Result<Option<(Option<&Path>, Precision)>> {
    if !matches!(spec.name.as_str(), "score" | "psr") {
        return Ok(None);
    }
    spec.check_keys(KEYS)?;
    Ok(Some((spec.weights.as_deref(), precision(spec)?)))
}
