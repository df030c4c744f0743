//! UniNet: GPCD++'s small graph network that moves points so they spread uniformly
//! (shared/spec/gpcdpp.md), applied after each backbone step from the activation step on:
//! `X(t+1) = X'(t) + s_t · UniNet(X'(t))`.
//!
//! Structure (paper): a shared per-point MLP, **L = 2** densely connected EdgeConv layers on
//! the **Euclidean K = 8** nearest-neighbour graph of the input points, channel-wise max-pool
//! over neighbours, a shared per-point output MLP. Widths (ours, 21,251 parameters, within
//! the paper's ≈19–20 K budget range 15–25 K):
//!
//! - `mlp_in`: 3 → 32, ReLU, on the point's offset from its neighbours' centroid;
//! - `edge.l` (l = 0, 1) on per-point features `F` (c channels): edge feature
//!   `e_ij = [F_i, F_j − F_i, (p_j − p_i)/h]` (2c + 3), three dense FC layers of growth 16
//!   (`a = ReLU(FC(e))`, `b = ReLU(FC([a, e]))`, `c = FC([b, a, e])`, newest first), output
//!   `[max_j [c, b, a], F_i]` (48 + c): 32 → 80 → 128 channels;
//! - `mlp_out`: 128 → 64 (ReLU) → 3; the last layer starts at zero so an untrained UniNet is
//!   the identity (`X(t+1) = X'(t)`).
//!
//! **Scale-free frame (ours).** All geometric inputs are divided by `h`, the patch's mean
//! distance to its K nearest neighbours, and the output is multiplied by `h`; so UniNet is
//! equivariant to uniform scaling and translation and works unchanged at 10K or 50K points,
//! on 1K training patches or on the engine's tiles. `h` and the kNN graph are functions of
//! the (detached) input and carry no gradient.
//!
//! Weights: safetensors, names as listed by [`UniNetConfig::tensor_shapes`]; the trainer
//! writes them (`gpcd train uninet`) and [`UniNet::load`] reads them. The training forward
//! (`gpcd::train::nets::uninet_forward` on the reverse-mode tape) and the inference forward
//! here (factorised EdgeConv, no per-edge matmul for the `F_i`/`F_j` parts) are tied by a
//! parity test.

use crate::params::ParamSet;
use crate::tensor::{Mat, matmul};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::knn_self;
use gpcd_core::util::Rng;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// UniNet's hyper-parameters (the defaults are the shipped architecture).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UniNetConfig {
    /// Neighbours per point in the Euclidean kNN graph (self excluded). Paper: 8.
    pub k: usize,
    /// Width of the input MLP.
    pub in_width: usize,
    /// Growth per dense FC layer inside an EdgeConv.
    pub growth: usize,
    /// Dense FC layers per EdgeConv.
    pub dense_layers: usize,
    /// EdgeConv layers. Paper: 2.
    pub edge_layers: usize,
    /// Hidden width of the output MLP.
    pub out_hidden: usize,
}

impl Default for UniNetConfig {
    fn default() -> Self {
        UniNetConfig {
            k: 8,
            in_width: 32,
            growth: 16,
            dense_layers: 3,
            edge_layers: 2,
            out_hidden: 64,
        }
    }
}

impl UniNetConfig {
    /// Channels of the per-point features entering EdgeConv `l` (and, for
    /// `l = edge_layers`, entering the output MLP).
    pub fn feature_width(&self, l: usize) -> usize {
        self.in_width + l * self.growth * self.dense_layers
    }

    /// Input channels of dense layer `d` of EdgeConv `l`.
    pub fn dense_in(&self, l: usize, d: usize) -> usize {
        2 * self.feature_width(l) + 3 + d * self.growth
    }

    /// Every tensor name with its shape, in file order.
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut v = vec![
            ("mlp_in.weight".to_string(), vec![self.in_width, 3]),
            ("mlp_in.bias".to_string(), vec![self.in_width]),
        ];
        for l in 0..self.edge_layers {
            for d in 0..self.dense_layers {
                v.push((
                    format!("edge.{l}.dense.{d}.weight"),
                    vec![self.growth, self.dense_in(l, d)],
                ));
                v.push((format!("edge.{l}.dense.{d}.bias"), vec![self.growth]));
            }
        }
        let f = self.feature_width(self.edge_layers);
        v.push(("mlp_out.0.weight".to_string(), vec![self.out_hidden, f]));
        v.push(("mlp_out.0.bias".to_string(), vec![self.out_hidden]));
        v.push(("mlp_out.1.weight".to_string(), vec![3, self.out_hidden]));
        v.push(("mlp_out.1.bias".to_string(), vec![3]));
        v
    }

    fn validate(&self) -> Result<()> {
        if self.k == 0
            || self.in_width == 0
            || self.growth == 0
            || self.dense_layers == 0
            || self.out_hidden == 0
        {
            return Err(Error::invalid(
                "uninet config",
                format!("all widths and k must be positive: {self:?}"),
            ));
        }
        if ![4, 8, 16, 32].contains(&self.growth) || self.growth * self.dense_layers > 128 {
            return Err(Error::invalid(
                "uninet config",
                format!(
                    "growth must be 4, 8, 16 or 32 with growth × dense_layers ≤ 128, got {} × {}",
                    self.growth, self.dense_layers
                ),
            ));
        }
        Ok(())
    }
}

