//! The paper's synthetic noise models (shared/spec/noise.md), seeded and reproducible.
//!
//! Displacements are drawn in f64 and added to the f32 coordinates. Random numbers come from
//! one [`Rng::stream`] per fixed-size chunk of points, so the result depends only on the seed,
//! never on the rayon thread count.

use crate::error::{Error, Result};
use crate::geometry::Point3;
use crate::util::Rng;
use rayon::prelude::*;

/// Points drawn from one RNG stream.
const CHUNK: usize = 4096;

/// A synthetic noise model. `level` (s) is in the cloud's own units: for unit-sphere clouds
/// 0.01 / 0.02 / 0.03 are the papers' 1 % / 2 % / 3 %.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoiseKind {
    /// Each coordinate ~ N(0, s²).
    Gaussian,
    /// Each coordinate ~ Laplace(0, s).
    Laplace,
    /// ±s along one axis with probability 0.1 each (six moves), no move with probability 0.4.
    Discrete,
    /// N(0, Σ), Σ = s²·[[1, −½, −¼], [−½, 1, −¼], [−¼, −¼, 1]].
    Anisotropic,
    /// N(0, s²) along x only.
    Unidirectional,
    /// Uniform in the ball of radius s.
    Uniform,
}

impl NoiseKind {
    /// Every kind, in the order the papers list them.
    pub const ALL: [NoiseKind; 6] = [
        NoiseKind::Gaussian,
        NoiseKind::Laplace,
        NoiseKind::Discrete,
        NoiseKind::Anisotropic,
        NoiseKind::Unidirectional,
        NoiseKind::Uniform,
    ];

    /// One line on what the kind does (for `--help`).
    pub fn describe(self) -> &'static str {
        match self {
            NoiseKind::Gaussian => "each coordinate ~ N(0, s²)",
            NoiseKind::Laplace => "each coordinate ~ Laplace(0, s)",
            NoiseKind::Discrete => {
                "±s along one axis with probability 0.1 each (six moves), no move with probability 0.4"
            }
            NoiseKind::Anisotropic => "N(0, Σ), Σ = s²·[[1, −½, −¼], [−½, 1, −¼], [−¼, −¼, 1]]",
            NoiseKind::Unidirectional => "N(0, s²) along x only",
            NoiseKind::Uniform => "uniform in the ball of radius s",
        }
    }

    /// The command-line and file-name spelling (`gaussian`, `laplace`, …).
    pub fn name(self) -> &'static str {
        match self {
            NoiseKind::Gaussian => "gaussian",
            NoiseKind::Laplace => "laplace",
            NoiseKind::Discrete => "discrete",
            NoiseKind::Anisotropic => "anisotropic",
            NoiseKind::Unidirectional => "unidirectional",
            NoiseKind::Uniform => "uniform",
        }
    }
}

/// The anisotropic model's covariance for s = 1 (shared/spec/noise.md).
pub const ANISOTROPIC_COVARIANCE: [[f64; 3]; 3] =
    [[1.0, -0.5, -0.25], [-0.5, 1.0, -0.25], [-0.25, -0.25, 1.0]];

/// Lower-triangular Cholesky factor L of a symmetric positive-definite 3×3 matrix (A = L·Lᵀ).
/// Returns `None` when `a` is not positive definite.
pub fn cholesky3(a: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let mut l = [[0.0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i][k] * l[j][k]).sum();
            if i == j {
                let d = a[i][i] - s;
                if d.is_nan() || d <= 0.0 {
                    return None;
                }
                l[i][i] = d.sqrt();
            } else {
                l[i][j] = (a[i][j] - s) / l[j][j];
            }
        }
    }
    Some(l)
}

/// Fails unless `level` is finite and ≥ 0 (the CLI checks this before [`add_noise`]).
pub fn check_level(level: f32) -> Result<()> {
    if level.is_finite() && level >= 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            "noise level",
            format!("{level} (must be a finite number ≥ 0, in the cloud's units)"),
        ))
    }
}

/// One displacement of model `kind` at level `s`. `chol` is the anisotropic factor.
#[inline]
fn displacement(kind: NoiseKind, s: f64, chol: &[[f64; 3]; 3], rng: &mut Rng) -> [f64; 3] {
    match kind {
        NoiseKind::Gaussian => [s * rng.normal(), s * rng.normal(), s * rng.normal()],
        NoiseKind::Laplace => [rng.laplace(s), rng.laplace(s), rng.laplace(s)],
        NoiseKind::Discrete => {
            // Outcomes 0..6: ±s along x, y, z (0.1 each); 6..10: no move (0.4).
            let k = rng.below(10);
            let mut d = [0.0; 3];
            if k < 6 {
                d[k / 2] = if k.is_multiple_of(2) { s } else { -s };
            }
            d
        }
        NoiseKind::Anisotropic => {
            let z = [rng.normal(), rng.normal(), rng.normal()];
            let mut d = [0.0; 3];
            for i in 0..3 {
                d[i] = s * (0..=i).map(|k| chol[i][k] * z[k]).sum::<f64>();
            }
            d
        }
        NoiseKind::Unidirectional => [s * rng.normal(), 0.0, 0.0],
        NoiseKind::Uniform => rng.in_ball(s),
    }
}

