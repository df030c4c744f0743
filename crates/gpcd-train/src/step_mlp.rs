//! The per-step MLP of the one-file trainers (`gpcd train scan`, `gpcd train fit`):
//! `fc1 (F→H) → ReLU → fc2 (H→H) → ReLU → fc3 (H→C)`, its parameters in a [`ParamSet`]
//! under the names inference loads (`step.{s}.fc{1,2,3}.{weight,bias}`, PyTorch layout), and
//! one row's forward and backward pass written out by hand (these nets are tiny: a tape
//! would cost more than the arithmetic).

use gpcd_core::error::Result;
use gpcd_core::util::Rng;
use gpcd_model::params::ParamSet;

/// One step's MLP as trainable parameters (ids into a [`ParamSet`]).
pub struct StepMlp {
    pub n_in: usize,
    pub hidden: usize,
    pub n_out: usize,
    /// Parameter ids of the weights and biases of fc1, fc2, fc3.
    pub w: [usize; 3],
    pub b: [usize; 3],
}

/// Per-row scratch of [`StepMlp::forward_row`] / [`StepMlp::backward_row`].
pub struct RowScratch {
    pub z1: Vec<f32>,
    pub z2: Vec<f32>,
    pub d1: Vec<f32>,
    pub d2: Vec<f32>,
    pub y: Vec<f32>,
}

impl StepMlp {
    /// Adds step `step`'s layers to `params`: He-normal hidden layers, a near-zero output
    /// layer (σ 0.01, so a new step starts close to "no move"), zero biases.
    pub fn add(
        params: &mut ParamSet,
        step: usize,
        n_in: usize,
        hidden: usize,
        n_out: usize,
        rng: &mut Rng,
    ) -> Result<StepMlp> {
        let dims = [(n_in, hidden), (hidden, hidden), (hidden, n_out)];
        let mut w = [0; 3];
        let mut b = [0; 3];
        for (l, &(fan_in, fan_out)) in dims.iter().enumerate() {
            let std = if l == 2 {
                0.01
            } else {
                (2.0 / fan_in as f64).sqrt()
            };
            let vals = (0..fan_in * fan_out)
                .map(|_| (rng.normal() * std) as f32)
                .collect();
            w[l] = params.add(
                &format!("step.{step}.fc{}.weight", l + 1),
                &[fan_out, fan_in],
                vals,
                true,
            )?;
            b[l] = params.add(
                &format!("step.{step}.fc{}.bias", l + 1),
                &[fan_out],
                vec![0.0; fan_out],
                true,
            )?;
        }
        Ok(StepMlp {
            n_in,
            hidden,
            n_out,
            w,
            b,
        })
    }

    /// Scratch buffers sized for this net.
    pub fn scratch(&self) -> RowScratch {
        RowScratch {
            z1: vec![0.0; self.hidden],
            z2: vec![0.0; self.hidden],
            d1: vec![0.0; self.hidden],
            d2: vec![0.0; self.hidden],
            y: vec![0.0; self.n_out],
        }
    }

    /// Forward pass of one row `x` (`n_in` values): hidden activations into `s.z1`, `s.z2`,
    /// outputs into `s.y`.
    pub fn forward_row(&self, params: &ParamSet, x: &[f32], s: &mut RowScratch) {
        let (h, f) = (self.hidden, self.n_in);
        let (w1, w2, w3) = (
            &params.get(self.w[0]).data,
            &params.get(self.w[1]).data,
            &params.get(self.w[2]).data,
        );
        let (b1, b2, b3) = (
            &params.get(self.b[0]).data,
            &params.get(self.b[1]).data,
            &params.get(self.b[2]).data,
        );
        for j in 0..h {
            let row = &w1[j * f..(j + 1) * f];
            s.z1[j] = (b1[j] + row.iter().zip(x).map(|(a, b)| a * b).sum::<f32>()).max(0.0);
        }
        for j in 0..h {
            let row = &w2[j * h..(j + 1) * h];
            s.z2[j] = (b2[j] + row.iter().zip(&s.z1).map(|(a, b)| a * b).sum::<f32>()).max(0.0);
        }
        for j in 0..self.n_out {
            let row = &w3[j * h..(j + 1) * h];
            s.y[j] = b3[j] + row.iter().zip(&s.z2).map(|(a, b)| a * b).sum::<f32>();
        }
    }

