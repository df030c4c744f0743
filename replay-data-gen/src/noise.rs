//! The range-noise and return model (Blensor's, plus switchable extras).
//!
//! For a ray that hits a surface at true path length d:
//! 1. mirrors (if `mirror_ghosts`): on a mirror material the ray reflects, up to
//!    `max_bounces` times; the return is placed along the **original** direction at the total
//!    path length (a ghost point);
//! 2. drop rule (if `reflectivity` is set): for d ≥ `distance` the return is dropped when the
//!    material reflectivity is below `limit + slope·(d − distance)`; closer returns are kept;
//! 3. random dropouts with probability `dropout`;
//! 4. measured range = d + bias[laser] + μ + σ·N(0, 1), radial (along the ray); with an
//!    `error_table` μ and σ are interpolated linearly in d instead;
//! 5. extras: mixed pixels at depth edges (range averaged over a divergent beam footprint),
//!    intensity from incidence angle (`reflectivity·|cos θ|` instead of `reflectivity`).

use crate::error::{Error, Result};
use gpcd_core::util::Rng;
use serde::{Deserialize, Serialize};

/// Per-laser range bias.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum BiasSpec {
    /// No bias.
    #[default]
    None,
    /// A fixed table, one value per laser in firing order (metres).
    Fixed { values: Vec<f64> },
    /// Redrawn every frame from N(mu, sigma²).
    Gaussian {
        #[serde(default)]
        mu: f64,
        sigma: f64,
    },
    /// Redrawn every frame from Laplace(mu, b = sigma).
    Laplace {
        #[serde(default)]
        mu: f64,
        sigma: f64,
    },
}

/// Blensor's reflectivity drop rule: beyond `distance` metres, returns from materials with
/// reflectivity below `limit + slope·(d − distance)` are lost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReflectivityRule {
    #[serde(default = "fifty")]
    pub distance: f64,
    #[serde(default = "pointone")]
    pub limit: f64,
    #[serde(default = "pointzeroone")]
    pub slope: f64,
}

fn fifty() -> f64 {
    50.0
}
fn pointone() -> f64 {
    0.1
}
fn pointzeroone() -> f64 {
    0.01
}
fn three() -> u32 {
    3
}

impl ReflectivityRule {
    /// Minimum reflectivity kept at path length `d` (0 closer than `distance`).
    pub fn min_reflectivity(&self, d: f64) -> f64 {
        if d < self.distance {
            0.0
        } else {
            self.limit + self.slope * (d - self.distance)
        }
    }
}

/// Mixed pixels at depth edges: the beam footprint (half-angle `divergence_mrad / 2`) is
/// sampled by four extra rays; when their ranges differ from the centre by more than
/// `edge_threshold` metres, the return is the mean range of all samples that hit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixedPixels {
    pub divergence_mrad: f64,
    pub edge_threshold: f64,
}

/// The noise section of a sensor preset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NoiseSpec {
    /// Standard deviation of the per-ray Gaussian along the ray, metres.
    pub sigma: f64,
    /// Its mean, metres.
    pub mu: f64,
    /// Distance-dependent error `[[d, mu, sigma], …]` (d ascending); replaces mu/sigma.
    pub error_table: Vec<[f64; 3]>,
    /// Per-laser bias.
    pub bias: BiasSpec,
    /// The drop rule (none when absent).
    pub reflectivity: Option<ReflectivityRule>,
    /// Reflect rays off mirror materials (ghost points).
    pub mirror_ghosts: bool,
    /// Maximum mirror bounces before a ray is lost.
    #[serde(default = "three")]
    pub max_bounces: u32,
    /// Intensity = reflectivity·|cos incidence| (else reflectivity alone).
    pub incidence_intensity: bool,
    /// Mixed pixels at depth edges (none when absent).
    pub mixed_pixels: Option<MixedPixels>,
    /// Probability that a return is randomly lost.
    pub dropout: f64,
}

impl Default for NoiseSpec {
    fn default() -> Self {
        NoiseSpec {
            sigma: 0.0,
            mu: 0.0,
            error_table: Vec::new(),
            bias: BiasSpec::None,
            reflectivity: None,
            mirror_ghosts: false,
            max_bounces: 3,
            incidence_intensity: false,
            mixed_pixels: None,
            dropout: 0.0,
        }
    }
}

impl NoiseSpec {
    /// A noise model that changes nothing (for exact-geometry tests).
    pub fn none() -> Self {
        NoiseSpec::default()
    }

