//! Layers shared by both backbones: linear/1×1-conv loading, BatchNorm folding, and the
//! densely connected EdgeConv encoder (dynamic feature-space graph for Score, static xyz
//! graph for PSR).
//!
//! ## Algebraic shortcuts in the encoder (all exact in real arithmetic)
//! - **Factorised first edge layer.** The first FC of a unit sees `e_ij = [f_i, f_j, f_j − f_i]`
//!   (or `f_j − f_i` in unit 0). With `W = [Wa | Wb | Wc]`,
//!   `W e_ij = (Wa − Wc) f_i + (Wb + Wc) f_j`, so two per-point products `P = f (Wb+Wc)ᵀ` and
//!   `Q = f (Wa−Wc)ᵀ + b` replace the per-edge product: `a_ij = relu(P_j + Q_i)`.
//! - **Split dense layers.** Layer `l ≥ 1` sees `[out_{l−1}, …, out_0, f_i]`; the `f_i` columns
//!   give a per-point term `S_i = W_f f_i + b` computed once per point, and only the
//!   `l·growth` edge columns are multiplied per edge.
//! - **Max over neighbours** of `[c, b, a, …, f_i]` keeps `f_i` as is (it is constant across
//!   the neighbours of `i`).

use crate::dense_knn::knn_brute;
use crate::kernels::{Dense, Epilogue, Precision};
use crate::weights::WeightFile;
use gpcd_core::error::Result;
use gpcd_core::geometry::Neighbours;
use rayon::prelude::*;

/// BatchNorm eps (PyTorch default, used by both published models).
pub const BN_EPS: f64 = 1e-5;

/// A BatchNorm layer in eval mode as the affine map `y = scale ⊙ x + shift`.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchNorm {
    /// γ / √(running_var + eps).
    pub scale: Vec<f32>,
    /// β − running_mean · scale.
    pub shift: Vec<f32>,
}

impl BatchNorm {
    /// Loads `{prefix}.weight/.bias/.running_mean/.running_var` (`n` channels each).
    pub fn load(w: &mut WeightFile, prefix: &str, n: usize) -> Result<BatchNorm> {
        let g = w.take(&format!("{prefix}.weight"), &[n])?;
        let b = w.take(&format!("{prefix}.bias"), &[n])?;
        let m = w.take(&format!("{prefix}.running_mean"), &[n])?;
        let v = w.take(&format!("{prefix}.running_var"), &[n])?;
        let mut scale = vec![0f32; n];
        let mut shift = vec![0f32; n];
        for c in 0..n {
            let s = g[c] as f64 / (v[c] as f64 + BN_EPS).sqrt();
            scale[c] = s as f32;
            shift[c] = (b[c] as f64 - m[c] as f64 * s) as f32;
        }
        Ok(BatchNorm { scale, shift })
    }
}

/// Weight (`(out, in)` row-major) and bias of a linear or 1×1 conv layer, as loaded.
#[derive(Clone, Debug, PartialEq)]
pub struct Affine {
    pub n_in: usize,
    pub n_out: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Affine {
    /// Loads `{prefix}.weight` of shape `(out, in, 1, …)` (`trailing` ones appended: 0 for
    /// Linear, 1 for Conv1d, 2 for Conv2d) and `{prefix}.bias`.
    pub fn load(
        w: &mut WeightFile,
        prefix: &str,
        n_in: usize,
        n_out: usize,
        trailing: usize,
    ) -> Result<Affine> {
        let mut shape = vec![n_out, n_in];
        shape.extend(std::iter::repeat_n(1, trailing));
        let weight = w.take(&format!("{prefix}.weight"), &shape)?;
        let bias = w.take(&format!("{prefix}.bias"), &[n_out])?;
        Ok(Affine {
            n_in,
            n_out,
            weight,
            bias,
        })
    }

    /// `BN(W x + b)` as one affine map (exact fold: `diag(s) W`, `s ⊙ b + t`), in f64.
    pub fn then_bn(&self, bn: &BatchNorm) -> Affine {
        let mut weight = self.weight.clone();
        let mut bias = self.bias.clone();
        for o in 0..self.n_out {
            let s = bn.scale[o] as f64;
            for i in 0..self.n_in {
                weight[o * self.n_in + i] = (self.weight[o * self.n_in + i] as f64 * s) as f32;
            }
            bias[o] = (self.bias[o] as f64 * s + bn.shift[o] as f64) as f32;
        }
        Affine {
            n_in: self.n_in,
            n_out: self.n_out,
            weight,
            bias,
        }
    }

    /// Input columns `[from, to)` as their own weight matrix `(out, to − from)`.
    pub fn columns(&self, from: usize, to: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.n_out * (to - from));
        for o in 0..self.n_out {
            out.extend_from_slice(&self.weight[o * self.n_in + from..o * self.n_in + to]);
        }
        out
    }

