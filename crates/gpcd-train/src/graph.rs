//! A compact reverse-mode automatic differentiation tape for the layers our networks use.
//!
//! **Why our own and not burn/candle** (recorded decision, issue 6): the networks here are
//! a handful of op kinds — Linear, ReLU, BatchNorm (train and eval), row gather (kNN edge
//! construction), grouped max-pool with argmax routing (EdgeConv), grouped weighted sums
//! (PSR's distance-weighted fusion), concat, add/sub/scale. shared/spec/rust-notes.md
//! measured on this machine: burn Flex 125–166 ms per MLP train step vs 117–155 ms for a
//! hand-written `gemm` backward; the frameworks are 4–40× slower on gather and EdgeConv,
//! which dominate UniNet and both backbones; burn costs ≈18.5 min of cold build (candle 5 min
//! and 3× slower training). A tape with an explicit backward per op on `gemm` (already a
//! dependency) is as fast as the best framework on the matmuls, much faster on the graph ops,
//! adds no build time, and keeps training and inference in one numeric convention. Every op
//! is checked against finite differences in the tests below.
//!
//! Usage: build a [`Graph`], add inputs ([`Graph::constant`]) and parameters
//! ([`Graph::param`]), compose ops, then call [`Graph::backward`] with the gradient of the
//! loss with respect to one output (the caller computes the loss and its gradient, e.g. the
//! EMD or an MSE). Parameter gradients come back keyed by the caller's parameter id.

use gpcd_model::tensor::{Mat, View, matmul_view};

/// A value on the tape (index of its node).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Var(usize);

/// BatchNorm epsilon (PyTorch's default, used by both backbones).
pub const BN_EPS: f32 = 1e-5;

/// How a BatchNorm node normalises.
#[derive(Clone, Debug)]
pub enum BnMode<'a> {
    /// Batch statistics over the rows (training); the node records them for running averages.
    Train,
    /// Running statistics (inference): per-column mean and (biased) variance.
    Eval { mean: &'a [f32], var: &'a [f32] },
}

enum Op {
    Constant,
    Param(usize),
    /// `y = Σ_p x_p · W[:, off_p .. off_p + c_p]ᵀ + b`.
    Linear {
        parts: Vec<(Var, usize)>,
        w: Var,
        b: Option<Var>,
    },
    Columns {
        x: Var,
        from: usize,
    },
    Relu(Var),
    Add(Var, Var),
    Sub(Var, Var),
    Scale(Var, f32),
    Concat(Vec<Var>),
    ConcatRows(Vec<Var>),
    Gather {
        x: Var,
        idx: Vec<u32>,
    },
    GroupMax {
        x: Var,
        arg: Vec<u32>,
    },
    GroupSum {
        x: Var,
        k: usize,
        w: Option<Vec<f32>>,
    },
    BatchNorm {
        x: Var,
        gamma: Var,
        beta: Var,
        xhat: Mat,
        inv_std: Vec<f32>,
        train: bool,
        mean: Vec<f32>,
        var: Vec<f32>,
    },
}

struct Node {
    val: Mat,
    op: Op,
    needs_grad: bool,
}

/// The tape: every value computed so far, in order, with how it was computed.
#[derive(Default)]
pub struct Graph {
    nodes: Vec<Node>,
}

/// Gradients of one backward pass, per node.
pub struct Gradients {
    grads: Vec<Option<Mat>>,
    params: Vec<(usize, usize)>,
}

impl Gradients {
    /// Gradient of `v` (None when `v` does not influence the output or needs no gradient).
    pub fn get(&self, v: Var) -> Option<&Mat> {
        self.grads.get(v.0).and_then(|g| g.as_ref())
    }

    /// `(param id, gradient)` for every parameter node that received a gradient. A parameter
    /// added to the graph twice appears twice; callers sum.
    pub fn params(&self) -> impl Iterator<Item = (usize, &Mat)> + '_ {
        self.params
            .iter()
            .filter_map(|&(pid, node)| self.grads[node].as_ref().map(|g| (pid, g)))
    }
}

fn relu_inplace(m: &mut Mat) {
    for v in &mut m.data {
        if *v < 0.0 {
            *v = 0.0;
        }
    }
}

