//! Single-thread cost of one UniNet inference step and its kNN (issue 6).
//!
//! Usage: cargo run --release --example uninet_speed [-- N REPS [WEIGHTS]]
//! (defaults: 10000 points of the bench's noisy torus, 30 reps, models/uninet-psr.safetensors).
//! Runs everything on a one-thread rayon pool, so the calling thread's CPU time is all of
//! the work. Prints CPU milliseconds per call (mean and best) for the whole forward, the kNN
//! graph alone (Morton-sorted and random order) and the network on precomputed geometry.

use gpcd::geometry::Point3;
use gpcd::geometry::knn::{knn_self, knn_self_tree};
use gpcd::model::kernels::thread_cpu_ns;
use gpcd::model::uninet::{UniGeometry, UniNet};
use std::path::PathBuf;

fn time(label: &str, reps: usize, mut f: impl FnMut()) {
    f();
    let mut v = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = thread_cpu_ns();
        f();
        v.push((thread_cpu_ns() - t0) as f64 * 1e-6);
    }
    let mean = v.iter().sum::<f64>() / reps as f64;
    let best = v.iter().cloned().fold(f64::INFINITY, f64::min);
    println!("{label:<34} mean {mean:>7.2} CPU-ms   best {best:>7.2} CPU-ms");
}

fn main() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("rayon pool");
    pool.install(run);
}

fn run() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let n: usize = args.first().map_or(10_000, |s| s.parse().expect("N"));
    let reps: usize = args.get(1).map_or(30, |s| s.parse().expect("REPS"));
    let weights = args.get(2).map_or(
        PathBuf::from("models/uninet-psr.safetensors"),
        PathBuf::from,
    );
    let net = UniNet::load(&weights).unwrap_or_else(|e| panic!("{e}"));
    let cloud = gpcd::geometry::primitives::noisy_torus(n, 7);
    println!(
        "{n} points, {} rayon threads, {reps} reps",
        rayon::current_num_threads()
    );
    // A spatially coherent order like the forward's internal Morton order (a coarse grid key).
    let mut sorted: Vec<Point3> = cloud.clone();
    sorted.sort_by_key(|p| {
        let q = |v: f32| ((v + 2.0) * 64.0) as u32;
        (q(p[2]), q(p[1]), q(p[0]))
    });
    if std::env::var("UNINET_SPEED_KNN_ONLY").is_ok() {
        time("knn_self k=8 (random order)", reps, || {
            std::hint::black_box(knn_self(&cloud, net.cfg.k, false));
        });
        return;
    }
    time("uninet forward (input order)", reps, || {
        std::hint::black_box(net.forward(&cloud).unwrap());
    });
    time("knn_self k=8 (random order)", reps, || {
        std::hint::black_box(knn_self(&cloud, net.cfg.k, false));
    });
    time("knn_self k=8 (sorted)", reps, || {
        std::hint::black_box(knn_self(&sorted, net.cfg.k, false));
    });
    for k in [1, 8, 16, 32] {
        time(&format!("knn_self_tree k={k} (random order)"), reps, || {
            std::hint::black_box(knn_self_tree(&cloud, k, false));
        });
        time(&format!("knn_self k={k} (random order)"), reps, || {
            std::hint::black_box(knn_self(&cloud, k, false));
        });
    }
    time("UniGeometry::new (sorted)", reps, || {
        std::hint::black_box(UniGeometry::new(&sorted, net.cfg.k).unwrap());
    });
    let geo = UniGeometry::new(&sorted, net.cfg.k).unwrap();
    time("forward_geometry (sorted)", reps, || {
        std::hint::black_box(net.forward_geometry(&geo));
    });
}