/// Tensor ids of one UniNet inside its [`ParamSet`].
#[derive(Clone, Debug, PartialEq)]
pub struct UniNetIds {
    /// `mlp_in` (weight, bias).
    pub mlp_in: (usize, usize),
    /// `edge[l][d]` (weight, bias).
    pub edge: Vec<Vec<(usize, usize)>>,
    /// `mlp_out` layers (weight, bias).
    pub mlp_out: [(usize, usize); 2],
}

/// A UniNet with its weights.
#[derive(Clone, Debug, PartialEq)]
pub struct UniNet {
    /// Architecture.
    pub cfg: UniNetConfig,
    /// Weights (all trainable), names per [`UniNetConfig::tensor_shapes`].
    pub params: ParamSet,
    /// Where each layer's tensors sit in `params`.
    pub ids: UniNetIds,
}

/// The per-patch geometry both forwards share: kNN graph, neighbourhood scale and the
/// scale-normalised relative coordinates. Computed from the input points, no gradient.
#[derive(Clone, Debug)]
pub struct UniGeometry {
    /// Points in the patch.
    pub n: usize,
    /// Neighbours per point.
    pub k: usize,
    /// Neighbour indices, row-major `n × k` (self excluded).
    pub idx: Vec<u32>,
    /// Indices of the centre of every edge (`i` repeated `k` times), `n·k`.
    pub centre: Vec<u32>,
    /// `(p_j − p_i)/h` per edge, `n·k × 3`.
    pub rel: Mat,
    /// `(p_i − mean_j p_j)/h` per point, `n × 3`.
    pub offset: Mat,
    /// Mean distance to the K nearest neighbours over the patch (model units), > 0.
    pub h: f32,
}

impl UniGeometry {
    /// The geometry of `points` for K neighbours. Needs more than `k` points; a patch whose
    /// points all coincide gets `h = 0` and must be passed through (see [`UniNet::forward`]).
    pub fn new(points: &[Point3], k: usize) -> Result<Self> {
        gpcd_core::geometry::cloud::check_points(points, "UniNet input")?;
        let n = points.len();
        if n <= k {
            return Err(Error::invalid(
                "UniNet input",
                format!("needs more than k = {k} points, got {n}"),
            ));
        }
        let nb = knn_self(points, k, false);
        let mut sum = 0f64;
        for d in &nb.dist2 {
            sum += (*d as f64).sqrt();
        }
        let h = (sum / nb.dist2.len() as f64) as f32;
        let inv = if h > 0.0 { 1.0 / h } else { 0.0 };
        Ok(Self::scaled(points, nb.idx, k, |_| inv, h))
    }

    /// The geometry of `points` on a given neighbour graph (`idx`, row-major `n × k`, self
    /// excluded) with **each point's own scale**: point `i`'s edges and offset are divided
    /// by `scale[i]` (a non-positive or non-finite scale gives zeros), and `h` is 1, so
    /// [`UniNet::forward_geometry`] returns moves in units of each point's scale. For clouds
    /// without one spacing (a depth frame in metres: density falls with range²).
    pub fn with_scales(points: &[Point3], idx: Vec<u32>, k: usize, scale: &[f32]) -> Self {
        assert!(
            k > 0 && idx.len() == points.len() * k && scale.len() == points.len(),
            "UniGeometry::with_scales: {} points, {} indices, k = {k}, {} scales",
            points.len(),
            idx.len(),
            scale.len()
        );
        let inv = |i: usize| {
            let s = scale[i];
            if s > 0.0 && s.is_finite() {
                1.0 / s
            } else {
                0.0
            }
        };
        Self::scaled(points, idx, k, inv, 1.0)
    }

    /// Edges and offsets of point `i` multiplied by `inv(i)`.
    fn scaled(
        points: &[Point3],
        idx: Vec<u32>,
        k: usize,
        inv: impl Fn(usize) -> f32 + Sync,
        h: f32,
    ) -> Self {
        let n = points.len();
        let mut rel = Mat::zeros(n * k, 3);
        let mut offset = Mat::zeros(n, 3);
        rel.data
            .par_chunks_mut(3 * k)
            .zip(offset.data.par_chunks_mut(3))
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, (rel, off))| {
                let p = points[i];
                let inv = inv(i);
                let mut mean = [0f32; 3];
                for (jj, &j) in idx[i * k..(i + 1) * k].iter().enumerate() {
                    let q = points[j as usize];
                    for a in 0..3 {
                        let r = (q[a] - p[a]) * inv;
                        rel[jj * 3 + a] = r;
                        mean[a] += r;
                    }
                }
                for a in 0..3 {
                    off[a] = -mean[a] / k as f32;
                }
            });
        let centre = (0..n * k).map(|e| (e / k) as u32).collect();
        UniGeometry {
            n,
            k,
            idx,
            centre,
            rel,
            offset,
            h,
        }
    }
}