/// One displacement of model `kind` at level `s` (f64, the cloud's units) drawn from `rng`:
/// what [`add_noise`] adds to each point, for callers that draw point by point (the
/// trainers' patch sampler).
pub fn sample_displacement(kind: NoiseKind, s: f64, rng: &mut Rng) -> [f64; 3] {
    let chol = if kind == NoiseKind::Anisotropic {
        cholesky3(&ANISOTROPIC_COVARIANCE).unwrap_or([[0.0; 3]; 3])
    } else {
        [[0.0; 3]; 3]
    };
    displacement(kind, s, &chol, rng)
}

/// Adds noise of `kind` and level `level` to every point, reproducibly from `seed`
/// (independent of the thread count).
///
/// `level` is s in the cloud's own units and should be finite and ≥ 0 (see [`check_level`]);
/// every model is symmetric, so a negative level acts like its absolute value.
pub fn add_noise(points: &mut [Point3], kind: NoiseKind, level: f32, seed: u64) {
    let _span = tracing::debug_span!("add_noise", n = points.len(), ?kind, level).entered();
    let s = (level as f64).abs();
    // The spec's Σ is positive definite, so the factor always exists.
    let chol = cholesky3(&ANISOTROPIC_COVARIANCE).unwrap_or([[0.0; 3]; 3]);
    points
        .par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(ci, chunk)| {
            let mut rng = Rng::stream(seed, ci as u64);
            for p in chunk {
                let d = displacement(kind, s, &chol, &mut rng);
                for k in 0..3 {
                    p[k] = (p[k] as f64 + d[k]) as f32;
                }
            }
        });
}