impl Graph {
    /// An empty tape.
    pub fn new() -> Self {
        Graph { nodes: Vec::new() }
    }

    fn push(&mut self, val: Mat, op: Op, needs_grad: bool) -> Var {
        self.nodes.push(Node {
            val,
            op,
            needs_grad,
        });
        Var(self.nodes.len() - 1)
    }

    fn ng(&self, v: Var) -> bool {
        self.nodes[v.0].needs_grad
    }

    /// The value of `v`.
    pub fn value(&self, v: Var) -> &Mat {
        &self.nodes[v.0].val
    }

    /// Number of nodes on the tape.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// True when nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// An input that needs no gradient.
    pub fn constant(&mut self, m: Mat) -> Var {
        self.push(m, Op::Constant, false)
    }

    /// An input whose gradient is wanted (for gradient checks of inputs).
    pub fn leaf(&mut self, m: Mat) -> Var {
        self.push(m, Op::Param(usize::MAX), true)
    }

    /// A trainable parameter with the caller's id `pid` (its value is copied onto the tape).
    pub fn param(&mut self, pid: usize, m: &Mat) -> Var {
        self.push(m.clone(), Op::Param(pid), true)
    }

    /// `y = x·wᵀ + b`: x is `n × in`, w is `out × in` (PyTorch layout), b has `out` values.
    pub fn linear(&mut self, x: Var, w: Var, b: Option<Var>) -> Var {
        let cin = self.value(x).cols;
        assert_eq!(
            cin,
            self.value(w).cols,
            "linear: input has {cin} channels, weight expects {}",
            self.value(w).cols
        );
        self.linear_parts(&[(x, 0)], w, b)
    }

    /// A linear layer on inputs given in column blocks, without concatenating them:
    /// `y = Σ_p x_p · W[:, off_p .. off_p + cols(x_p)]ᵀ + b`. Blocks of `w` not named by a
    /// part are unused (their gradient stays zero).
    pub fn linear_parts(&mut self, parts: &[(Var, usize)], w: Var, b: Option<Var>) -> Var {
        let wv = self.value(w);
        let (cout, win) = (wv.rows, wv.cols);
        let n = self.value(parts[0].0).rows;
        let mut y = Mat::zeros(n, cout);
        for (i, &(x, off)) in parts.iter().enumerate() {
            let xv = self.value(x);
            assert_eq!(xv.rows, n, "linear: parts have different rows");
            assert!(
                off + xv.cols <= win,
                "linear: part exceeds the weight's columns"
            );
            let wb = View {
                data: &wv.data,
                offset: off,
                rs: 1,
                cs: win,
            };
            let xa = View::dense(&xv.data, n, xv.cols, false);
            matmul_view(&mut y.data, 0, cout, xa, wb, n, xv.cols, cout, i > 0);
        }
        if let Some(b) = b {
            let bv = &self.value(b).data;
            assert_eq!(bv.len(), cout, "linear: bias length");
            for r in y.data.chunks_mut(cout) {
                for (a, c) in r.iter_mut().zip(bv) {
                    *a += c;
                }
            }
        }
        let ng = parts.iter().any(|p| self.ng(p.0)) || self.ng(w) || b.is_some_and(|b| self.ng(b));
        self.push(
            y,
            Op::Linear {
                parts: parts.to_vec(),
                w,
                b,
            },
            ng,
        )
    }

    /// Columns `from .. to` of `x`.
    pub fn columns(&mut self, x: Var, from: usize, to: usize) -> Var {
        let xv = self.value(x);
        assert!(from <= to && to <= xv.cols, "columns: range");
        let mut y = Mat::zeros(xv.rows, to - from);
        for r in 0..xv.rows {
            y.row_mut(r).copy_from_slice(&xv.row(r)[from..to]);
        }
        let ng = self.ng(x);
        self.push(y, Op::Columns { x, from }, ng)
    }

    /// Element-wise `max(x, 0)`.
    pub fn relu(&mut self, x: Var) -> Var {
        let mut y = self.value(x).clone();
        relu_inplace(&mut y);
        let ng = self.ng(x);
        self.push(y, Op::Relu(x), ng)
    }

