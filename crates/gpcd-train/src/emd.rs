//! Earth mover's distance between equal-size point sets: the bijection φ minimising
//! `Σ_i ‖x_i − y_φ(i)‖²`, found by Bertsekas' auction algorithm with ε-scaling (fast,
//! within `n·ε` of optimal) and, for small sets and tests, exactly by the Hungarian method.
//!
//! The UniNet loss is `EMD(X, Y) = Σ_i ‖x_i − y_φ(i)‖² / N` with φ held fixed for the gradient
//! (`∂/∂x_i = 2(x_i − y_φ(i))/N`); the assignment itself is not differentiated.

use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{Point3, cloud::check_points, dist2};

/// Settings of the auction solver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AuctionConfig {
    /// Final ε as a fraction of the mean nearest-neighbour cost `mean_i min_j ‖x_i − y_j‖²`:
    /// the returned cost is within `n·ε` of the optimum, i.e. the mean per-point cost within
    /// `ε` (default 1e-3: a thousandth of a typical matched-pair cost).
    pub eps_rel: f32,
    /// ε is divided by this factor between scaling phases (default 5).
    pub scaling: f32,
}

impl Default for AuctionConfig {
    fn default() -> Self {
        AuctionConfig {
            eps_rel: 1e-3,
            scaling: 5.0,
        }
    }
}

/// A bijection and its cost.
#[derive(Clone, Debug, PartialEq)]
pub struct Assignment {
    /// `phi[i]` = index into `y` matched to `x[i]`.
    pub phi: Vec<u32>,
    /// `Σ_i ‖x_i − y_φ(i)‖²` (not divided by N), computed in f64.
    pub cost: f64,
    /// The final ε in cost units: `cost ≤ optimum + n·eps` (0 for the exact solver).
    pub eps: f64,
}

fn check_pair(x: &[Point3], y: &[Point3]) -> Result<()> {
    check_points(x, "EMD prediction")?;
    check_points(y, "EMD target")?;
    if x.len() != y.len() {
        return Err(Error::Mismatch(format!(
            "EMD needs equal-size sets, got {} and {}",
            x.len(),
            y.len()
        )));
    }
    Ok(())
}

fn total_cost(x: &[Point3], y: &[Point3], phi: &[u32]) -> f64 {
    x.iter()
        .zip(phi)
        .map(|(p, &j)| dist2(*p, y[j as usize]) as f64)
        .sum()
}

/// Optimal assignment by the auction algorithm with ε-scaling (`O(n²)` memory for the cost
/// matrix; ≈1000 points take tens of milliseconds).
pub fn auction(x: &[Point3], y: &[Point3], cfg: &AuctionConfig) -> Result<Assignment> {
    check_pair(x, y)?;
    let n = x.len();
    if n == 1 {
        return Ok(Assignment {
            phi: vec![0],
            cost: dist2(x[0], y[0]) as f64,
            eps: 0.0,
        });
    }
    // Benefits a_ij = −c_ij / c_max in [−1, 0], row-major (row = person x_i).
    let mut benefit = vec![0f32; n * n];
    let mut c_max = 0f32;
    let mut nn_sum = 0f64;
    for (i, p) in x.iter().enumerate() {
        let row = &mut benefit[i * n..(i + 1) * n];
        let mut best = f32::INFINITY;
        for (b, q) in row.iter_mut().zip(y) {
            let c = dist2(*p, *q);
            *b = c;
            best = best.min(c);
            c_max = c_max.max(c);
        }
        nn_sum += best as f64;
    }
    if c_max == 0.0 {
        // Every point coincides: any bijection is optimal.
        return Ok(Assignment {
            phi: (0..n as u32).collect(),
            cost: 0.0,
            eps: 0.0,
        });
    }
    let inv = 1.0 / c_max;
    for b in &mut benefit {
        *b = -*b * inv;
    }
    // Final ε (normalised units), kept above the f32 price resolution.
    let eps_final = ((cfg.eps_rel as f64 * nn_sum / n as f64) as f32 * inv).max(2e-6);
    let scaling = cfg.scaling.max(1.5);
    let mut eps = (0.25f32).max(eps_final);
    let mut price = vec![0f32; n];
    let mut owner = vec![u32::MAX; n]; // object j → person
    let mut phi = vec![u32::MAX; n]; // person i → object
    let mut queue: Vec<u32> = Vec::with_capacity(n);
    loop {
        owner.fill(u32::MAX);
        phi.fill(u32::MAX);
        queue.clear();
        queue.extend((0..n as u32).rev());
        while let Some(i) = queue.pop() {
            let row = &benefit[i as usize * n..(i as usize + 1) * n];
            let (mut v1, mut v2, mut j1) = (f32::NEG_INFINITY, f32::NEG_INFINITY, 0usize);
            for (j, (a, p)) in row.iter().zip(&price).enumerate() {
                let v = a - p;
                if v > v1 {
                    v2 = v1;
                    v1 = v;
                    j1 = j;
                } else if v > v2 {
                    v2 = v;
                }
            }
            price[j1] += v1 - v2 + eps;
            let prev = owner[j1];
            owner[j1] = i;
            phi[i as usize] = j1 as u32;
            if prev != u32::MAX {
                phi[prev as usize] = u32::MAX;
                queue.push(prev);
            }
        }
        if eps <= eps_final {
            break;
        }
        eps = (eps / scaling).max(eps_final);
    }
    let cost = total_cost(x, y, &phi);
    Ok(Assignment {
        phi,
        cost,
        eps: eps_final as f64 * c_max as f64,
    })
}

