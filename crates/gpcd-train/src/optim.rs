//! The Adam optimiser and its gradient buffers over a [`ParamSet`].

use gpcd_core::error::{Error, Result};
use gpcd_model::params::{ParamSet, TensorFile};
use gpcd_model::tensor::Mat;

/// Gradients aligned with a [`ParamSet`] (one matrix per tensor, zeros for non-trainable).
#[derive(Clone, Debug, PartialEq)]
pub struct GradBuf {
    /// Per tensor id.
    pub g: Vec<Mat>,
}

impl GradBuf {
    /// Zero gradients shaped like `params`.
    pub fn zeros(params: &ParamSet) -> Self {
        GradBuf {
            g: params
                .entries()
                .iter()
                .map(|e| Mat::zeros(e.value.rows, e.value.cols))
                .collect(),
        }
    }

    /// Adds the parameter gradients of one backward pass.
    pub fn add(&mut self, grads: &crate::graph::Gradients) {
        for (pid, m) in grads.params() {
            self.g[pid].add_assign(m);
        }
    }

    /// Adds another buffer.
    pub fn add_buf(&mut self, other: &GradBuf) {
        for (a, b) in self.g.iter_mut().zip(&other.g) {
            a.add_assign(b);
        }
    }

    /// Multiplies every gradient by `c`.
    pub fn scale(&mut self, c: f32) {
        for m in &mut self.g {
            for v in &mut m.data {
                *v *= c;
            }
        }
    }

    /// Global L2 norm.
    pub fn norm(&self) -> f64 {
        self.g
            .iter()
            .flat_map(|m| m.data.iter())
            .map(|v| (*v as f64) * (*v as f64))
            .sum::<f64>()
            .sqrt()
    }
}

/// Adam (Kingma & Ba) with bias correction, β = (0.9, 0.999), ε = 1e-8, optional L2 weight
/// decay added to the gradient (PyTorch `Adam(weight_decay=…)` semantics).
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    /// First moments per tensor.
    pub m: Vec<Vec<f32>>,
    /// Second moments per tensor.
    pub v: Vec<Vec<f32>>,
    /// Steps taken.
    pub t: u64,
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// ε.
    pub eps: f32,
    /// L2 weight decay.
    pub weight_decay: f32,
}

impl Adam {
    /// Fresh moments for `params`.
    pub fn new(params: &ParamSet) -> Self {
        Adam {
            m: params
                .entries()
                .iter()
                .map(|e| vec![0.0; e.value.data.len()])
                .collect(),
            v: params
                .entries()
                .iter()
                .map(|e| vec![0.0; e.value.data.len()])
                .collect(),
            t: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }

    /// One update of every trainable tensor with learning rate `lr`.
    pub fn step(&mut self, params: &mut ParamSet, grads: &GradBuf, lr: f32) {
        self.t += 1;
        let bc1 = 1.0 - (self.beta1 as f64).powi(self.t as i32);
        let bc2 = 1.0 - (self.beta2 as f64).powi(self.t as i32);
        let step = (lr as f64 / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        for id in 0..params.len() {
            if !params.entry(id).trainable {
                continue;
            }
            let (b1, b2, eps, wd) = (self.beta1, self.beta2, self.eps, self.weight_decay);
            let g = &grads.g[id].data;
            let (m, v) = (&mut self.m[id], &mut self.v[id]);
            let p = &mut params.get_mut(id).data;
            for i in 0..p.len() {
                let gi = g[i] + wd * p[i];
                m[i] = b1 * m[i] + (1.0 - b1) * gi;
                v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
                p[i] -= step * m[i] / (v[i].sqrt() / bc2_sqrt + eps);
            }
        }
    }

    /// The moments as extra tensors for a checkpoint (`adam.m.<name>`, `adam.v.<name>`).
    pub fn as_tensors<'a>(&'a self, params: &ParamSet) -> Vec<(String, Vec<usize>, &'a [f32])> {
        let mut out = Vec::new();
        for (id, e) in params.entries().iter().enumerate() {
            out.push((
                format!("adam.m.{}", e.name),
                e.shape.clone(),
                &self.m[id][..],
            ));
            out.push((
                format!("adam.v.{}", e.name),
                e.shape.clone(),
                &self.v[id][..],
            ));
        }
        out
    }

    /// Restores moments saved by [`Adam::as_tensors`] from a parsed checkpoint.
    pub fn restore(&mut self, params: &ParamSet, file: &TensorFile, t: u64) -> Result<()> {
        for (id, e) in params.entries().iter().enumerate() {
            for (prefix, dst) in [("adam.m.", &mut self.m[id]), ("adam.v.", &mut self.v[id])] {
                let name = format!("{prefix}{}", e.name);
                let (_, data) = file
                    .get(&name)
                    .ok_or_else(|| Error::Other(format!("checkpoint lacks {name}")))?;
                if data.len() != dst.len() {
                    return Err(Error::Other(format!("checkpoint {name}: wrong length")));
                }
                *dst = data;
            }
        }
        self.t = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_minimises_a_quadratic() {
        let mut p = ParamSet::new();
        p.add("x", &[3], vec![3.0, -2.0, 1.0], true).unwrap();
        let mut opt = Adam::new(&p);
        for _ in 0..2000 {
            let mut g = GradBuf::zeros(&p);
            for i in 0..3 {
                g.g[0].data[i] = 2.0 * (p.get(0).data[i] - i as f32);
            }
            opt.step(&mut p, &g, 0.01);
        }
        for i in 0..3 {
            assert!((p.get(0).data[i] - i as f32).abs() < 1e-2, "{:?}", p.get(0));
        }
    }
}