    /// `a + b` (same shape).
    pub fn add(&mut self, a: Var, b: Var) -> Var {
        let mut y = self.value(a).clone();
        let bv = self.value(b);
        assert_eq!((y.rows, y.cols), (bv.rows, bv.cols), "add: shapes");
        y.add_assign(bv);
        let ng = self.ng(a) || self.ng(b);
        self.push(y, Op::Add(a, b), ng)
    }

    /// `a − b` (same shape).
    pub fn sub(&mut self, a: Var, b: Var) -> Var {
        let mut y = self.value(a).clone();
        let bv = self.value(b);
        assert_eq!((y.rows, y.cols), (bv.rows, bv.cols), "sub: shapes");
        for (p, q) in y.data.iter_mut().zip(&bv.data) {
            *p -= q;
        }
        let ng = self.ng(a) || self.ng(b);
        self.push(y, Op::Sub(a, b), ng)
    }

    /// `c · x`.
    pub fn scale(&mut self, x: Var, c: f32) -> Var {
        let mut y = self.value(x).clone();
        for v in &mut y.data {
            *v *= c;
        }
        let ng = self.ng(x);
        self.push(y, Op::Scale(x, c), ng)
    }

    /// Columns of `parts` side by side (all with the same rows), in the order given.
    pub fn concat(&mut self, parts: &[Var]) -> Var {
        let rows = self.value(parts[0]).rows;
        let cols: usize = parts.iter().map(|&p| self.value(p).cols).sum();
        let mut y = Mat::zeros(rows, cols);
        let mut off = 0;
        for &p in parts {
            let pv = self.value(p);
            assert_eq!(pv.rows, rows, "concat: rows");
            for r in 0..rows {
                y.data[r * cols + off..r * cols + off + pv.cols].copy_from_slice(pv.row(r));
            }
            off += pv.cols;
        }
        let ng = parts.iter().any(|&p| self.ng(p));
        self.push(y, Op::Concat(parts.to_vec()), ng)
    }

    /// Rows of `parts` stacked (all with the same columns), in the order given.
    pub fn concat_rows(&mut self, parts: &[Var]) -> Var {
        let cols = self.value(parts[0]).cols;
        let mut data = Vec::new();
        for &p in parts {
            let pv = self.value(p);
            assert_eq!(pv.cols, cols, "concat_rows: columns");
            data.extend_from_slice(&pv.data);
        }
        let rows = data.len() / cols.max(1);
        let ng = parts.iter().any(|&p| self.ng(p));
        self.push(Mat { rows, cols, data }, Op::ConcatRows(parts.to_vec()), ng)
    }

    /// Row gather: `y[r] = x[idx[r]]` (kNN neighbourhoods, repeats of centre rows).
    pub fn gather(&mut self, x: Var, idx: Vec<u32>) -> Var {
        let xv = self.value(x);
        let c = xv.cols;
        let mut y = Mat::zeros(idx.len(), c);
        for (r, &i) in idx.iter().enumerate() {
            y.data[r * c..(r + 1) * c].copy_from_slice(xv.row(i as usize));
        }
        let ng = self.ng(x);
        self.push(y, Op::Gather { x, idx }, ng)
    }

    /// Channel-wise max over consecutive groups of `k` rows (`n·k × c → n × c`); the
    /// backward pass routes each output's gradient to the row that won (first on ties).
    pub fn group_max(&mut self, x: Var, k: usize) -> Var {
        let xv = self.value(x);
        assert!(k > 0 && xv.rows.is_multiple_of(k), "group_max: rows % k");
        let (n, c) = (xv.rows / k, xv.cols);
        let mut y = Mat::zeros(n, c);
        let mut arg = vec![0u32; n * c];
        for i in 0..n {
            let yr = &mut y.data[i * c..(i + 1) * c];
            let ar = &mut arg[i * c..(i + 1) * c];
            yr.copy_from_slice(xv.row(i * k));
            ar.fill((i * k) as u32);
            for j in 1..k {
                let row = xv.row(i * k + j);
                for ch in 0..c {
                    if row[ch] > yr[ch] {
                        yr[ch] = row[ch];
                        ar[ch] = (i * k + j) as u32;
                    }
                }
            }
        }
        let ng = self.ng(x);
        self.push(y, Op::GroupMax { x, arg }, ng)
    }