    /// As a kernel layer.
    pub fn dense(&self) -> Dense {
        Dense::new(
            self.n_in,
            self.n_out,
            self.weight.clone(),
            Some(self.bias.clone()),
        )
    }
}

/// Hyper-parameters of a densely connected EdgeConv encoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EdgeConvConfig {
    /// Input channels of unit 0 (3 = xyz).
    pub in_channels: usize,
    /// Edge convolution units.
    pub units: usize,
    /// Channels after each unit's transform.
    pub channels: usize,
    /// FC layers per unit (first, middles, last).
    pub layers: usize,
    /// Channels each FC layer adds.
    pub growth: usize,
    /// Neighbours per point (self excluded).
    pub k: usize,
    /// Graph in each unit's feature space (Score) instead of xyz (PSR).
    pub dynamic: bool,
}

impl EdgeConvConfig {
    /// The Score-based feature extractor: 4 units, 24 channels, 3 layers of growth 12, k = 16.
    pub const SCORE: EdgeConvConfig = EdgeConvConfig {
        in_channels: 3,
        units: 4,
        channels: 24,
        layers: 3,
        growth: 12,
        k: 16,
        dynamic: true,
    };
    /// The PSR encoder: 7 units, 48 channels, 5 layers of growth 24, k = 30, static graph.
    pub const PSR: EdgeConvConfig = EdgeConvConfig {
        in_channels: 3,
        units: 7,
        channels: 48,
        layers: 5,
        growth: 24,
        k: 30,
        dynamic: false,
    };

    /// Channels of each unit's output (`channels + layers · growth`).
    pub fn out_channels(&self) -> usize {
        self.channels + self.layers * self.growth
    }
}

/// One dense EdgeConv unit, stored factorised (see the module docs).
#[derive(Clone, Debug)]
struct Unit {
    transform: Dense,
    transform_relu: bool,
    /// `f → P` (per-point neighbour term of the first layer), no bias.
    first_p: Dense,
    /// `f → Q` (per-point centre term of the first layer) with the layer's bias.
    first_q: Dense,
    /// Layers 1..L: (edge part over `l·growth` columns, no bias; point part over `f` with bias).
    rest: Vec<(Dense, Dense)>,
}

/// A densely connected EdgeConv encoder (per-point features from xyz).
#[derive(Clone, Debug)]
pub struct EdgeConvNet {
    /// Its shape.
    pub cfg: EdgeConvConfig,
    units: Vec<Unit>,
    prec: Precision,
}

