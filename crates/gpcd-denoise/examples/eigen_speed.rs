//! The per-point fits' 3×3 eigen problems side by side: cyclic Jacobi (`sym3_eigen`)
//! against the closed form with Jacobi fallback (`sym3_least`), on the covariances of
//! noisy planar neighbourhoods (the street and object clouds' common case) and of
//! line-like ones (poles, wires: the fallback). Prints ns per call, the share that fell
//! back, and the largest normal and eigenvalue differences.
//!
//! `cargo run --release -p gpcd-denoise --example eigen_speed`

use gpcd_core::util::Rng;
use gpcd_denoise::classical::local::{LEAST_GAP, sym3_eigen, sym3_least};
use std::time::Instant;

/// Covariance of `k` points spread `spread` along three random orthonormal axes.
fn covariance(rng: &mut Rng, spread: [f64; 3], k: usize) -> [[f64; 3]; 3] {
    let a = [rng.normal(), rng.normal(), rng.normal()];
    let la = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let n = a.map(|x| x / la);
    let t = if n[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let u = normalise(cross(n, t));
    let v = cross(n, u);
    let mut c = [[0.0; 3]; 3];
    let mut mean = [0.0; 3];
    let pts: Vec<[f64; 3]> = (0..k)
        .map(|_| {
            let (x, y, z) = (rng.normal(), rng.normal(), rng.normal());
            std::array::from_fn(|i| {
                x * spread[0] * n[i] + y * spread[1] * u[i] + z * spread[2] * v[i]
            })
        })
        .collect();
    for p in &pts {
        (0..3).for_each(|i| mean[i] += p[i] / k as f64);
    }
    for p in &pts {
        for i in 0..3 {
            for j in 0..3 {
                c[i][j] += (p[i] - mean[i]) * (p[j] - mean[j]) / k as f64;
            }
        }
    }
    c
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalise(a: [f64; 3]) -> [f64; 3] {
    let l = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    a.map(|x| x / l)
}

fn main() {
    let mut rng = Rng::new(4);
    println!("LEAST_GAP {LEAST_GAP}");
    println!("case            jacobi ns  closed ns  ratio  max |1-|n.n'||  max dλ/λmax");
    for (name, spread) in [
        ("plane σ/r 0.1", [0.1, 1.0, 1.0]),
        ("plane σ/r 0.3", [0.3, 1.0, 0.7]),
        ("plane σ/r 0.01", [0.01, 1.0, 0.5]),
        ("line (pole)", [0.05, 0.05, 1.0]),
    ] {
        let covs: Vec<_> = (0..4096)
            .map(|_| covariance(&mut rng, spread, 32))
            .collect();
        let reps = 100;
        let time = |f: &dyn Fn([[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3])| {
            let t = Instant::now();
            let mut sink = 0.0;
            for _ in 0..reps {
                for c in &covs {
                    sink += f(*c).1[0][2];
                }
            }
            (
                t.elapsed().as_nanos() as f64 / (reps * covs.len()) as f64,
                sink,
            )
        };
        let (jn, _) = time(&sym3_eigen);
        let (cn, _) = time(&sym3_least);
        let (mut dn, mut dl) = (0.0f64, 0.0f64);
        for c in &covs {
            let (lj, ej) = sym3_eigen(*c);
            let (lc, ec) = sym3_least(*c);
            let d = ej[0][0] * ec[0][0] + ej[0][1] * ec[0][1] + ej[0][2] * ec[0][2];
            dn = dn.max(1.0 - d.abs());
            for i in 0..3 {
                dl = dl.max((lj[i] - lc[i]).abs() / lj[2]);
            }
        }
        println!(
            "{name:14}  {jn:9.1}  {cn:9.1}  {:5.2}  {dn:14.2e}  {dl:11.2e}",
            jn / cn
        );
    }
}