    /// Checks ranges: σ ≥ 0, probabilities in [0, 1], a sorted error table, `n_lasers`
    /// entries in a fixed bias table.
    pub fn validate(&self, n_lasers: usize) -> Result<()> {
        let bad = |what: &str, why: String| Err(Error::config(format!("noise.{what}"), why));
        if !(self.sigma >= 0.0 && self.sigma.is_finite() && self.mu.is_finite()) {
            return bad(
                "sigma",
                format!(
                    "must be finite and ≥ 0 (sigma {}, mu {})",
                    self.sigma, self.mu
                ),
            );
        }
        if !(0.0..=1.0).contains(&self.dropout) {
            return bad("dropout", format!("{} is not a probability", self.dropout));
        }
        for w in self.error_table.windows(2) {
            if w[1][0] <= w[0][0] {
                return bad("error_table", "distances must be strictly ascending".into());
            }
        }
        if self.error_table.iter().flatten().any(|v| !v.is_finite())
            || self.error_table.iter().any(|r| r[2] < 0.0)
        {
            return bad(
                "error_table",
                "entries must be finite with sigma ≥ 0".into(),
            );
        }
        match &self.bias {
            BiasSpec::Fixed { values } if values.len() != n_lasers => {
                return bad(
                    "bias.values",
                    format!("has {} entries for {n_lasers} lasers", values.len()),
                );
            }
            BiasSpec::Gaussian { sigma, mu } | BiasSpec::Laplace { sigma, mu }
                if !(*sigma >= 0.0 && sigma.is_finite() && mu.is_finite()) =>
            {
                return bad("bias.sigma", format!("must be finite and ≥ 0, got {sigma}"));
            }
            _ => {}
        }
        if let Some(m) = &self.mixed_pixels
            && !(m.divergence_mrad > 0.0 && m.edge_threshold > 0.0)
        {
            return bad(
                "mixed_pixels",
                "divergence_mrad and edge_threshold must be > 0".into(),
            );
        }
        Ok(())
    }

    /// The bias of each laser for one frame (`rng` is that frame's bias stream).
    pub fn draw_bias(&self, n_lasers: usize, rng: &mut Rng) -> Vec<f64> {
        match &self.bias {
            BiasSpec::None => vec![0.0; n_lasers],
            BiasSpec::Fixed { values } => values.clone(),
            BiasSpec::Gaussian { mu, sigma } => {
                (0..n_lasers).map(|_| mu + sigma * rng.normal()).collect()
            }
            BiasSpec::Laplace { mu, sigma } => {
                (0..n_lasers).map(|_| mu + rng.laplace(*sigma)).collect()
            }
        }
    }

    /// (μ, σ) of the per-ray noise at range `d`.
    pub fn mu_sigma(&self, d: f64) -> (f64, f64) {
        let t = &self.error_table;
        if t.is_empty() {
            return (self.mu, self.sigma);
        }
        if d <= t[0][0] {
            return (t[0][1], t[0][2]);
        }
        for w in t.windows(2) {
            if d <= w[1][0] {
                let f = (d - w[0][0]) / (w[1][0] - w[0][0]);
                return (
                    w[0][1] + f * (w[1][1] - w[0][1]),
                    w[0][2] + f * (w[1][2] - w[0][2]),
                );
            }
        }
        let l = t[t.len() - 1];
        (l[1], l[2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drop_rule_and_error_table() {
        let r = ReflectivityRule {
            distance: 50.0,
            limit: 0.1,
            slope: 0.01,
        };
        assert_eq!(r.min_reflectivity(49.9), 0.0);
        assert!((r.min_reflectivity(50.0) - 0.1).abs() < 1e-12);
        assert!((r.min_reflectivity(80.0) - 0.4).abs() < 1e-12);
        let n = NoiseSpec {
            error_table: vec![[0.0, 0.0, 0.01], [10.0, 0.1, 0.03]],
            ..NoiseSpec::default()
        };
        let (m, s) = n.mu_sigma(5.0);
        assert!((m - 0.05).abs() < 1e-12 && (s - 0.02).abs() < 1e-12);
        assert_eq!(n.mu_sigma(20.0), (0.1, 0.03));
        assert!(n.validate(1).is_ok());
        let bad = NoiseSpec {
            error_table: vec![[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
            ..NoiseSpec::default()
        };
        assert!(bad.validate(1).is_err());
        let bad = NoiseSpec {
            bias: BiasSpec::Fixed {
                values: vec![0.0; 3],
            },
            ..NoiseSpec::default()
        };
        assert!(bad.validate(4).is_err());
    }
}