impl EdgeConvNet {
    /// Loads `{prefix}.transforms.{u}.linear` and `{prefix}.convs.{u}.layer_first/layers.{l}/
    /// layer_last.linear` for every unit.
    pub fn load(
        w: &mut WeightFile,
        prefix: &str,
        cfg: EdgeConvConfig,
        prec: Precision,
    ) -> Result<EdgeConvNet> {
        let (c, g, nl) = (cfg.channels, cfg.growth, cfg.layers);
        let mut units = Vec::with_capacity(cfg.units);
        let mut c_in = cfg.in_channels;
        for u in 0..cfg.units {
            let t = Affine::load(w, &format!("{prefix}.transforms.{u}.linear"), c_in, c, 0)?;
            let conv = format!("{prefix}.convs.{u}");
            let rel_only = u == 0;
            let first_in = if rel_only { c } else { 3 * c };
            let first = Affine::load(w, &format!("{conv}.layer_first.linear"), first_in, g, 0)?;
            let (wp, wq) = if rel_only {
                // W (f_j − f_i) = W f_j − W f_i.
                let wq = first.weight.iter().map(|v| -v).collect::<Vec<_>>();
                (first.weight.clone(), wq)
            } else {
                // [Wa | Wb | Wc] · [f_i, f_j, f_j − f_i] = (Wa − Wc) f_i + (Wb + Wc) f_j.
                let wa = first.columns(0, c);
                let wb = first.columns(c, 2 * c);
                let wc = first.columns(2 * c, 3 * c);
                let wp = wb
                    .iter()
                    .zip(&wc)
                    .map(|(b, c)| (*b as f64 + *c as f64) as f32)
                    .collect();
                let wq = wa
                    .iter()
                    .zip(&wc)
                    .map(|(a, c)| (*a as f64 - *c as f64) as f32)
                    .collect();
                (wp, wq)
            };
            let first_p = Dense::new(c, g, wp, None);
            let first_q = Dense::new(c, g, wq, Some(first.bias.clone()));
            let mut rest = Vec::with_capacity(nl - 1);
            for l in 1..nl {
                let name = if l == nl - 1 {
                    format!("{conv}.layer_last.linear")
                } else {
                    format!("{conv}.layers.{}.linear", l - 1)
                };
                let a = Affine::load(w, &name, c + l * g, g, 0)?;
                // Inputs [out_{l−1}, …, out_0, f_i]: the first l·g columns are per edge.
                let edge = Dense::new(l * g, g, a.columns(0, l * g), None);
                let point = Dense::new(c, g, a.columns(l * g, l * g + c), Some(a.bias.clone()));
                rest.push((edge, point));
            }
            units.push(Unit {
                transform: t.dense(),
                transform_relu: u > 0,
                first_p,
                first_q,
                rest,
            });
            c_in = cfg.out_channels();
        }
        Ok(EdgeConvNet { cfg, units, prec })
    }

