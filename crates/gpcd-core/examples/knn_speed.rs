//! Self k-NN on the k-d tree against the uniform grid, side by side in one run, on two
//! synthetic surfaces: a noisy unit sphere (10K points, an object cloud) and a street-like
//! patch (35K points: a 20 m × 3 m road and a façade rising behind it, 2 cm of noise).
//! Both paths must return the same squared distances (checked, printed).
//!
//! ```sh
//! cargo run --release -p gpcd-core --example knn_speed
//! ```

use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::{knn_self, knn_self_tree};
use gpcd_core::util::Rng;
use std::time::Instant;

fn sphere(n: usize, rng: &mut Rng) -> Vec<Point3> {
    (0..n)
        .map(|_| {
            let u = 2.0 * rng.uniform() - 1.0;
            let phi = std::f64::consts::TAU * rng.uniform();
            let w = (1.0 - u * u).sqrt();
            let r = 1.0 + 0.01 * rng.normal();
            [
                (r * w * phi.cos()) as f32,
                (r * w * phi.sin()) as f32,
                (r * u) as f32,
            ]
        })
        .collect()
}

fn street(n: usize, rng: &mut Rng) -> Vec<Point3> {
    (0..n)
        .map(|_| {
            let x = 20.0 * rng.uniform();
            let s = 5.0 * rng.uniform();
            // s < 3: the road (y = s, z = 0); above: the façade at y = 3, z = 3 (s − 3).
            let (y, z) = if s < 3.0 {
                (s, 0.0)
            } else {
                (3.0, 3.0 * (s - 3.0))
            };
            [
                x as f32,
                (y + 0.02 * rng.normal()) as f32,
                (z + 0.02 * rng.normal()) as f32,
            ]
        })
        .collect()
}

fn main() {
    let mut rng = Rng::new(12345);
    let clouds = [
        ("sphere 10K", sphere(10_000, &mut rng)),
        ("street 35K", street(35_000, &mut rng)),
    ];
    println!("| cloud | k | k-d tree ms | grid ms | tree / grid | same distances |");
    println!("|---|---:|---:|---:|---:|---|");
    for (name, pts) in &clouds {
        for k in [8usize, 16, 17, 32, 64] {
            let t = Instant::now();
            let tree = knn_self_tree(pts, k, true);
            let tree_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let grid = knn_self(pts, k, true);
            let grid_s = t.elapsed().as_secs_f64();
            println!(
                "| {name} | {k} | {:.1} | {:.1} | {:.2} | {} |",
                tree_s * 1e3,
                grid_s * 1e3,
                tree_s / grid_s,
                tree.dist2 == grid.dist2
            );
        }
    }
}