impl UniNet {
    /// A freshly initialised UniNet: PyTorch's default uniform init `U(±1/√fan_in)` for every
    /// layer but the last, which is zero, so the untrained net outputs exactly zero.
    pub fn init(cfg: UniNetConfig, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let mut params = ParamSet::new();
        let mut rng = Rng::new(seed);
        let shapes = cfg.tensor_shapes();
        let n_tensors = shapes.len();
        for (i, (name, shape)) in shapes.iter().enumerate() {
            let n: usize = shape.iter().product();
            let last_layer = i >= n_tensors - 2;
            let fan_in = if name.ends_with(".weight") {
                shape[1]
            } else {
                // A bias follows its weight: same fan-in.
                shapes[i - 1].1[1]
            };
            let bound = 1.0 / (fan_in as f64).sqrt();
            let data = if last_layer {
                vec![0.0; n]
            } else {
                (0..n).map(|_| rng.range(-bound, bound) as f32).collect()
            };
            params.add(name, shape, data, true)?;
        }
        let ids = Self::ids(&cfg, &params)?;
        Ok(UniNet { cfg, params, ids })
    }

    fn ids(cfg: &UniNetConfig, params: &ParamSet) -> Result<UniNetIds> {
        let pair = |base: &str| -> Result<(usize, usize)> {
            Ok((
                params.id(&format!("{base}.weight"))?,
                params.id(&format!("{base}.bias"))?,
            ))
        };
        Ok(UniNetIds {
            mlp_in: pair("mlp_in")?,
            edge: (0..cfg.edge_layers)
                .map(|l| {
                    (0..cfg.dense_layers)
                        .map(|d| pair(&format!("edge.{l}.dense.{d}")))
                        .collect::<Result<Vec<_>>>()
                })
                .collect::<Result<Vec<_>>>()?,
            mlp_out: [pair("mlp_out.0")?, pair("mlp_out.1")?],
        })
    }

    /// Number of parameters.
    pub fn parameter_count(&self) -> usize {
        self.params.trainable_count()
    }

    /// Metadata stored with the weights (architecture, so a file describes itself).
    pub fn metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("format".into(), "gpcd-uninet-v1".into());
        m.insert(
            "uninet_config".into(),
            serde_json::to_string(&self.cfg).unwrap_or_default(),
        );
        m
    }

    /// Writes the weights (safetensors) with the architecture in the metadata plus `extra`
    /// metadata (provenance: backbone, command, iterations, …).
    pub fn save(&self, path: &Path, extra: &BTreeMap<String, String>) -> Result<()> {
        let mut m = self.metadata();
        m.extend(extra.clone());
        self.params.save(path, &m)
    }

    /// Reads weights written by [`UniNet::save`] (or the trainer's checkpoints): the
    /// architecture comes from the file's metadata (defaults when absent), every tensor must be
    /// present with its shape.
    pub fn load(path: &Path) -> Result<Self> {
        Self::from_file(&crate::params::TensorFile::read(path)?, path)
    }

    /// [`UniNet::load`] from an already parsed file (`path` only names it in errors).
    pub fn from_file(file: &crate::params::TensorFile, path: &Path) -> Result<Self> {
        let cfg: UniNetConfig = match file.metadata.get("uninet_config") {
            Some(s) => serde_json::from_str(s).map_err(|e| Error::Weights {
                path: path.to_path_buf(),
                reason: format!("bad uninet_config metadata: {e}"),
            })?,
            None => UniNetConfig::default(),
        };
        let mut net = UniNet::init(cfg, 0)?;
        for (id, e) in net.params.entries().to_vec().iter().enumerate() {
            let (shape, data) = file.get(&e.name).ok_or_else(|| Error::Weights {
                path: path.to_path_buf(),
                reason: format!("missing tensor {}", e.name),
            })?;
            if shape != e.shape {
                return Err(Error::Weights {
                    path: path.to_path_buf(),
                    reason: format!("{}: shape {shape:?}, {:?} expected", e.name, e.shape),
                });
            }
            if let Some(bad) = data.iter().position(|v| !v.is_finite()) {
                return Err(Error::Weights {
                    path: path.to_path_buf(),
                    reason: format!("{}: non-finite value at {bad}", e.name),
                });
            }
            net.params.get_mut(id).data = data;
        }
        Ok(net)
    }

    /// The displacement `UniNet(X)` of every point (model units, same order), without the
    /// step size. Patches with at most K points, or whose points all coincide, get zeros.
    pub fn forward(&self, points: &[Point3]) -> Result<Vec<Point3>> {
        if points.len() <= self.cfg.k {
            gpcd_core::geometry::cloud::check_points(points, "UniNet input")
                .or_else(|e| if points.is_empty() { Ok(()) } else { Err(e) })?;
            return Ok(vec![[0.0; 3]; points.len()]);
        }
        gpcd_core::geometry::cloud::check_points(points, "UniNet input")?;
        // Work in Morton (Z-curve) order so neighbours sit close in memory (≈25 % less time
        // at 10K points in random order); the result is mapped back to the input order.
        let order = morton_order(points);
        let sorted: Vec<Point3> = order.iter().map(|&i| points[i as usize]).collect();
        let geo = UniGeometry::new(&sorted, self.cfg.k)?;
        let d = self.forward_geometry(&geo);
        let mut out = vec![[0f32; 3]; points.len()];
        for (s, &i) in order.iter().enumerate() {
            out[i as usize] = d[s];
        }
        Ok(out)
    }

    /// [`UniNet::forward`] on precomputed geometry.
    pub fn forward_geometry(&self, geo: &UniGeometry) -> Vec<Point3> {
        let _span = tracing::debug_span!("uninet", n = geo.n).entered();
        if geo.h <= 0.0 || !geo.h.is_finite() {
            return vec![[0.0; 3]; geo.n];
        }
        let p = |id: usize| self.params.get(id);
        let (n, g) = (geo.n, self.cfg.growth);
        // Input MLP on the offsets.
        let mut feat = dense_rows(
            &geo.offset,
            p(self.ids.mlp_in.0),
            p(self.ids.mlp_in.1),
            true,
        );
        for layer in &self.ids.edge {
            let parts = EdgeParts::new(layer, &feat, g, |id| p(id));
            let mut next = scratch::mat(n, layer.len() * g + feat.cols);
            match g {
                4 => edge_layer::<4>(geo, &parts, &feat, &mut next),
                8 => edge_layer::<8>(geo, &parts, &feat, &mut next),
                16 => edge_layer::<16>(geo, &parts, &feat, &mut next),
                32 => edge_layer::<32>(geo, &parts, &feat, &mut next),
                _ => unreachable!("growth validated to 4, 8, 16 or 32"),
            }
            scratch::give(parts.qp.data);
            scratch::give(std::mem::replace(&mut feat, next).data);
        }
        let (l0, l1) = (self.ids.mlp_out[0], self.ids.mlp_out[1]);
        let hid = dense_rows(&feat, p(l0.0), p(l0.1), true);
        let out = dense_rows(&hid, p(l1.0), p(l1.1), false);
        let h = geo.h;
        let d = out
            .data
            .chunks_exact(3)
            .map(|d| [d[0] * h, d[1] * h, d[2] * h])
            .collect();
        for m in [feat, hid, out] {
            scratch::give(m.data);
        }
        d
    }
}