    /// Adds the gradients of one row into `g` (aligned with `params`' entries), given the
    /// row's input `x`, its [`forward_row`](Self::forward_row) activations in `s` and the
    /// loss gradient `dy` with respect to the outputs.
    pub fn backward_row(
        &self,
        params: &ParamSet,
        x: &[f32],
        dy: &[f32],
        s: &mut RowScratch,
        g: &mut [Vec<f32>],
    ) {
        let (h, f) = (self.hidden, self.n_in);
        let w2 = &params.get(self.w[1]).data;
        let w3 = &params.get(self.w[2]).data;
        // fc3
        s.d2.iter_mut().for_each(|v| *v = 0.0);
        for (j, &dj) in dy.iter().enumerate() {
            let row = &w3[j * h..(j + 1) * h];
            let grow = &mut g[self.w[2]][j * h..(j + 1) * h];
            for k in 0..h {
                grow[k] += dj * s.z2[k];
                s.d2[k] += dj * row[k];
            }
            g[self.b[2]][j] += dj;
        }
        for k in 0..h {
            if s.z2[k] <= 0.0 {
                s.d2[k] = 0.0;
            }
        }
        // fc2
        s.d1.iter_mut().for_each(|v| *v = 0.0);
        for j in 0..h {
            let dj = s.d2[j];
            if dj == 0.0 {
                continue;
            }
            let row = &w2[j * h..(j + 1) * h];
            let grow = &mut g[self.w[1]][j * h..(j + 1) * h];
            for k in 0..h {
                grow[k] += dj * s.z1[k];
                s.d1[k] += dj * row[k];
            }
            g[self.b[1]][j] += dj;
        }
        // fc1
        for j in 0..h {
            let dj = if s.z1[j] > 0.0 { s.d1[j] } else { 0.0 };
            if dj == 0.0 {
                continue;
            }
            let grow = &mut g[self.w[0]][j * f..(j + 1) * f];
            for k in 0..f {
                grow[k] += dj * x[k];
            }
            g[self.b[0]][j] += dj;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The hand-written backward pass matches central finite differences of a scalar loss
    /// (L = Σ_j c_j · y_j) for every parameter of a small net.
    #[test]
    fn backward_matches_finite_differences() {
        let mut params = ParamSet::new();
        let mut rng = Rng::new(4);
        let net = StepMlp::add(&mut params, 0, 5, 6, 3, &mut rng).unwrap();
        // A larger output layer than the init's, so every path carries gradient.
        for v in &mut params.get_mut(net.w[2]).data {
            *v = rng.range(-0.5, 0.5) as f32;
        }
        let x = [0.3f32, -0.7, 0.2, 0.9, -0.1];
        let c = [0.5f32, -1.0, 0.25];
        let loss = |p: &ParamSet| -> f64 {
            let mut s = net.scratch();
            net.forward_row(p, &x, &mut s);
            s.y.iter().zip(&c).map(|(y, c)| (y * c) as f64).sum()
        };
        let mut g: Vec<Vec<f32>> = params
            .entries()
            .iter()
            .map(|e| vec![0.0; e.value.data.len()])
            .collect();
        let mut s = net.scratch();
        net.forward_row(&params, &x, &mut s);
        net.backward_row(&params, &x, &c, &mut s, &mut g);
        let mut checked = 0;
        for id in 0..params.entries().len() {
            for i in 0..params.get(id).data.len() {
                let mut p = params.clone();
                let e = 1e-3;
                p.get_mut(id).data[i] += e;
                let up = loss(&p);
                p.get_mut(id).data[i] -= 2.0 * e;
                let down = loss(&p);
                let fd = (up - down) / (2.0 * e as f64);
                assert!(
                    (fd - g[id][i] as f64).abs() < 2e-3,
                    "param {id}[{i}]: analytic {} vs numeric {fd}",
                    g[id][i]
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 5 * 6 + 6 + 6 * 6 + 6 + 6 * 3 + 3);
    }
}
