//! Training forms of the networks on the reverse-mode tape ([`crate::graph`]).
//!
//! Each function records the same computation as the corresponding inference forward in
//! [`gpcd_model`] (tied by parity tests) and returns the output variable; parameters enter
//! the tape with their [`ParamSet`](crate::ParamSet) ids so
//! [`GradBuf::add`](crate::GradBuf::add) collects their gradients.

use crate::graph::{Graph, Var};
use gpcd_model::uninet::{UniGeometry, UniNet};

/// Records UniNet on `geo` and returns its displacement (`n × 3`, model units, already
/// multiplied by the scale `h`, not by the step size).
///
/// Factorised like the inference forward: the `[F_i, F_j − F_i]` part of each dense layer is
/// `(W_a − W_b)·F_i + W_b·F_j`, computed per point and gathered per edge, so no edge-level
/// feature matrix of width `2c + 3` is ever built (the same values, far less memory traffic).
pub fn uninet_forward(g: &mut Graph, net: &UniNet, geo: &UniGeometry) -> Var {
    let p = |g: &mut Graph, id: usize| g.param(id, net.params.get(id));
    let off = g.constant(geo.offset.clone());
    let (w, b) = net.ids.mlp_in;
    let (wv, bv) = (p(g, w), p(g, b));
    let f0 = g.linear(off, wv, Some(bv));
    let mut f = g.relu(f0);
    let rel = g.constant(geo.rel.clone());
    for layer in &net.ids.edge {
        let c = g.value(f).cols;
        let mut news: Vec<Var> = Vec::new(); // newest first
        for (d, &(w, b)) in layer.iter().enumerate() {
            let wv = p(g, w);
            let bv = p(g, b);
            // Input blocks of W: [new (newest first) | F_i | F_j − F_i | rel].
            let n_new = g.value(wv).cols - 2 * c - 3;
            let wa = g.columns(wv, n_new, n_new + c);
            let wb = g.columns(wv, n_new + c, n_new + 2 * c);
            let wab = g.sub(wa, wb);
            let q = g.linear(f, wab, Some(bv));
            let pj = g.linear(f, wb, None);
            let qe = g.gather(q, geo.centre.clone());
            let pe = g.gather(pj, geo.idx.clone());
            let mut parts: Vec<(Var, usize)> = Vec::new();
            let mut col = 0;
            for &nv in &news {
                parts.push((nv, col));
                col += g.value(nv).cols;
            }
            parts.push((rel, n_new + 2 * c));
            let r = g.linear_parts(&parts, wv, None);
            let s = g.add(qe, pe);
            let y = g.add(s, r);
            let y = if d + 1 < layer.len() { g.relu(y) } else { y };
            news.insert(0, y);
        }
        let stacked = g.concat(&news);
        let pooled = g.group_max(stacked, geo.k);
        f = g.concat(&[pooled, f]);
    }
    let (w, b) = net.ids.mlp_out[0];
    let (wv, bv) = (p(g, w), p(g, b));
    let hid = g.linear(f, wv, Some(bv));
    let hid = g.relu(hid);
    let (w, b) = net.ids.mlp_out[1];
    let (wv, bv) = (p(g, w), p(g, b));
    let out = g.linear(hid, wv, Some(bv));
    g.scale(out, geo.h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::GradBuf;
    use gpcd_core::geometry::Point3;
    use gpcd_core::util::Rng;
    use gpcd_model::tensor::Mat;
    use gpcd_model::uninet::UniNetConfig;

    fn blob(n: usize, seed: u64) -> Vec<Point3> {
        let mut r = Rng::new(seed);
        (0..n)
            .map(|_| {
                let v = r.unit_vector();
                let s = 1.0 + 0.05 * r.normal();
                [(v[0] * s) as f32, (v[1] * s) as f32, (v[2] * s) as f32]
            })
            .collect()
    }

    /// A UniNet whose last layer is random too (so outputs and gradients are non-trivial).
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

    #[test]
    fn tape_forward_matches_inference_forward() {
        let net = random_net(UniNetConfig::default(), 7);
        let pts = blob(500, 2);
        let geo = UniGeometry::new(&pts, 8).unwrap();
        let fast = net.forward_geometry(&geo);
        let mut g = Graph::new();
        let out = uninet_forward(&mut g, &net, &geo);
        let tape = g.value(out);
        let mut max_abs = 0f32;
        let mut max_diff = 0f32;
        for (i, d) in fast.iter().enumerate() {
            for a in 0..3 {
                max_abs = max_abs.max(d[a].abs());
                max_diff = max_diff.max((d[a] - tape.at(i, a)).abs());
            }
        }
        assert!(max_abs > 1e-3, "outputs are trivially zero");
        assert!(
            max_diff <= 1e-5 * max_abs.max(1.0),
            "{max_diff} vs scale {max_abs}"
        );
    }

    #[test]
    fn uninet_parameter_gradients_match_finite_differences() {
        // A narrow UniNet in f32: check a sample of entries of every tensor.
        let cfg = UniNetConfig {
            in_width: 6,
            growth: 4,
            out_hidden: 8,
            ..UniNetConfig::default()
        };
        let mut net = random_net(cfg, 11);
        let pts = blob(30, 3);
        let geo = UniGeometry::new(&pts, 8).unwrap();
        let mut r = Rng::new(4);
        let probe: Vec<f32> = (0..pts.len() * 3).map(|_| r.normal() as f32).collect();
        let objective = |net: &UniNet| -> f64 {
            net.forward_geometry(&geo)
                .iter()
                .flatten()
                .zip(&probe)
                .map(|(a, b)| *a as f64 * *b as f64)
                .sum()
        };
        let mut g = Graph::new();
        let out = uninet_forward(&mut g, &net, &geo);
        let grads = g.backward(out, Mat::from_vec(pts.len(), 3, probe.clone()).unwrap());
        let mut buf = GradBuf::zeros(&net.params);
        buf.add(&grads);
        // Directional derivatives, one random unit direction per tensor. Per-entry differences
        // of a piecewise-linear net in f32 are dominated by kinks (a max-pool winner or a ReLU
        // switching inside ±eps) and rounding; a direction where two step sizes disagree sits
        // on a kink and is skipped. Each op's backward is checked exactly in graph.rs; this
        // checks the wiring (concat order, reused features, gather/max routing) end to end.
        let (mut checked, mut kinks) = (0, 0);
        for id in 0..net.params.len() {
            let mut r = Rng::new(100 + id as u64);
            let len = net.params.get(id).data.len();
            let mut dir: Vec<f32> = (0..len).map(|_| r.normal() as f32).collect();
            let norm = dir.iter().map(|v| v * v).sum::<f32>().sqrt();
            dir.iter_mut().for_each(|v| *v /= norm);
            let analytic: f64 = buf.g[id]
                .data
                .iter()
                .zip(&dir)
                .map(|(g, d)| *g as f64 * *d as f64)
                .sum();
            let orig = net.params.get(id).data.clone();
            let mut fd = |eps: f32| {
                let shifted = |t: f32| orig.iter().zip(&dir).map(|(o, d)| o + t * d).collect();
                net.params.get_mut(id).data = shifted(eps);
                let fp = objective(&net);
                net.params.get_mut(id).data = shifted(-eps);
                let fm = objective(&net);
                net.params.get_mut(id).data = orig.clone();
                (fp - fm) / (2.0 * eps as f64)
            };
            let (f1, f2) = (fd(1e-3), fd(5e-4));
            let scale = f1.abs().max(analytic.abs()).max(1e-2);
            if (f1 - f2).abs() > 1e-2 * scale {
                kinks += 1;
                continue;
            }
            assert!(
                (f1 - analytic).abs() < 3e-2 * scale,
                "{}: directional finite difference {f1} vs tape {analytic}",
                net.params.entry(id).name
            );
            checked += 1;
        }
        assert!(
            checked * 4 >= net.params.len() * 3,
            "{kinks} kinks vs {checked} checked"
        );
        assert!(buf.norm() > 0.0);
    }
}