/// Indices of `points` sorted along a Z-order curve of their bounding box (10 bits per axis).
fn morton_order(points: &[Point3]) -> Vec<u32> {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let spread = |v: u32| -> u64 {
        // Insert two zero bits between the 10 bits of v.
        let mut x = v as u64 & 0x3ff;
        x = (x | (x << 16)) & 0x0300_00ff;
        x = (x | (x << 8)) & 0x0300_f00f;
        x = (x | (x << 4)) & 0x030c_30c3;
        (x | (x << 2)) & 0x0924_9249
    };
    let mut keyed: Vec<(u64, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut code = 0u64;
            for a in 0..3 {
                let ext = hi[a] - lo[a];
                let q = if ext > 0.0 {
                    (((p[a] - lo[a]) / ext) * 1023.0) as u32
                } else {
                    0
                };
                code |= spread(q.min(1023)) << a;
            }
            (code, i as u32)
        })
        .collect();
    // Keys are unique (the index breaks ties), so the parallel sort is deterministic.
    keyed.par_sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

/// One EdgeConv's dense layers in factorised form. Dense layer `d` reads
/// `[new_d, F_i, F_j − F_i, rel]` (`new_d`: the previous layers' outputs of the same edge,
/// newest first, `d·g` values); its `F_i` / `F_j − F_i` parts are computed once per point:
/// `W_a·F_i + W_b·(F_j − F_i) = (W_a − W_b)·F_i + W_b·F_j`.
struct EdgeParts {
    /// Per point, per dense layer `d`: `[(W_a − W_b)·F_i + b_d, W_b·F_i]` (`g` values each),
    /// row-major `n × 2·nd·g` — all layers from one matrix product.
    qp: Mat,
    /// Per dense layer `d`: its per-edge weights transposed, `(3 + d·g) × g`: the 3 rel
    /// channels, then the previous layers' outputs (newest first).
    wt: Vec<Vec<f32>>,
}