/// A noisy input made from a GT cloud: `kind` noise of `level` × the GT's unit-sphere radius,
/// seeded by the shape name, the kind and the level.
pub fn synthesize_input(
    gt: &[Point3],
    shape: &str,
    kind: NoiseKind,
    level: &str,
) -> Result<Vec<Point3>> {
    let frac: f32 = level
        .parse()
        .map_err(|_| Error::invalid("--noise", format!("{level:?} is not a number")))?;
    check_level(frac)?;
    let norm = crate::geometry::Normalization::unit_sphere(gt)?;
    // FNV-1a over the label: stable across runs and platforms.
    let label = format!("{shape}/{}/{level}", kind.name());
    let seed = label.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    let mut pts = gt.to_vec();
    add_noise(&mut pts, kind, (frac as f64 * norm.scale) as f32, seed);
    Ok(pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    const N: usize = 400_000;
    const S: f32 = 0.02;

    /// Displacements of N points starting at the origin.
    fn draws(kind: NoiseKind, seed: u64) -> Vec<[f64; 3]> {
        let mut p = vec![[0.0f32; 3]; N];
        add_noise(&mut p, kind, S, seed);
        p.iter().map(|q| q.map(f64::from)).collect()
    }

    fn mean(d: &[[f64; 3]]) -> [f64; 3] {
        let mut m = [0.0; 3];
        for x in d {
            for k in 0..3 {
                m[k] += x[k];
            }
        }
        m.map(|v| v / d.len() as f64)
    }

    fn cov(d: &[[f64; 3]]) -> [[f64; 3]; 3] {
        let m = mean(d);
        let mut c = [[0.0; 3]; 3];
        for x in d {
            for i in 0..3 {
                for j in 0..3 {
                    c[i][j] += (x[i] - m[i]) * (x[j] - m[j]);
                }
            }
        }
        c.map(|r| r.map(|v| v / d.len() as f64))
    }

    /// Zero mean within 5 standard errors, covariance within `tol`·s² per entry.
    fn check_moments(d: &[[f64; 3]], expect_cov: [[f64; 3]; 3], tol: f64) {
        let s2 = (S as f64).powi(2);
        let m = mean(d);
        let c = cov(d);
        for i in 0..3 {
            let se = (expect_cov[i][i] * s2 / d.len() as f64).sqrt();
            assert!(m[i].abs() <= 5.0 * se + 1e-12, "mean[{i}] = {}", m[i]);
            for j in 0..3 {
                let e = expect_cov[i][j] * s2;
                assert!(
                    (c[i][j] - e).abs() < tol * s2,
                    "cov[{i}][{j}] = {} vs {e}",
                    c[i][j]
                );
            }
        }
    }

    const I3: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

    #[test]
    fn cholesky_reproduces_the_covariance() {
        let l = cholesky3(&ANISOTROPIC_COVARIANCE).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let v: f64 = (0..3).map(|k| l[i][k] * l[j][k]).sum();
                assert!((v - ANISOTROPIC_COVARIANCE[i][j]).abs() < 1e-15);
            }
            for j in i + 1..3 {
                assert_eq!(l[i][j], 0.0);
            }
        }
        assert!(cholesky3(&[[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).is_none());
    }

    #[test]
    fn gaussian_moments() {
        let d = draws(NoiseKind::Gaussian, 1);
        check_moments(&d, I3, 0.015);
        // Fourth moment of a normal: E x⁴ = 3 s⁴ (tells it apart from Laplace/uniform).
        let s4 = (S as f64).powi(4);
        let m4 = d.iter().map(|x| x[0].powi(4)).sum::<f64>() / N as f64;
        assert!((m4 / s4 - 3.0).abs() < 0.1, "{}", m4 / s4);
    }

    #[test]
    fn laplace_moments() {
        let d = draws(NoiseKind::Laplace, 2);
        // Var = 2 s² per axis, E|x| = s.
        check_moments(
            &d,
            [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]],
            0.04,
        );
        for k in 0..3 {
            let a = d.iter().map(|x| x[k].abs()).sum::<f64>() / N as f64;
            assert!((a / S as f64 - 1.0).abs() < 0.01, "E|x| = {a}");
        }
    }

    #[test]
    fn discrete_probabilities() {
        let d = draws(NoiseKind::Discrete, 3);
        let s = S as f64;
        let mut counts = [0usize; 7];
        for x in &d {
            let nz: Vec<usize> = (0..3).filter(|&k| x[k] != 0.0).collect();
            match nz.as_slice() {
                [] => counts[6] += 1,
                [k] => {
                    assert!((x[*k].abs() - s).abs() < 1e-9, "step {}", x[*k]);
                    counts[2 * k + usize::from(x[*k] < 0.0)] += 1;
                }
                _ => panic!("moved along two axes: {x:?}"),
            }
        }
        for (i, &c) in counts.iter().enumerate() {
            let p = if i == 6 { 0.4 } else { 0.1 };
            let sd = (p * (1.0 - p) / N as f64).sqrt();
            let got = c as f64 / N as f64;
            assert!((got - p).abs() < 5.0 * sd, "outcome {i}: {got} vs {p}");
        }
        // Covariance 0.2 s² per axis, uncorrelated.
        check_moments(
            &d,
            [[0.2, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.2]],
            0.01,
        );
    }

    #[test]
    fn anisotropic_covariance() {
        let d = draws(NoiseKind::Anisotropic, 4);
        check_moments(&d, ANISOTROPIC_COVARIANCE, 0.015);
    }

    #[test]
    fn unidirectional_moves_x_only() {
        let d = draws(NoiseKind::Unidirectional, 5);
        assert!(d.iter().all(|x| x[1] == 0.0 && x[2] == 0.0));
        check_moments(
            &d,
            [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
            0.015,
        );
    }

    #[test]
    fn uniform_ball_moments() {
        let d = draws(NoiseKind::Uniform, 6);
        let s = S as f64;
        let s2 = s * s;
        assert!(
            d.iter()
                .all(|x| x[0] * x[0] + x[1] * x[1] + x[2] * x[2] <= s2 * (1.0 + 1e-6))
        );
        // E‖x‖² = 3s²/5 (so s²/5 per axis); P(‖x‖ < s/2) = 1/8.
        let r2 = d
            .iter()
            .map(|x| x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
            .sum::<f64>()
            / N as f64;
        assert!((r2 / s2 - 0.6).abs() < 0.005, "{}", r2 / s2);
        let inner = d
            .iter()
            .filter(|x| x[0] * x[0] + x[1] * x[1] + x[2] * x[2] < s2 / 4.0)
            .count() as f64
            / N as f64;
        assert!((inner - 0.125).abs() < 0.003, "{inner}");
        check_moments(
            &d,
            [[0.2, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.2]],
            0.005,
        );
    }

    #[test]
    fn reproducible_and_thread_count_independent() {
        let base: Vec<Point3> = (0..20_000).map(|i| [i as f32 * 1e-4, 0.5, -0.25]).collect();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        for kind in [
            NoiseKind::Gaussian,
            NoiseKind::Laplace,
            NoiseKind::Discrete,
            NoiseKind::Anisotropic,
            NoiseKind::Unidirectional,
            NoiseKind::Uniform,
        ] {
            let mut a = base.clone();
            add_noise(&mut a, kind, 0.01, 77);
            let mut b = base.clone();
            one.install(|| add_noise(&mut b, kind, 0.01, 77));
            assert_eq!(a, b, "{kind:?}");
            let mut c = base.clone();
            add_noise(&mut c, kind, 0.01, 78);
            assert_ne!(a, c, "{kind:?}");
            assert_ne!(a, base, "{kind:?}");
            let mut z = base.clone();
            add_noise(&mut z, kind, 0.0, 77);
            assert_eq!(z, base, "{kind:?} at level 0");
        }
    }

    #[test]
    fn level_check() {
        assert!(check_level(0.02).is_ok());
        assert!(check_level(0.0).is_ok());
        assert!(check_level(-0.01).is_err());
        assert!(check_level(f32::NAN).is_err());
        assert!(check_level(f32::INFINITY).is_err());
    }
}
