//! Short sorts side by side: the standard `sort_unstable` against [`sort_u64`] (an AVX2
//! sorting network for 12–64 keys where the CPU has AVX2), on the key counts of the
//! per-point fits (16, 32, 64 residuals) and the k-NN selection (63, 64 candidates), random
//! f64 keys. Both must give the same order (checked).
//!
//! `cargo run --release -p gpcd-core --example sort_speed`

use gpcd_core::util::Rng;
use gpcd_core::util::order::{f64_key, sort_path, sort_u64};
use std::time::Instant;

fn main() {
    let mut rng = Rng::new(3);
    let sorts = 200_000;
    println!("sort_u64 path: {}", sort_path());
    println!("keys  sort_unstable ns  sort_u64 ns  ratio");
    for len in [8usize, 9, 12, 14, 16, 17, 24, 32, 33, 48, 63, 64] {
        let data: Vec<u64> = (0..len * 1024).map(|_| f64_key(rng.normal())).collect();
        let time = |f: &dyn Fn(&mut [u64])| {
            let mut v = vec![0u64; len];
            let mut check = 0u64;
            let t = Instant::now();
            for s in 0..sorts {
                let at = (s % 1024) * len;
                v.copy_from_slice(&data[at..at + len]);
                f(&mut v);
                check = check.wrapping_mul(31).wrapping_add(v[s % len]);
            }
            (t.elapsed().as_nanos() as f64 / sorts as f64, check)
        };
        let (std_ns, a) = time(&|v| v.sort_unstable());
        let (net_ns, b) = time(&|v| sort_u64(v));
        assert_eq!(a, b, "the two sorts disagree");
        println!(
            "{len:4}  {std_ns:16.1}  {net_ns:11.1}  {:5.2}",
            std_ns / net_ns
        );
    }
}