impl EdgeParts {
    fn new<'a>(
        layer: &[(usize, usize)],
        feat: &Mat,
        g: usize,
        p: impl Fn(usize) -> &'a Mat,
    ) -> EdgeParts {
        let c = feat.cols;
        let nd = layer.len();
        let w2 = 2 * nd * g;
        let mut stacked = Mat::zeros(w2, c);
        let mut bias = Mat::zeros(1, w2);
        let mut wt = Vec::with_capacity(nd);
        for (d, &(w, b)) in layer.iter().enumerate() {
            let wm = p(w);
            // Dense input order: [new (newest first) …, F_i, F_j − F_i, rel].
            let n_new = d * g;
            debug_assert_eq!(wm.cols, n_new + 2 * c + 3);
            let mut t = vec![0f32; (3 + n_new) * g];
            for o in 0..g {
                let row = wm.row(o);
                let (qo, po) = (d * 2 * g + o, d * 2 * g + g + o);
                for ch in 0..c {
                    stacked.data[qo * c + ch] = row[n_new + ch] - row[n_new + c + ch];
                    stacked.data[po * c + ch] = row[n_new + c + ch];
                }
                bias.data[qo] = p(b).data[o];
                for a in 0..3 {
                    t[a * g + o] = row[n_new + 2 * c + a];
                }
                for m in 0..n_new {
                    t[(3 + m) * g + o] = row[m];
                }
            }
            wt.push(t);
        }
        EdgeParts {
            qp: dense_rows(feat, &stacked, &bias, false),
            wt,
        }
    }
}

/// One EdgeConv: per point, the dense layers on each of its K edges, max-pooled, followed
/// by the point's own features. `G` is the growth (compile-time so the per-edge products
/// are fixed-width vector operations).
fn edge_layer<const G: usize>(geo: &UniGeometry, parts: &EdgeParts, feat: &Mat, next: &mut Mat) {
    let width = next.cols;
    let nd = parts.wt.len();
    assert!(
        parts.qp.rows == geo.n
            && parts.qp.cols == 2 * nd * G
            && feat.rows == geo.n
            && width == nd * G + feat.cols
            && nd * G <= MAX_NEW
            && geo.idx.len() == geo.n * geo.k
            && geo.rel.data.len() == geo.n * geo.k * 3
            && parts
                .wt
                .iter()
                .enumerate()
                .all(|(d, w)| w.len() == (3 + d * G) * G),
        "edge layer shapes"
    );
    #[cfg(target_arch = "x86_64")]
    let fast = G == 16 && gpcd_core::util::cpu::has_avx512();
    #[cfg(not(target_arch = "x86_64"))]
    let fast = false;
    next.data
        .par_chunks_mut(width)
        .with_min_len(64)
        .enumerate()
        .for_each_init(
            || vec![0f32; EDGE_BLOCK * MAX_NEW],
            |buf, (i, out)| {
                #[cfg(target_arch = "x86_64")]
                if fast {
                    // SAFETY: the CPU supports AVX-512F (checked at run time above), G = 16
                    // and every shape the kernel relies on is asserted above.
                    unsafe { edge_point_avx512(i, geo, parts, feat, out, buf) };
                    return;
                }
                let _ = fast;
                edge_point::<G>(i, geo, parts, feat, out, &mut buf[..MAX_NEW]);
            },
        );
}

/// Most dense outputs an EdgeConv concatenates (`growth × dense_layers ≤ 128`, validated).
const MAX_NEW: usize = 128;

/// Edges an AVX-512 block evaluates together (independent FMA chains that hide latency).
const EDGE_BLOCK: usize = 8;