/// Exact optimal assignment by the Hungarian method (shortest augmenting paths with
/// potentials, `O(n³)` time, f64): for small sets and for checking [`auction`].
pub fn hungarian(x: &[Point3], y: &[Point3]) -> Result<Assignment> {
    check_pair(x, y)?;
    let n = x.len();
    let cost = |i: usize, j: usize| dist2(x[i], y[j]) as f64;
    // 1-based arrays; column 0 is the virtual start.
    let mut u = vec![0f64; n + 1];
    let mut v = vec![0f64; n + 1];
    let mut p = vec![0usize; n + 1]; // column j → row
    let mut way = vec![0usize; n + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![f64::INFINITY; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=n {
                if !used[j] {
                    let cur = cost(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut phi = vec![0u32; n];
    for j in 1..=n {
        phi[p[j] - 1] = (j - 1) as u32;
    }
    let cost = total_cost(x, y, &phi);
    Ok(Assignment {
        phi,
        cost,
        eps: 0.0,
    })
}

/// The EMD loss `Σ‖x_i − y_φ(i)‖²/N` (auction assignment) and its gradient with respect to
/// `x` (φ fixed): `2(x_i − y_φ(i))/N`, shape `N × 3` like `x`.
pub fn emd_loss(
    x: &[Point3],
    y: &[Point3],
    cfg: &AuctionConfig,
) -> Result<(f64, Vec<Point3>, Assignment)> {
    let a = auction(x, y, cfg)?;
    let n = x.len() as f32;
    let grad = x
        .iter()
        .zip(&a.phi)
        .map(|(p, &j)| {
            let q = y[j as usize];
            [
                2.0 * (p[0] - q[0]) / n,
                2.0 * (p[1] - q[1]) / n,
                2.0 * (p[2] - q[2]) / n,
            ]
        })
        .collect();
    Ok((a.cost / x.len() as f64, grad, a))
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn cloud(n: usize, r: &mut Rng, s: f64) -> Vec<Point3> {
        (0..n)
            .map(|_| {
                [
                    r.range(-s, s) as f32,
                    r.range(-s, s) as f32,
                    r.range(-s, s) as f32,
                ]
            })
            .collect()
    }

    fn is_bijection(phi: &[u32]) -> bool {
        let mut seen = vec![false; phi.len()];
        phi.iter().all(|&j| {
            let j = j as usize;
            j < seen.len() && !std::mem::replace(&mut seen[j], true)
        })
    }

    #[test]
    fn hungarian_matches_brute_force_on_tiny_sets() {
        let mut r = Rng::new(11);
        for trial in 0..20 {
            let n = 2 + trial % 5;
            let x = cloud(n, &mut r, 1.0);
            let y = cloud(n, &mut r, 1.0);
            // All permutations (n ≤ 6).
            let mut perm: Vec<u32> = (0..n as u32).collect();
            let mut best = f64::INFINITY;
            permute(&mut perm, 0, &mut |p| {
                best = best.min(total_cost(&x, &y, p))
            });
            let h = hungarian(&x, &y).unwrap();
            assert!(is_bijection(&h.phi));
            assert!((h.cost - best).abs() < 1e-9, "{} vs {best}", h.cost);
        }
    }

    fn permute(p: &mut Vec<u32>, k: usize, f: &mut dyn FnMut(&[u32])) {
        if k == p.len() {
            f(p);
            return;
        }
        for i in k..p.len() {
            p.swap(k, i);
            permute(p, k + 1, f);
            p.swap(k, i);
        }
    }

    #[test]
    fn auction_is_within_its_epsilon_bound_of_hungarian() {
        let mut r = Rng::new(12);
        for &(n, s_noise) in &[(50usize, 0.5f64), (200, 0.05), (300, 0.01), (300, 1.0)] {
            let y = cloud(n, &mut r, 1.0);
            // x = a shuffled, perturbed copy of y (the training situation) or independent.
            let mut x: Vec<Point3> = y
                .iter()
                .map(|p| {
                    [
                        p[0] + r.range(-s_noise, s_noise) as f32,
                        p[1] + r.range(-s_noise, s_noise) as f32,
                        p[2] + r.range(-s_noise, s_noise) as f32,
                    ]
                })
                .collect();
            r.shuffle(&mut x);
            let h = hungarian(&x, &y).unwrap();
            let a = auction(&x, &y, &AuctionConfig::default()).unwrap();
            assert!(is_bijection(&a.phi));
            assert!(a.cost >= h.cost - 1e-6 * h.cost.max(1e-12));
            // f32 cost rounding adds a little on top of the n·ε bound.
            let bound = h.cost + n as f64 * a.eps + 1e-5 * h.cost;
            assert!(
                a.cost <= bound,
                "n {n}: auction {} > {bound} (opt {})",
                a.cost,
                h.cost
            );
            // A loose ε still respects its (looser) bound.
            let loose = AuctionConfig {
                eps_rel: 0.5,
                scaling: 4.0,
            };
            let a = auction(&x, &y, &loose).unwrap();
            assert!(a.cost <= h.cost + n as f64 * a.eps + 1e-5 * h.cost);
        }
    }

    #[test]
    fn emd_of_a_permuted_copy_is_zero_and_gradient_matches_finite_differences() {
        let mut r = Rng::new(13);
        let y = cloud(100, &mut r, 1.0);
        let mut x = y.clone();
        r.shuffle(&mut x);
        let (l, g, _) = emd_loss(&x, &y, &AuctionConfig::default()).unwrap();
        assert!(l.abs() < 1e-12);
        assert!(g.iter().flatten().all(|v| v.abs() < 1e-6));
        // Gradient with φ fixed: perturb one coordinate slightly (the assignment is stable).
        let xs: Vec<Point3> = x
            .iter()
            .map(|p| [p[0] + 0.01, p[1] - 0.02, p[2] + 0.005])
            .collect();
        let (l0, g0, a0) = emd_loss(&xs, &y, &AuctionConfig::default()).unwrap();
        let h = 1e-3f32;
        let mut xp = xs.clone();
        xp[7][1] += h;
        let mut xm = xs.clone();
        xm[7][1] -= h;
        let lp = total_cost(&xp, &y, &a0.phi) / 100.0;
        let lm = total_cost(&xm, &y, &a0.phi) / 100.0;
        let fd = (lp - lm) / (2.0 * h as f64);
        assert!((fd - g0[7][1] as f64).abs() < 1e-4, "{fd} vs {}", g0[7][1]);
        assert!(l0 > 0.0);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let a = vec![[0.0f32; 3]; 3];
        let b = vec![[0.0f32; 3]; 4];
        assert!(auction(&a, &b, &AuctionConfig::default()).is_err());
        assert!(hungarian(&a, &b).is_err());
        assert!(auction(&[], &[], &AuctionConfig::default()).is_err());
        let nan = vec![[f32::NAN, 0.0, 0.0]; 3];
        assert!(auction(&nan, &a, &AuctionConfig::default()).is_err());
        // All points equal: zero cost.
        let s = auction(&a, &a, &AuctionConfig::default()).unwrap();
        assert_eq!(s.cost, 0.0);
    }
}
