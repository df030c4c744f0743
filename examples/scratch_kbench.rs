use gpcd::model::kernels::*;
use std::time::Instant;
fn main() {
    let mut rng = gpcd::util::Rng::new(1);
    let pts: Vec<f32> = (0..3000).map(|_| rng.range(-1.0, 1.0) as f32).collect();
    let q: Vec<f32> = (0..3000).map(|_| rng.range(-1.0, 1.0) as f32).collect();
    for _ in 0..3 {
        let t = Instant::now();
        for _ in 0..20 { std::hint::black_box(gpcd::model::dense_knn::knn_brute(&q, &pts, 3, 4, false)); }
        println!("knn_brute 1000x1000 k4: {:.3} ms", t.elapsed().as_secs_f64() / 20.0 * 1e3);
    }
    for &(k, n, rows) in &[(128usize, 128usize, 128usize)] {
        let w: Vec<f32> = (0..k*n).map(|_| rng.range(-0.1, 0.1) as f32).collect();
        let d = Dense::new(k, n, w, Some(vec![0.01; n]));
        let x: Vec<f32> = (0..rows*k).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        let mut y = vec![0f32; rows*n];
        for (name, b, p) in [("avx512", Backend::Avx512, Precision::F32), ("amx", Backend::Avx512, Precision::Bf16)] {
            let reps = (200_000_000 / d.flops(rows)).max(3);
            let mut best = f64::MAX;
            for _ in 0..5 {
                let t = Instant::now();
                for _ in 0..reps { d.forward_with(b, p, &x, k, rows, &mut y, n, Epilogue::RELU); }
                best = best.min(t.elapsed().as_secs_f64() / reps as f64);
            }
            println!("{name:9} k{k} n{n} rows{rows}: {:.1} GFLOP/s", d.flops(rows) as f64 / best / 1e9);
        }
    }
}