/// [`edge_point`] for G = 16 with AVX-512: the point's edges in blocks of [`EDGE_BLOCK`]
/// (a short last block repeats its last edge, which the max-pool ignores), one 16-lane
/// vector per dense layer and edge, the previous layers' outputs broadcast from a per-edge
/// buffer. Same sums as [`edge_point`] up to FMA contraction and summation order.
///
/// # Safety
/// AVX-512F must be available and the shapes asserted in [`edge_layer`] must hold.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn edge_point_avx512(
    i: usize,
    geo: &UniGeometry,
    parts: &EdgeParts,
    feat: &Mat,
    out: &mut [f32],
    buf: &mut [f32],
) {
    use std::arch::x86_64::*;
    // SAFETY: every pointer offset below stays inside its row: q/p rows hold 2·nd·G values,
    // wt[d] holds (3 + d·G)·G, buf rows MAX_NEW ≥ nd·G, maxes nd·G (asserted in edge_layer).
    unsafe {
        const G: usize = 16;
        let nd = parts.wt.len();
        let out_new = nd * G;
        let w2 = 2 * nd * G;
        let k = geo.k;
        let qrow = &parts.qp.data[i * w2..(i + 1) * w2];
        let zero = _mm512_setzero_ps();
        let mut maxv = [_mm512_set1_ps(f32::NEG_INFINITY); MAX_NEW / G];
        // `buf` row t (MAX_NEW values): edge t's dense outputs, newest first (layer d at
        // out_new − (d+1)·G); only values written for the same edge are read back.
        assert!(buf.len() >= EDGE_BLOCK * MAX_NEW);
        let buf = buf.as_mut_ptr();
        let mut start = 0;
        while start < k {
            let mut prow = [qrow.as_ptr(); EDGE_BLOCK];
            let mut rel = [[zero; 3]; EDGE_BLOCK];
            for t in 0..EDGE_BLOCK {
                let e = i * k + (start + t).min(k - 1);
                let j = geo.idx[e] as usize;
                prow[t] = parts.qp.data[j * w2..(j + 1) * w2].as_ptr();
                let r = &geo.rel.data[e * 3..e * 3 + 3];
                rel[t] = [
                    _mm512_set1_ps(r[0]),
                    _mm512_set1_ps(r[1]),
                    _mm512_set1_ps(r[2]),
                ];
            }
            for d in 0..nd {
                let wt = parts.wt[d].as_ptr();
                let n_new = d * G;
                let q = _mm512_loadu_ps(qrow.as_ptr().add(d * 2 * G));
                let (w0, w1, w2r) = (
                    _mm512_loadu_ps(wt),
                    _mm512_loadu_ps(wt.add(G)),
                    _mm512_loadu_ps(wt.add(2 * G)),
                );
                let mut s = [zero; EDGE_BLOCK];
                for t in 0..EDGE_BLOCK {
                    let pj = _mm512_loadu_ps(prow[t].add(d * 2 * G + G));
                    let mut v = _mm512_add_ps(q, pj);
                    v = _mm512_fmadd_ps(w0, rel[t][0], v);
                    v = _mm512_fmadd_ps(w1, rel[t][1], v);
                    s[t] = _mm512_fmadd_ps(w2r, rel[t][2], v);
                }
                let prev = out_new - n_new;
                for m in 0..n_new {
                    let w = _mm512_loadu_ps(wt.add((3 + m) * G));
                    for t in 0..EDGE_BLOCK {
                        let x = _mm512_set1_ps(*buf.add(t * MAX_NEW + prev + m));
                        s[t] = _mm512_fmadd_ps(w, x, s[t]);
                    }
                }
                let dst = prev - G;
                for t in 0..EDGE_BLOCK {
                    let v = if d + 1 < nd {
                        _mm512_max_ps(s[t], zero)
                    } else {
                        s[t]
                    };
                    _mm512_storeu_ps(buf.add(t * MAX_NEW + dst), v);
                    maxv[d] = _mm512_max_ps(maxv[d], v);
                }
            }
            start += EDGE_BLOCK;
        }
        for d in 0..nd {
            _mm512_storeu_ps(out.as_mut_ptr().add(out_new - (d + 1) * G), maxv[d]);
        }
    }
    out[parts.wt.len() * 16..].copy_from_slice(feat.row(i));
}

/// The EdgeConv output row of point `i`: per edge the dense layers (newest first), max over
/// the K edges, then the point's own features (portable path).
#[inline(always)]
fn edge_point<const G: usize>(
    i: usize,
    geo: &UniGeometry,
    parts: &EdgeParts,
    feat: &Mat,
    out: &mut [f32],
    buf: &mut [f32],
) {
    let nd = parts.wt.len();
    let out_new = nd * G;
    let w2 = 2 * nd * G;
    let (maxes, centre) = out.split_at_mut(out_new);
    maxes.fill(f32::NEG_INFINITY);
    // `new` = [c, b, a] newest first for the current edge.
    let new = &mut buf[..out_new];
    let qrow = &parts.qp.data[i * w2..(i + 1) * w2];
    for jj in 0..geo.k {
        let e = i * geo.k + jj;
        let j = geo.idx[e] as usize;
        let prow = &parts.qp.data[j * w2..(j + 1) * w2];
        let rel = geo.rel.row(e);
        let (r0, r1, r2) = (rel[0], rel[1], rel[2]);
        for (d, wt) in parts.wt.iter().enumerate() {
            let n_new = d * G;
            let q = as_arr::<G>(&qrow[d * 2 * G..d * 2 * G + G]);
            let pj = as_arr::<G>(&prow[d * 2 * G + G..(d + 1) * 2 * G]);
            let w0 = as_arr::<G>(&wt[..G]);
            let w1 = as_arr::<G>(&wt[G..2 * G]);
            let w2 = as_arr::<G>(&wt[2 * G..3 * G]);
            let mut s = [0f32; G];
            for o in 0..G {
                s[o] = q[o] + pj[o] + w0[o] * r0 + w1[o] * r1 + w2[o] * r2;
            }
            let (front, prev) = new.split_at_mut(out_new - n_new);
            for (m, &x) in prev.iter().enumerate() {
                let w = as_arr::<G>(&wt[(3 + m) * G..(4 + m) * G]);
                for o in 0..G {
                    s[o] += w[o] * x;
                }
            }
            let dst = &mut front[out_new - n_new - G..];
            if d + 1 < nd {
                for o in 0..G {
                    dst[o] = s[o].max(0.0);
                }
            } else {
                dst.copy_from_slice(&s);
            }
        }
        for (m, v) in maxes.iter_mut().zip(new.iter()) {
            *m = m.max(*v);
        }
    }
    centre.copy_from_slice(feat.row(i));
}

#[inline(always)]
fn as_arr<const G: usize>(s: &[f32]) -> &[f32; G] {
    // Callers slice exactly G values; a mismatch is a bug in this module.
    s.try_into().expect("slice of G values")
}

