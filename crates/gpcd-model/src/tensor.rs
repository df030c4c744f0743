//! Dense row-major f32 matrices and the one matrix-multiply wrapper (on the `gemm` crate)
//! used by the reverse-mode graph.
//!
//! Everything the trainer computes is a 2-D matrix: rows are points, edges or queries, columns
//! are channels. Linear weights keep PyTorch's `(out, in)` layout so published weights load
//! by name without transposition.

use gpcd_core::error::{Error, Result};

/// A row-major matrix of `rows × cols` f32 values.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mat {
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// `rows * cols` values, row-major.
    pub data: Vec<f32>,
}

impl Mat {
    /// A zero matrix.
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Mat {
            rows,
            cols,
            data: vec![0.0; rows * cols],
        }
    }

    /// A matrix from row-major data; fails when the length does not match.
    pub fn from_vec(rows: usize, cols: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != rows * cols {
            return Err(Error::Mismatch(format!(
                "matrix {rows}x{cols} needs {} values, got {}",
                rows * cols,
                data.len()
            )));
        }
        Ok(Mat { rows, cols, data })
    }

    /// An `n × 3` matrix of points.
    pub fn from_points(points: &[[f32; 3]]) -> Self {
        Mat {
            rows: points.len(),
            cols: 3,
            data: points.iter().flatten().copied().collect(),
        }
    }

    /// Row `i`.
    #[inline]
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// Row `i`, mutable.
    #[inline]
    pub fn row_mut(&mut self, i: usize) -> &mut [f32] {
        &mut self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// Element `(i, j)`.
    #[inline]
    pub fn at(&self, i: usize, j: usize) -> f32 {
        self.data[i * self.cols + j]
    }

    /// `self += other` element-wise (same shape).
    pub fn add_assign(&mut self, other: &Mat) {
        debug_assert_eq!((self.rows, self.cols), (other.rows, other.cols));
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a += b;
        }
    }

    /// True when every value is finite.
    pub fn all_finite(&self) -> bool {
        self.data.iter().all(|v| v.is_finite())
    }
}

/// Below this many multiply-adds a product runs on the calling thread (threading overhead
/// dominates small products; the trainer parallelises over patches instead).
const PAR_THRESHOLD: usize = 1 << 22;

/// A strided view of a matrix operand: element `(r, c)` is `data[offset + r·rs + c·cs]`.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    /// Backing storage.
    pub data: &'a [f32],
    /// Index of element (0, 0).
    pub offset: usize,
    /// Row stride.
    pub rs: usize,
    /// Column stride.
    pub cs: usize,
}

impl<'a> View<'a> {
    /// A row-major `rows × cols` matrix (`transposed`: stored as `cols × rows`, viewed
    /// transposed).
    pub fn dense(data: &'a [f32], rows: usize, cols: usize, transposed: bool) -> Self {
        if transposed {
            View {
                data,
                offset: 0,
                rs: 1,
                cs: rows,
            }
        } else {
            View {
                data,
                offset: 0,
                rs: cols,
                cs: 1,
            }
        }
    }

    fn check(&self, rows: usize, cols: usize, what: &str) {
        if rows == 0 || cols == 0 {
            return;
        }
        let last = self.offset + (rows - 1) * self.rs + (cols - 1) * self.cs;
        assert!(
            last < self.data.len(),
            "matmul: {what} view {rows}x{cols} (offset {}, strides {}/{}) exceeds {} values",
            self.offset,
            self.rs,
            self.cs,
            self.data.len()
        );
    }
}

/// `c (m×n) [+]= a (m×k) · b (k×n)` on strided views. `c` is written at
/// `c[c_offset + r·c_rs + col]` (unit column stride). With `accumulate` the product is
/// added, otherwise `c` is overwritten.
pub fn matmul_view(
    c: &mut [f32],
    c_offset: usize,
    c_rs: usize,
    a: View<'_>,
    b: View<'_>,
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let last_c = c_offset + (m - 1) * c_rs + (n - 1);
    assert!(last_c < c.len(), "matmul: output view exceeds its buffer");
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                c[c_offset + r * c_rs..c_offset + r * c_rs + n].fill(0.0);
            }
        }
        return;
    }
    a.check(m, k, "left");
    b.check(k, n, "right");
    let par = if m * n * k >= PAR_THRESHOLD {
        gemm::Parallelism::Rayon(rayon::current_num_threads())
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: `check` and the assert above guarantee that every element the strided views
    // address lies inside its slice; `c` is borrowed mutably and cannot alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr().add(c_offset),
            1,
            c_rs as isize,
            accumulate,
            a.data.as_ptr().add(a.offset),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr().add(b.offset),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// `c (m×n) = [c +] op(a) · op(b)` where `op(a)` is `m×k` and `op(b)` is `k×n`.
///
/// `a` is stored row-major as `m×k`, or as `k×m` when `a_t` (so `op(a) = aᵀ`); likewise `b`
/// as `k×n`, or `n×k` when `b_t`. With `accumulate` the product is added to `c`, otherwise
/// `c` is overwritten.
pub fn matmul(
    c: &mut [f32],
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
) {
    matmul_view(
        c,
        0,
        n,
        View::dense(a, m, k, a_t),
        View::dense(b, k, n, b_t),
        m,
        k,
        n,
        accumulate,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn naive(a: &Mat, b: &Mat) -> Mat {
        let mut c = Mat::zeros(a.rows, b.cols);
        for i in 0..a.rows {
            for j in 0..b.cols {
                let mut s = 0.0;
                for p in 0..a.cols {
                    s += a.at(i, p) * b.at(p, j);
                }
                c.data[i * b.cols + j] = s;
            }
        }
        c
    }

    fn transpose(a: &Mat) -> Mat {
        let mut t = Mat::zeros(a.cols, a.rows);
        for i in 0..a.rows {
            for j in 0..a.cols {
                t.data[j * a.rows + i] = a.at(i, j);
            }
        }
        t
    }

    fn random(rows: usize, cols: usize, r: &mut Rng) -> Mat {
        Mat {
            rows,
            cols,
            data: (0..rows * cols).map(|_| r.normal() as f32).collect(),
        }
    }

    #[test]
    fn matmul_all_transpose_combinations_match_naive() {
        let mut r = Rng::new(4);
        let (m, k, n) = (7, 5, 9);
        let a = random(m, k, &mut r);
        let b = random(k, n, &mut r);
        let want = naive(&a, &b);
        let at = transpose(&a);
        let bt = transpose(&b);
        for (aa, a_t) in [(&a, false), (&at, true)] {
            for (bb, b_t) in [(&b, false), (&bt, true)] {
                let mut c = vec![1.0; m * n];
                matmul(&mut c, &aa.data, a_t, &bb.data, b_t, m, k, n, false);
                for (x, y) in c.iter().zip(&want.data) {
                    assert!((x - y).abs() < 1e-4, "{a_t} {b_t}: {x} vs {y}");
                }
                // Accumulate adds onto what is there.
                matmul(&mut c, &aa.data, a_t, &bb.data, b_t, m, k, n, true);
                for (x, y) in c.iter().zip(&want.data) {
                    assert!((x - 2.0 * y).abs() < 1e-4);
                }
            }
        }
    }
}