    /// Per-point features (`n × out_channels`, row-major) of `points` (`n` xyz in the model
    /// frame). `graph` supplies the static xyz neighbours (k per point, self excluded) for a
    /// static encoder; it is ignored (and may be `None`) for a dynamic one.
    pub fn forward(&self, points: &[[f32; 3]], graph: Option<&Neighbours>) -> Vec<f32> {
        let _s =
            tracing::debug_span!("edgeconv", n = points.len(), units = self.cfg.units).entered();
        let n = points.len();
        let cfg = self.cfg;
        let (c, g, nl, k) = (cfg.channels, cfg.growth, cfg.layers, cfg.k);
        let out_c = cfg.out_channels();
        let lg = nl * g;
        let mut x: Vec<f32> = points.iter().flat_map(|p| p.iter().copied()).collect();
        let mut c_in = cfg.in_channels;
        let static_nb: Option<Vec<u32>> = if cfg.dynamic {
            None
        } else {
            Some(match graph {
                Some(nb) if nb.k == k && nb.rows() == n => nb.idx.clone(),
                _ => gpcd_core::geometry::knn::knn_self(points, k, false).idx,
            })
        };
        for unit in &self.units {
            let mut f = vec![0f32; n * c];
            let epi = if unit.transform_relu {
                Epilogue::RELU
            } else {
                Epilogue::LINEAR
            };
            par_rows(&x, c_in, &mut f, c, |xs, rows, ys| {
                unit.transform
                    .forward_prec(self.prec, xs, c_in, rows, ys, c, epi)
            });
            let nb_dyn;
            let nb: &[u32] = match &static_nb {
                Some(v) => v,
                None => {
                    nb_dyn = knn_brute(&f, &f, c, k, true);
                    &nb_dyn
                }
            };
            let mut p = vec![0f32; n * g];
            let mut q = vec![0f32; n * g];
            par_rows(&f, c, &mut p, g, |xs, rows, ys| {
                unit.first_p
                    .forward_prec(self.prec, xs, c, rows, ys, g, Epilogue::default())
            });
            par_rows(&f, c, &mut q, g, |xs, rows, ys| {
                unit.first_q
                    .forward_prec(self.prec, xs, c, rows, ys, g, Epilogue::LINEAR)
            });
            let mut s: Vec<Vec<f32>> = Vec::with_capacity(nl - 1);
            for (_, point) in &unit.rest {
                let mut si = vec![0f32; n * g];
                par_rows(&f, c, &mut si, g, |xs, rows, ys| {
                    point.forward_prec(self.prec, xs, c, rows, ys, g, Epilogue::LINEAR)
                });
                s.push(si);
            }
            let mut out = vec![0f32; n * out_c];
            const PTS: usize = 32;
            out.par_chunks_mut(PTS * out_c)
                .enumerate()
                .for_each(|(ci, orows)| {
                    let i0 = ci * PTS;
                    let np = orows.len() / out_c;
                    let rows = np * k;
                    let mut y = vec![0f32; rows * lg];
                    // Layer 0: a_ij = relu(P_j + Q_i), stored in the last g columns.
                    for ii in 0..np {
                        let i = i0 + ii;
                        for m in 0..k {
                            let j = nb[i * k + m] as usize;
                            let dst = &mut y[(ii * k + m) * lg + (nl - 1) * g..][..g];
                            for t in 0..g {
                                dst[t] = (p[j * g + t] + q[i * g + t]).max(0.0);
                            }
                        }
                    }
                    for (l, (edge, _)) in unit.rest.iter().enumerate() {
                        let l = l + 1;
                        let last = l == nl - 1;
                        let dst_col = (nl - 1 - l) * g;
                        for ii in 0..np {
                            let si = &s[l - 1][(i0 + ii) * g..][..g];
                            for m in 0..k {
                                y[(ii * k + m) * lg + dst_col..][..g].copy_from_slice(si);
                            }
                        }
                        let epi = Epilogue {
                            bias: false,
                            accumulate: true,
                            relu: !last,
                        };
                        // Reads columns [(nl−l)·g, nl·g), writes [dst_col, dst_col + g).
                        edge.forward_columns(
                            self.prec,
                            &mut y,
                            lg,
                            rows,
                            dst_col + g,
                            dst_col,
                            epi,
                        );
                    }
                    // Max over neighbours; the centre's own feature goes last.
                    for ii in 0..np {
                        let orow = &mut orows[ii * out_c..(ii + 1) * out_c];
                        orow[..lg].copy_from_slice(&y[ii * k * lg..ii * k * lg + lg]);
                        for m in 1..k {
                            let yr = &y[(ii * k + m) * lg..][..lg];
                            for t in 0..lg {
                                orow[t] = orow[t].max(yr[t]);
                            }
                        }
                        orow[lg..].copy_from_slice(&f[(i0 + ii) * c..(i0 + ii + 1) * c]);
                    }
                });
            x = out;
            c_in = out_c;
        }
        x
    }
}

/// Applies `op(x_rows, rows, y_rows)` over row chunks in parallel (`x` has `dx` columns,
/// `y` has `dy`).
pub(crate) fn par_rows<F>(x: &[f32], dx: usize, y: &mut [f32], dy: usize, op: F)
where
    F: Fn(&[f32], usize, &mut [f32]) + Sync + Send,
{
    const ROWS: usize = 256;
    y.par_chunks_mut(ROWS * dy)
        .enumerate()
        .for_each(|(ci, ys)| {
            let rows = ys.len() / dy;
            let xs = &x[ci * ROWS * dx..(ci * ROWS + rows) * dx];
            op(xs, rows, ys);
        });
}