/// `x·wᵀ + b`, then ReLU when `relu`, for row-major `x` (n × in), `w` (out × in), `b`
/// (out values); the result lives in a [`scratch`] buffer.
fn dense_rows(x: &Mat, w: &Mat, b: &Mat, relu: bool) -> Mat {
    let (n, cin, cout) = (x.rows, x.cols, w.rows);
    debug_assert_eq!(w.cols, cin);
    debug_assert_eq!(b.data.len(), cout);
    let mut y = scratch::mat(n, cout);
    matmul(
        &mut y.data,
        &x.data,
        false,
        &w.data,
        true,
        n,
        cin,
        cout,
        false,
    );
    y.data.par_chunks_mut(cout * 256).for_each(|rows| {
        for r in rows.chunks_exact_mut(cout) {
            for (a, c) in r.iter_mut().zip(&b.data) {
                let v = *a + c;
                *a = if relu { v.max(0.0) } else { v };
            }
        }
    });
    y
}

/// Per-thread reusable buffers for the inference forward. It needs the same few large
/// arrays (≈ 500 floats per point) on every call; freshly allocated, each comes back from
/// the kernel as new zero pages, and the page faults were ≈ 20 % of a 10K-point forward.
mod scratch {
    use crate::tensor::Mat;
    use std::cell::RefCell;

    /// Most floats a thread keeps between calls (128 MiB: a 50K-point forward's buffers).
    const MAX_RETAINED: usize = 32 << 20;
    /// Most buffers a thread keeps.
    const MAX_BUFFERS: usize = 8;

    thread_local! {
        static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
    }

    /// A `rows × cols` matrix whose values are unspecified (stale values of an earlier
    /// use): the caller overwrites every entry.
    pub(super) fn mat(rows: usize, cols: usize) -> Mat {
        let len = rows * cols;
        let reused = POOL.with(|p| {
            let mut p = p.borrow_mut();
            // The smallest buffer that fits, else the largest one (grown below).
            let fit = (0..p.len())
                .filter(|&i| p[i].capacity() >= len)
                .min_by_key(|&i| p[i].capacity());
            let pick = fit.or_else(|| (0..p.len()).max_by_key(|&i| p[i].capacity()));
            pick.map(|i| p.swap_remove(i))
        });
        let mut data = reused.unwrap_or_default();
        if data.len() >= len {
            data.truncate(len);
        } else {
            data.resize(len, 0.0);
        }
        Mat { rows, cols, data }
    }