    /// Sum over consecutive groups of `k` rows, optionally weighted per row by the constant
    /// `w` (length `n·k`): `y[i] = Σ_j w[i·k+j] · x[i·k+j]`.
    pub fn group_sum(&mut self, x: Var, k: usize, w: Option<Vec<f32>>) -> Var {
        let xv = self.value(x);
        assert!(k > 0 && xv.rows.is_multiple_of(k), "group_sum: rows % k");
        if let Some(w) = &w {
            assert_eq!(w.len(), xv.rows, "group_sum: weights");
        }
        let (n, c) = (xv.rows / k, xv.cols);
        let mut y = Mat::zeros(n, c);
        for i in 0..n {
            for j in 0..k {
                let r = i * k + j;
                let wr = w.as_ref().map_or(1.0, |w| w[r]);
                if wr == 0.0 {
                    continue;
                }
                let row = xv.row(r);
                for (a, b) in y.data[i * c..(i + 1) * c].iter_mut().zip(row) {
                    *a += wr * b;
                }
            }
        }
        let ng = self.ng(x);
        self.push(y, Op::GroupSum { x, k, w }, ng)
    }

    /// BatchNorm over the rows per column: `y = γ·(x − μ)/√(σ² + ε) + β` with batch
    /// statistics ([`BnMode::Train`]) or running ones ([`BnMode::Eval`]).
    pub fn batch_norm(&mut self, x: Var, gamma: Var, beta: Var, mode: BnMode<'_>) -> Var {
        let xv = self.value(x);
        let (n, c) = (xv.rows, xv.cols);
        let (mean, var, train) = match mode {
            BnMode::Train => {
                let mut mean = vec![0f64; c];
                for r in 0..n {
                    for (m, v) in mean.iter_mut().zip(xv.row(r)) {
                        *m += *v as f64;
                    }
                }
                for m in &mut mean {
                    *m /= n.max(1) as f64;
                }
                let mut var = vec![0f64; c];
                for r in 0..n {
                    for ((s, v), m) in var.iter_mut().zip(xv.row(r)).zip(&mean) {
                        let d = *v as f64 - m;
                        *s += d * d;
                    }
                }
                for s in &mut var {
                    *s /= n.max(1) as f64;
                }
                (
                    mean.into_iter().map(|m| m as f32).collect::<Vec<_>>(),
                    var.into_iter().map(|v| v as f32).collect::<Vec<_>>(),
                    true,
                )
            }
            BnMode::Eval { mean, var } => (mean.to_vec(), var.to_vec(), false),
        };
        assert_eq!(mean.len(), c, "batch_norm: statistics length");
        let inv_std: Vec<f32> = var.iter().map(|v| 1.0 / (v + BN_EPS).sqrt()).collect();
        let g = &self.value(gamma).data;
        let b = &self.value(beta).data;
        assert_eq!(g.len(), c, "batch_norm: gamma length");
        let mut xhat = Mat::zeros(n, c);
        let mut y = Mat::zeros(n, c);
        for r in 0..n {
            let xr = xv.row(r);
            for ch in 0..c {
                let h = (xr[ch] - mean[ch]) * inv_std[ch];
                xhat.data[r * c + ch] = h;
                y.data[r * c + ch] = g[ch] * h + b[ch];
            }
        }
        let ng = self.ng(x) || self.ng(gamma) || self.ng(beta);
        self.push(
            y,
            Op::BatchNorm {
                x,
                gamma,
                beta,
                xhat,
                inv_std,
                train,
                mean,
                var,
            },
            ng,
        )
    }

    /// The batch mean and biased variance a training-mode BatchNorm node used.
    pub fn batch_stats(&self, v: Var) -> Option<(&[f32], &[f32])> {
        match &self.nodes[v.0].op {
            Op::BatchNorm {
                train: true,
                mean,
                var,
                ..
            } => Some((mean, var)),
            _ => None,
        }
    }

