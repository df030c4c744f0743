//! A small, fully reproducible pseudo-random generator (xoshiro256++ seeded by SplitMix64).
//!
//! We keep our own generator rather than depend on `rand` so that every seeded result in the
//! project (noise, sampling, scenes, training batches) stays bit-identical across dependency
//! upgrades. Parallel code derives one independent stream per work item with
//! [`Rng::stream`], so results do not depend on the thread count.

/// xoshiro256++ state. Not cryptographic.
#[derive(Clone, Debug)]
pub struct Rng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    /// A generator from a 64-bit seed.
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let s = [
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
        ];
        Rng {
            s,
            spare_normal: None,
        }
    }

    /// An independent generator for work item `stream` of a seeded job.
    pub fn stream(seed: u64, stream: u64) -> Self {
        let mut x = seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
        let mixed = splitmix64(&mut x) ^ stream;
        Rng::new(mixed)
    }

    /// The generator's whole state as text (four words and the spare normal, hex), so a
    /// checkpointed run can continue exactly where it stopped ([`Rng::from_state`]).
    pub fn state(&self) -> String {
        let spare = self
            .spare_normal
            .map_or_else(|| "-".to_owned(), |z| format!("{:016x}", z.to_bits()));
        format!(
            "{:016x} {:016x} {:016x} {:016x} {spare}",
            self.s[0], self.s[1], self.s[2], self.s[3]
        )
    }

    /// The generator [`Rng::state`] wrote; `None` for any other text.
    pub fn from_state(text: &str) -> Option<Rng> {
        let parts: Vec<&str> = text.split_whitespace().collect();
        let [a, b, c, d, spare] = parts.as_slice() else {
            return None;
        };
        let word = |w: &str| u64::from_str_radix(w, 16).ok();
        let s = [word(a)?, word(b)?, word(c)?, word(d)?];
        let spare_normal = match *spare {
            "-" => None,
            w => Some(f64::from_bits(word(w)?)),
        };
        Some(Rng { s, spare_normal })
    }

    /// Next raw 64 bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let result = (self.s[0].wrapping_add(self.s[3]))
            .rotate_left(23)
            .wrapping_add(self.s[0]);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1) with 53 bits of precision.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    #[inline]
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in [0, n). `n` must be > 0.
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        debug_assert!(n > 0);
        // Lemire's multiply-shift; the bias is < n / 2^64, negligible here.
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Standard normal N(0, 1) by the polar Box–Muller method.
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        loop {
            let u = 2.0 * self.uniform() - 1.0;
            let v = 2.0 * self.uniform() - 1.0;
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let m = (-2.0 * s.ln() / s).sqrt();
                self.spare_normal = Some(v * m);
                return u * m;
            }
        }
    }

    /// Laplace with location 0 and scale `b` (density e^{-|x|/b} / 2b).
    pub fn laplace(&mut self, b: f64) -> f64 {
        // Inverse CDF on u in (-1/2, 1/2).
        let u = self.uniform() - 0.5;
        let a = (1.0 - 2.0 * u.abs()).max(f64::MIN_POSITIVE);
        -b * u.signum() * a.ln()
    }

    /// A point uniformly distributed in the ball of radius `r` (rejection sampling).
    pub fn in_ball(&mut self, r: f64) -> [f64; 3] {
        loop {
            let p = [
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
            ];
            if p[0] * p[0] + p[1] * p[1] + p[2] * p[2] <= 1.0 {
                return [p[0] * r, p[1] * r, p[2] * r];
            }
        }
    }

    /// A unit vector uniformly distributed on the sphere.
    pub fn unit_vector(&mut self) -> [f64; 3] {
        loop {
            let p = [self.normal(), self.normal(), self.normal()];
            let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            if n > 1e-12 {
                return [p[0] / n, p[1] / n, p[2] / n];
            }
        }
    }

    /// Fisher–Yates shuffle.
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            let j = self.below(i + 1);
            items.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_state_continues_the_same_sequence() {
        for draws in [0usize, 1, 2, 7] {
            let mut a = Rng::new(42);
            for _ in 0..draws {
                a.normal(); // odd counts leave a spare normal in the state
            }
            let mut b = Rng::from_state(&a.state()).expect("own state parses");
            let next = |r: &mut Rng| (r.normal().to_bits(), r.next_u64(), r.below(1000));
            for _ in 0..5 {
                assert_eq!(next(&mut a), next(&mut b), "after {draws} normals");
            }
        }
        for bad in ["", "1 2 3 4", "1 2 3 4 5 6", "x 2 3 4 -", "1 2 3 4 zz"] {
            assert!(Rng::from_state(bad).is_none(), "{bad:?}");
        }
    }

    #[test]
    fn same_seed_same_sequence_and_streams_differ() {
        let a: Vec<u64> = (0..8)
            .map({
                let mut r = Rng::new(7);
                move |_| r.next_u64()
            })
            .collect();
        let mut r = Rng::new(7);
        let b: Vec<u64> = (0..8).map(|_| r.next_u64()).collect();
        assert_eq!(a, b);
        let mut s0 = Rng::stream(7, 0);
        let mut s1 = Rng::stream(7, 1);
        assert_ne!(s0.next_u64(), s1.next_u64());
    }

    #[test]
    fn normal_and_laplace_moments() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let (mut m, mut v) = (0.0, 0.0);
        for _ in 0..n {
            let z = r.normal();
            m += z;
            v += z * z;
        }
        m /= n as f64;
        v = v / n as f64 - m * m;
        assert!(m.abs() < 0.01, "mean {m}");
        assert!((v - 1.0).abs() < 0.02, "var {v}");
        // Laplace(b): mean |x| = b, var = 2 b^2.
        let b = 0.5;
        let (mut a, mut v2) = (0.0, 0.0);
        for _ in 0..n {
            let x = r.laplace(b);
            a += x.abs();
            v2 += x * x;
        }
        assert!((a / n as f64 - b).abs() < 0.01);
        assert!((v2 / n as f64 - 2.0 * b * b).abs() < 0.02);
    }
}