    /// Returns a buffer for later [`mat`] calls (dropped when the pool is full).
    pub(super) fn give(v: Vec<f32>) {
        POOL.with(|p| {
            let mut p = p.borrow_mut();
            let held: usize = p.iter().map(|v| v.capacity()).sum();
            if p.len() < MAX_BUFFERS && held + v.capacity() <= MAX_RETAINED {
                p.push(v);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A UniNet with random weights everywhere (the last layer too, so outputs are non-zero).
    fn random_net(cfg: UniNetConfig, seed: u64) -> UniNet {
        let mut net = UniNet::init(cfg, seed).unwrap();
        let mut r = Rng::new(seed + 1);
        for &id in &[net.ids.mlp_out[1].0, net.ids.mlp_out[1].1] {
            for v in &mut net.params.get_mut(id).data {
                *v = r.range(-0.3, 0.3) as f32;
            }
        }
        net
    }

    /// The paper's definition evaluated literally in f64: brute-force kNN in input order, the
    /// full edge feature `[F_i, F_j − F_i, rel]` per edge, the dense layers on the
    /// concatenations, max over neighbours — no factorisation, no reordering.
    fn reference_forward(net: &UniNet, pts: &[Point3]) -> Vec<[f64; 3]> {
        let (n, k) = (pts.len(), net.cfg.k);
        let w = |id: usize| {
            let m = net.params.get(id);
            (
                m.rows,
                m.cols,
                m.data.iter().map(|&v| v as f64).collect::<Vec<f64>>(),
            )
        };
        let dense = |(wid, bid): (usize, usize), x: &[f64]| -> Vec<f64> {
            let (rows, cols, wd) = w(wid);
            let (_, _, bd) = w(bid);
            assert_eq!(cols, x.len());
            (0..rows)
                .map(|o| bd[o] + (0..cols).map(|c| wd[o * cols + c] * x[c]).sum::<f64>())
                .collect()
        };
        let relu = |v: Vec<f64>| v.into_iter().map(|x| x.max(0.0)).collect::<Vec<f64>>();
        let p64 = |i: usize| pts[i].map(|v| v as f64);
        let mut nbrs = Vec::with_capacity(n);
        let mut dsum = 0f64;
        for i in 0..n {
            let mut d: Vec<(f64, usize)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| {
                    let (a, b) = (p64(i), p64(j));
                    ((0..3).map(|x| (a[x] - b[x]).powi(2)).sum::<f64>(), j)
                })
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0));
            d.truncate(k);
            dsum += d.iter().map(|x| x.0.sqrt()).sum::<f64>();
            nbrs.push(d.into_iter().map(|x| x.1).collect::<Vec<usize>>());
        }
        let h = dsum / (n * k) as f64;
        let rel = |i: usize, j: usize| -> [f64; 3] {
            let (a, b) = (p64(i), p64(j));
            [(b[0] - a[0]) / h, (b[1] - a[1]) / h, (b[2] - a[2]) / h]
        };
        let mut feat: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                let mut off = [0f64; 3];
                for &j in &nbrs[i] {
                    let r = rel(i, j);
                    for a in 0..3 {
                        off[a] -= r[a] / k as f64;
                    }
                }
                relu(dense(net.ids.mlp_in, &off))
            })
            .collect();
        for layer in &net.ids.edge {
            let next: Vec<Vec<f64>> = (0..n)
                .map(|i| {
                    let mut best: Vec<f64> = Vec::new();
                    for &j in &nbrs[i] {
                        let mut e: Vec<f64> = feat[i].clone();
                        e.extend(feat[j].iter().zip(&feat[i]).map(|(a, b)| a - b));
                        e.extend(rel(i, j));
                        let mut new: Vec<f64> = Vec::new();
                        for (d, &ids) in layer.iter().enumerate() {
                            let mut x = new.clone();
                            x.extend(&e);
                            let y = dense(ids, &x);
                            let y = if d + 1 < layer.len() { relu(y) } else { y };
                            let mut nn = y;
                            nn.extend(new);
                            new = nn;
                        }
                        if best.is_empty() {
                            best = new;
                        } else {
                            for (b, v) in best.iter_mut().zip(new) {
                                *b = b.max(v);
                            }
                        }
                    }
                    best.extend(&feat[i]);
                    best
                })
                .collect();
            feat = next;
        }
        feat.iter()
            .map(|f| {
                let o = dense(net.ids.mlp_out[1], &relu(dense(net.ids.mlp_out[0], f)));
                [o[0] * h, o[1] * h, o[2] * h]
            })
            .collect()
    }

    fn check_against_reference(cfg: UniNetConfig, n: usize, seed: u64) {
        let net = random_net(cfg, seed);
        let mut r = Rng::new(seed + 10);
        // A noisy sphere in random order, so the Morton reordering is exercised.
        let pts: Vec<Point3> = (0..n)
            .map(|_| {
                let v = r.unit_vector();
                let s = 2.0 + 0.05 * r.normal();
                [
                    (s * v[0]) as f32,
                    (s * v[1]) as f32,
                    (s * v[2] + 1.0) as f32,
                ]
            })
            .collect();
        let fast = net.forward(&pts).unwrap();
        let reference = reference_forward(&net, &pts);
        let scale = reference.iter().flatten().fold(0f64, |m, v| m.max(v.abs()));
        let diff = fast
            .iter()
            .zip(&reference)
            .flat_map(|(a, b)| (0..3).map(move |x| (a[x] as f64 - b[x]).abs()))
            .fold(0f64, f64::max);
        assert!(scale > 1e-3, "outputs are trivially small: {scale}");
        assert!(
            diff <= 1e-5 * scale,
            "max |fast − reference| = {diff:e}, scale {scale:e}"
        );
    }

    #[test]
    fn forward_matches_the_literal_definition_on_random_weights() {
        check_against_reference(UniNetConfig::default(), 700, 21);
    }

    #[test]
    fn forward_matches_the_literal_definition_for_other_widths() {
        // Growth 8 and 4 dense layers: the portable per-edge path and a deeper dense block.
        let cfg = UniNetConfig {
            k: 6,
            in_width: 20,
            growth: 8,
            dense_layers: 4,
            edge_layers: 3,
            out_hidden: 24,
        };
        check_against_reference(cfg, 300, 5);
    }

    #[test]
    fn default_architecture_has_21251_parameters_in_the_paper_budget() {
        let net = UniNet::init(UniNetConfig::default(), 1).unwrap();
        assert_eq!(net.parameter_count(), 21_251);
        assert!((15_000..=25_000).contains(&net.parameter_count()));
    }

    #[test]
    fn untrained_uninet_is_the_identity() {
        let net = UniNet::init(UniNetConfig::default(), 3).unwrap();
        let mut r = Rng::new(5);
        let pts: Vec<Point3> = (0..300)
            .map(|_| {
                let v = r.unit_vector();
                [v[0] as f32, v[1] as f32, v[2] as f32]
            })
            .collect();
        let d = net.forward(&pts).unwrap();
        assert_eq!(d.len(), pts.len());
        assert!(d.iter().flatten().all(|v| *v == 0.0));
    }

    #[test]
    fn bad_and_tiny_inputs() {
        let net = UniNet::init(UniNetConfig::default(), 3).unwrap();
        assert!(net.forward(&[]).unwrap().is_empty());
        assert_eq!(net.forward(&[[0.0; 3]; 5]).unwrap(), vec![[0.0; 3]; 5]);
        assert!(net.forward(&[[f32::NAN, 0.0, 0.0]; 20]).is_err());
        // All points equal: h = 0, passed through.
        assert_eq!(net.forward(&[[1.0; 3]; 20]).unwrap(), vec![[0.0; 3]; 20]);
    }
}