    /// Reverse pass from `out` seeded with `seed = ∂loss/∂out` (same shape as `out`).
    pub fn backward(&self, out: Var, seed: Mat) -> Gradients {
        let n_nodes = self.nodes.len();
        let mut grads: Vec<Option<Mat>> = (0..n_nodes).map(|_| None).collect();
        let ov = self.value(out);
        assert_eq!(
            (seed.rows, seed.cols),
            (ov.rows, ov.cols),
            "backward: seed shape"
        );
        grads[out.0] = Some(seed);
        let mut params = Vec::new();
        for i in (0..=out.0).rev() {
            let node = &self.nodes[i];
            if let Op::Param(pid) = node.op {
                if pid != usize::MAX {
                    params.push((pid, i));
                }
                continue;
            }
            if !node.needs_grad {
                continue;
            }
            let Some(dy) = grads[i].take() else {
                continue;
            };
            self.backward_node(node, &dy, &mut grads);
            grads[i] = Some(dy);
        }
        params.reverse();
        Gradients { grads, params }
    }

    fn acc<'g>(&self, grads: &'g mut [Option<Mat>], v: Var) -> Option<&'g mut Mat> {
        if !self.ng(v) {
            return None;
        }
        let val = self.value(v);
        Some(grads[v.0].get_or_insert_with(|| Mat::zeros(val.rows, val.cols)))
    }

    fn backward_node(&self, node: &Node, dy: &Mat, grads: &mut [Option<Mat>]) {
        match &node.op {
            Op::Constant | Op::Param(_) => {}
            Op::Linear { parts, w, b } => {
                let wv = self.value(*w);
                let (cout, win) = (wv.rows, wv.cols);
                let n = dy.rows;
                let dyv = View::dense(&dy.data, n, cout, false);
                for &(x, off) in parts {
                    let xv = self.value(x);
                    let c = xv.cols;
                    if let Some(dx) = self.acc(grads, x) {
                        // dx (n × c) += dy (n × out) · W[:, off..off+c] (out × c)
                        let wb = View {
                            data: &wv.data,
                            offset: off,
                            rs: win,
                            cs: 1,
                        };
                        matmul_view(&mut dx.data, 0, c, dyv, wb, n, cout, c, true);
                    }
                    if let Some(dw) = self.acc(grads, *w) {
                        // dW[:, off..off+c] (out × c) += dyᵀ (out × n) · x (n × c)
                        let dyt = View::dense(&dy.data, cout, n, true);
                        let xa = View::dense(&xv.data, n, c, false);
                        matmul_view(&mut dw.data, off, win, dyt, xa, cout, n, c, true);
                    }
                }
                if let Some(b) = b
                    && let Some(db) = self.acc(grads, *b)
                {
                    for r in dy.data.chunks(cout) {
                        for (a, c) in db.data.iter_mut().zip(r) {
                            *a += c;
                        }
                    }
                }
            }
            Op::Columns { x, from } => {
                if let Some(dx) = self.acc(grads, *x) {
                    let w = dy.cols;
                    for r in 0..dy.rows {
                        for (d, g) in dx.row_mut(r)[*from..*from + w].iter_mut().zip(dy.row(r)) {
                            *d += g;
                        }
                    }
                }
            }
            Op::Relu(x) => {
                let y = &node.val;
                if let Some(dx) = self.acc(grads, *x) {
                    for ((d, g), yv) in dx.data.iter_mut().zip(&dy.data).zip(&y.data) {
                        if *yv > 0.0 {
                            *d += g;
                        }
                    }
                }
            }
            Op::Add(a, b) | Op::Sub(a, b) => {
                let sign = if matches!(node.op, Op::Sub(..)) {
                    -1.0
                } else {
                    1.0
                };
                if let Some(da) = self.acc(grads, *a) {
                    da.add_assign(dy);
                }
                if let Some(db) = self.acc(grads, *b) {
                    for (d, g) in db.data.iter_mut().zip(&dy.data) {
                        *d += sign * g;
                    }
                }
            }
            Op::Scale(x, c) => {
                if let Some(dx) = self.acc(grads, *x) {
                    for (d, g) in dx.data.iter_mut().zip(&dy.data) {
                        *d += c * g;
                    }
                }
            }
            Op::Concat(parts) => {
                let cols = dy.cols;
                let mut off = 0;
                for &p in parts {
                    let pc = self.value(p).cols;
                    if let Some(dp) = self.acc(grads, p) {
                        for r in 0..dy.rows {
                            for (d, g) in dp.data[r * pc..(r + 1) * pc]
                                .iter_mut()
                                .zip(&dy.data[r * cols + off..r * cols + off + pc])
                            {
                                *d += g;
                            }
                        }
                    }
                    off += pc;
                }
            }
            Op::ConcatRows(parts) => {
                let mut off = 0;
                for &p in parts {
                    let len = self.value(p).data.len();
                    if let Some(dp) = self.acc(grads, p) {
                        for (d, g) in dp.data.iter_mut().zip(&dy.data[off..off + len]) {
                            *d += g;
                        }
                    }
                    off += len;
                }
            }
            Op::Gather { x, idx } => {
                if let Some(dx) = self.acc(grads, *x) {
                    let c = dx.cols;
                    for (r, &i) in idx.iter().enumerate() {
                        let i = i as usize;
                        for (d, g) in dx.data[i * c..(i + 1) * c]
                            .iter_mut()
                            .zip(&dy.data[r * c..(r + 1) * c])
                        {
                            *d += g;
                        }
                    }
                }
            }
            Op::GroupMax { x, arg, .. } => {
                if let Some(dx) = self.acc(grads, *x) {
                    let c = dx.cols;
                    for (o, &a) in arg.iter().enumerate() {
                        dx.data[a as usize * c + o % c] += dy.data[o];
                    }
                }
            }
            Op::GroupSum { x, k, w } => {
                if let Some(dx) = self.acc(grads, *x) {
                    let c = dx.cols;
                    for r in 0..dx.rows {
                        let wr = w.as_ref().map_or(1.0, |w| w[r]);
                        let i = r / k;
                        for (d, g) in dx.data[r * c..(r + 1) * c]
                            .iter_mut()
                            .zip(&dy.data[i * c..(i + 1) * c])
                        {
                            *d += wr * g;
                        }
                    }
                }
            }
            Op::BatchNorm {
                x,
                gamma,
                beta,
                xhat,
                inv_std,
                train,
                ..
            } => {
                let (n, c) = (dy.rows, dy.cols);
                let g = &self.value(*gamma).data;
                let mut sum_dy = vec![0f64; c];
                let mut sum_dy_xhat = vec![0f64; c];
                for r in 0..n {
                    for ch in 0..c {
                        let d = dy.data[r * c + ch] as f64;
                        sum_dy[ch] += d;
                        sum_dy_xhat[ch] += d * xhat.data[r * c + ch] as f64;
                    }
                }
                if let Some(dg) = self.acc(grads, *gamma) {
                    for ch in 0..c {
                        dg.data[ch] += sum_dy_xhat[ch] as f32;
                    }
                }
                if let Some(db) = self.acc(grads, *beta) {
                    for ch in 0..c {
                        db.data[ch] += sum_dy[ch] as f32;
                    }
                }
                if let Some(dx) = self.acc(grads, *x) {
                    let nf = n as f64;
                    for r in 0..n {
                        for ch in 0..c {
                            let gi = (g[ch] * inv_std[ch]) as f64;
                            let d = dy.data[r * c + ch] as f64;
                            let v = if *train {
                                gi * (d
                                    - sum_dy[ch] / nf
                                    - xhat.data[r * c + ch] as f64 * sum_dy_xhat[ch] / nf)
                            } else {
                                gi * d
                            };
                            dx.data[r * c + ch] += v as f32;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn rand_mat(rows: usize, cols: usize, r: &mut Rng) -> Mat {
        Mat {
            rows,
            cols,
            data: (0..rows * cols).map(|_| r.normal() as f32).collect(),
        }
    }

    /// Checks d(Σ out ⊙ probe)/d(leaf) from the tape against central differences.
    /// `build` gets the graph and the leaves and returns the output.
    fn grad_check(leaves: Vec<Mat>, build: &dyn Fn(&mut Graph, &[Var]) -> Var, eps: f32, tol: f64) {
        let mut r = Rng::new(99);
        let mut g = Graph::new();
        let vars: Vec<Var> = leaves.iter().map(|m| g.leaf(m.clone())).collect();
        let out = build(&mut g, &vars);
        let ov = g.value(out).clone();
        let probe = rand_mat(ov.rows, ov.cols, &mut r);
        let grads = g.backward(out, probe.clone());
        let objective = |ls: &[Mat]| -> f64 {
            let mut g = Graph::new();
            let vars: Vec<Var> = ls.iter().map(|m| g.leaf(m.clone())).collect();
            let out = build(&mut g, &vars);
            g.value(out)
                .data
                .iter()
                .zip(&probe.data)
                .map(|(a, b)| *a as f64 * *b as f64)
                .sum()
        };
        for (li, leaf) in leaves.iter().enumerate() {
            let analytic = grads
                .get(vars[li])
                .cloned()
                .unwrap_or(Mat::zeros(leaf.rows, leaf.cols));
            for e in 0..leaf.data.len() {
                let mut plus = leaves.clone();
                plus[li].data[e] += eps;
                let mut minus = leaves.clone();
                minus[li].data[e] -= eps;
                let fd = (objective(&plus) - objective(&minus)) / (2.0 * eps as f64);
                let an = analytic.data[e] as f64;
                let scale = 1.0f64.max(fd.abs()).max(an.abs());
                assert!(
                    (fd - an).abs() / scale < tol,
                    "leaf {li} entry {e}: finite difference {fd} vs tape {an}"
                );
            }
        }
    }

    #[test]
    fn linear_relu_gradients() {
        let mut r = Rng::new(1);
        let x = rand_mat(6, 4, &mut r);
        let w = rand_mat(5, 4, &mut r);
        let b = rand_mat(1, 5, &mut r);
        grad_check(
            vec![x, w, b],
            &|g, v| {
                let y = g.linear(v[0], v[1], Some(v[2]));
                g.relu(y)
            },
            1e-3,
            2e-3,
        );
    }

    #[test]
    fn linear_parts_and_columns_gradients() {
        let mut r = Rng::new(7);
        let x1 = rand_mat(5, 2, &mut r);
        let x2 = rand_mat(5, 3, &mut r);
        let w = rand_mat(4, 7, &mut r);
        let b = rand_mat(1, 4, &mut r);
        grad_check(
            vec![x1, x2, w, b],
            &|g, v| {
                // Parts at column offsets 0 and 4 of a 7-wide weight (block 2..4 unused),
                // plus a difference of two column blocks used as a second weight.
                let y = g.linear_parts(&[(v[0], 0), (v[1], 4)], v[2], Some(v[3]));
                let wa = g.columns(v[2], 0, 3);
                let wb = g.columns(v[2], 4, 7);
                let wab = g.sub(wa, wb);
                let z = g.linear(v[1], wab, None);
                g.add(y, z)
            },
            1e-2,
            1e-3,
        );
        // linear_parts equals linear on the concatenation.
        let mut g = Graph::new();
        let a = g.constant(rand_mat(3, 2, &mut r));
        let c = g.constant(rand_mat(3, 5, &mut r));
        let w = g.constant(rand_mat(4, 7, &mut r));
        let y1 = g.linear_parts(&[(a, 0), (c, 2)], w, None);
        let cat = g.concat(&[a, c]);
        let y2 = g.linear(cat, w, None);
        for (p, q) in g.value(y1).data.iter().zip(&g.value(y2).data) {
            assert!((p - q).abs() < 1e-5);
        }
    }

    #[test]
    fn add_sub_scale_concat_gradients() {
        let mut r = Rng::new(2);
        let a = rand_mat(4, 3, &mut r);
        let b = rand_mat(4, 3, &mut r);
        let c = rand_mat(4, 2, &mut r);
        grad_check(
            vec![a, b, c],
            &|g, v| {
                let s = g.sub(v[0], v[1]);
                let t = g.add(s, v[0]);
                let u = g.scale(t, -1.5);
                let c = g.concat(&[v[2], u, v[1]]);
                let r = g.concat_rows(&[v[0], v[1]]);
                let r = g.concat(&[r, r]);
                let r = g.columns(r, 1, 5);
                let c2 = g.concat_rows(&[c, c]);
                let c2 = g.columns(c2, 2, 6);
                g.add(r, c2)
            },
            1e-2,
            1e-3,
        );
    }

    #[test]
    fn gather_and_group_max_route_gradients_like_finite_differences() {
        let mut r = Rng::new(3);
        // Distinct values so the argmax is stable under the ±eps perturbation.
        let x = rand_mat(5, 3, &mut r);
        let idx = vec![0, 2, 4, 1, 1, 3, 2, 0, 4, 4, 3, 0];
        grad_check(
            vec![x],
            &move |g, v| {
                let e = g.gather(v[0], idx.clone());
                g.group_max(e, 3)
            },
            1e-3,
            2e-3,
        );
    }

    #[test]
    fn group_sum_weighted_gradients() {
        let mut r = Rng::new(4);
        let x = rand_mat(8, 3, &mut r);
        let w: Vec<f32> = (0..8).map(|i| 0.1 * i as f32 - 0.3).collect();
        grad_check(
            vec![x],
            &move |g, v| g.group_sum(v[0], 4, Some(w.clone())),
            1e-2,
            1e-3,
        );
    }

    #[test]
    fn batch_norm_train_and_eval_gradients() {
        let mut r = Rng::new(5);
        let x = rand_mat(10, 3, &mut r);
        let gamma = rand_mat(1, 3, &mut r);
        let beta = rand_mat(1, 3, &mut r);
        grad_check(
            vec![x.clone(), gamma.clone(), beta.clone()],
            &|g, v| {
                let y = g.batch_norm(v[0], v[1], v[2], BnMode::Train);
                // A nonlinearity after BN so the batch coupling matters.
                let z = g.linear(y, v[1], None);
                g.relu(z)
            },
            1e-2,
            5e-3,
        );
        let mean = [0.1f32, -0.2, 0.3];
        let var = [0.5f32, 1.5, 2.0];
        grad_check(
            vec![x, gamma, beta],
            &move |g, v| {
                g.batch_norm(
                    v[0],
                    v[1],
                    v[2],
                    BnMode::Eval {
                        mean: &mean,
                        var: &var,
                    },
                )
            },
            1e-2,
            1e-3,
        );
    }

    #[test]
    fn batch_norm_train_normalises_and_reports_stats() {
        let mut r = Rng::new(6);
        let mut x = rand_mat(200, 2, &mut r);
        for v in x.data.iter_mut().skip(1).step_by(2) {
            *v = 3.0 + 2.0 * *v;
        }
        let mut g = Graph::new();
        let xv = g.constant(x);
        let one = g.constant(Mat::from_vec(1, 2, vec![1.0, 1.0]).unwrap());
        let zero = g.constant(Mat::zeros(1, 2));
        let y = g.batch_norm(xv, one, zero, BnMode::Train);
        let yv = g.value(y);
        for ch in 0..2 {
            let m: f32 = (0..200).map(|i| yv.at(i, ch)).sum::<f32>() / 200.0;
            let v: f32 = (0..200).map(|i| yv.at(i, ch).powi(2)).sum::<f32>() / 200.0;
            assert!(m.abs() < 1e-4 && (v - 1.0).abs() < 1e-3, "{m} {v}");
        }
        let (mean, var) = g.batch_stats(y).unwrap();
        assert!((mean[1] - 3.0).abs() < 0.4 && (var[1] - 4.0).abs() < 1.0);
    }

    #[test]
    fn parameter_gradients_are_reported_by_id_and_constants_get_none() {
        let mut g = Graph::new();
        let x = g.constant(Mat::from_vec(2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap());
        let w = g.param(7, &Mat::from_vec(1, 2, vec![0.5, -1.0]).unwrap());
        let y = g.linear(x, w, None);
        let grads = g.backward(y, Mat::from_vec(2, 1, vec![1.0, 1.0]).unwrap());
        let p: Vec<_> = grads.params().collect();
        assert_eq!(p.len(), 1);
        assert_eq!(p[0].0, 7);
        assert_eq!(p[0].1.data, vec![4.0, 6.0]);
        assert!(grads.get(x).is_none());
    }
}
