//! The average of several trained surface-fit fields as one field (`gpcd train fit-average`).
//!
//! Independently trained runs of `gpcd train fit` differ by a few per cent per cell (seed,
//! data, width), more than the gap one wants to read from a table. Their average is one
//! wider [`FitNet`] of the same format, so nothing at inference changes: step `s` of the
//! result stacks the inputs' first layers, puts their second layers on the diagonal of one
//! block matrix (no weight between two inputs' units) and weights their last layers by
//! `1 / inputs`, so its candidate weights are exactly the mean of the inputs' (and the move,
//! linear in them, the mean move before the bound). Hidden width is the sum of the inputs'.

use gpcd_core::error::{Error, Result};
use gpcd_model::fit::features::N_CANDIDATES;
use gpcd_model::fit::net::FORMAT;
use gpcd_model::params::{ParamSet, TensorFile};
use gpcd_model::weights::WeightFile;
use std::collections::BTreeMap;
use std::path::Path;

/// One input: its step count, hidden width, features per point (62, or 62 more per pooling
/// scale and second hop), pooling as its file writes it (`pool`, absent for run q's one
/// scale and for an unpooled model; `pool_hop2`, `pool_hop3`) and tensors.
struct Input {
    steps: usize,
    hidden: usize,
    features: usize,
    pool: [Option<String>; 3],
    file: TensorFile,
}

fn read_input(path: &Path) -> Result<Input> {
    let w = WeightFile::open(path)?;
    let what = format!("fit weights {}", path.display());
    w.require_format(FORMAT, &what)?;
    let (steps, hidden, features) = (
        w.metadata_number("steps", &what)?,
        w.metadata_number("hidden", &what)?,
        w.metadata_number("features", &what)?,
    );
    Ok(Input {
        steps,
        hidden,
        features,
        pool: ["pool", "pool_hop2", "pool_hop3"].map(|k| w.metadata().get(k).cloned()),
        file: TensorFile::from_weights(w)?,
    })
}

/// Writes to `out` the average of the fields in `inputs` (at least two, all with the same
/// step count). Metadata: the first input's `default_steps`, `averaged_from` (the inputs'
/// paths) and each input's `train_config` as `train_config.{i}`. Returns the hidden width.
pub fn average(inputs: &[&Path], out: &Path) -> Result<usize> {
    if inputs.len() < 2 {
        return Err(Error::invalid(
            "fit-average",
            "needs at least two weight files",
        ));
    }
    let nets: Vec<Input> = inputs
        .iter()
        .map(|p| read_input(p))
        .collect::<Result<_>>()?;
    let steps = nets[0].steps;
    if let Some((p, n)) = inputs.iter().zip(&nets).find(|(_, n)| n.steps != steps) {
        return Err(Error::invalid(
            "fit-average",
            format!(
                "{} has {} steps, {} has {steps}",
                p.display(),
                n.steps,
                inputs[0].display()
            ),
        ));
    }
    let (features, pool) = (nets[0].features, &nets[0].pool);
    if let Some((p, n)) = inputs
        .iter()
        .zip(&nets)
        .find(|(_, n)| n.features != features || &n.pool != pool)
    {
        return Err(Error::invalid(
            "fit-average",
            format!(
                "{} reads {} features per point (pooling {:?}), {} reads {features} (pooling {pool:?})",
                p.display(),
                n.features,
                n.pool,
                inputs[0].display()
            ),
        ));
    }
    let hidden: usize = nets.iter().map(|n| n.hidden).sum();
    let share = 1.0 / nets.len() as f32;
    // Every tensor with the shape its step needs, so a malformed file is an error, not a
    // slice out of range.
    let tensor = |n: &Input, name: &str, shape: &[usize]| -> Result<Vec<f32>> {
        match n.file.get(name) {
            Some((s, v)) if s == shape => Ok(v),
            Some((s, _)) => Err(Error::invalid(
                "fit-average",
                format!("tensor {name} has shape {s:?}, want {shape:?}"),
            )),
            None => Err(Error::invalid(
                "fit-average",
                format!("tensor {name} missing"),
            )),
        }
    };
    let mut params = ParamSet::new();
    for s in 0..steps {
        // fc1: rows (units) stacked; its bias concatenated.
        let (mut w1, mut b1) = (Vec::new(), Vec::new());
        for n in &nets {
            let h = n.hidden;
            w1.extend(tensor(n, &format!("step.{s}.fc1.weight"), &[h, features])?);
            b1.extend(tensor(n, &format!("step.{s}.fc1.bias"), &[h])?);
        }
        params.add(
            &format!("step.{s}.fc1.weight"),
            &[hidden, features],
            w1,
            true,
        )?;
        params.add(&format!("step.{s}.fc1.bias"), &[hidden], b1, true)?;
        // fc2: the inputs' matrices on the diagonal.
        let mut w2 = vec![0f32; hidden * hidden];
        let mut b2 = Vec::new();
        let mut at = 0;
        for n in &nets {
            let h = n.hidden;
            let w = tensor(n, &format!("step.{s}.fc2.weight"), &[h, h])?;
            for (r, row) in w.chunks_exact(h).enumerate() {
                let start = (at + r) * hidden + at;
                w2[start..start + h].copy_from_slice(row);
            }
            b2.extend(tensor(n, &format!("step.{s}.fc2.bias"), &[h])?);
            at += h;
        }
        params.add(&format!("step.{s}.fc2.weight"), &[hidden, hidden], w2, true)?;
        params.add(&format!("step.{s}.fc2.bias"), &[hidden], b2, true)?;
        // fc3: columns side by side, each input's share of the output.
        let mut w3 = vec![0f32; N_CANDIDATES * hidden];
        let mut b3 = vec![0f32; N_CANDIDATES];
        let mut at = 0;
        for n in &nets {
            let h = n.hidden;
            let w = tensor(n, &format!("step.{s}.fc3.weight"), &[N_CANDIDATES, h])?;
            for (o, row) in w.chunks_exact(h).enumerate() {
                for (c, v) in row.iter().enumerate() {
                    w3[o * hidden + at + c] = share * v;
                }
            }
            let b = tensor(n, &format!("step.{s}.fc3.bias"), &[N_CANDIDATES])?;
            for (acc, v) in b3.iter_mut().zip(b) {
                *acc += share * v;
            }
            at += h;
        }
        params.add(
            &format!("step.{s}.fc3.weight"),
            &[N_CANDIDATES, hidden],
            w3,
            true,
        )?;
        params.add(&format!("step.{s}.fc3.bias"), &[N_CANDIDATES], b3, true)?;
    }
    let first = &nets[0].file.metadata;
    let mut meta = BTreeMap::new();
    for k in [
        "format",
        "features",
        "pool",
        "pool_hop2",
        "pool_hop3",
        "candidates",
        "default_steps",
    ] {
        if let Some(v) = first.get(k) {
            meta.insert(k.to_string(), v.clone());
        }
    }
    meta.insert("steps".into(), steps.to_string());
    meta.insert("hidden".into(), hidden.to_string());
    meta.insert("trainer".into(), "gpcd train fit-average".into());
    meta.insert(
        "averaged_from".into(),
        inputs
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(","),
    );
    for (i, n) in nets.iter().enumerate() {
        if let Some(c) = n.file.metadata.get("train_config") {
            meta.insert(format!("train_config.{i}"), c.clone());
        }
    }
    params.save(out, &meta)?;
    Ok(hidden)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_model::fit::features::{N_FEATURES, N_FEATURES_POOLED, pooled_width};
    use gpcd_model::fit::net::FitNet;
    use gpcd_model::kernels::Precision;

    /// A random field of `steps` steps and width `hidden` written to `path`, its metadata
    /// claiming width `claimed`; it reads `features` per point, pooling over `pool` (its
    /// metadata value, if any).
    fn random_field(
        path: &Path,
        (steps, hidden, claimed): (usize, usize, usize),
        (features, pool): (usize, Option<&str>),
        seed: u64,
    ) {
        let mut rng = gpcd_core::util::Rng::new(seed);
        let mut p = ParamSet::new();
        let mut add = |name: String, shape: &[usize]| {
            let n = shape.iter().product();
            let v = (0..n).map(|_| rng.range(-0.5, 0.5) as f32).collect();
            p.add(&name, shape, v, true).unwrap();
        };
        for s in 0..steps {
            add(format!("step.{s}.fc1.weight"), &[hidden, features]);
            add(format!("step.{s}.fc1.bias"), &[hidden]);
            add(format!("step.{s}.fc2.weight"), &[hidden, hidden]);
            add(format!("step.{s}.fc2.bias"), &[hidden]);
            add(format!("step.{s}.fc3.weight"), &[N_CANDIDATES, hidden]);
            add(format!("step.{s}.fc3.bias"), &[N_CANDIDATES]);
        }
        let mut meta = BTreeMap::new();
        for (k, v) in [
            ("format", FORMAT.to_string()),
            ("steps", steps.to_string()),
            ("hidden", claimed.to_string()),
            ("features", features.to_string()),
            ("candidates", N_CANDIDATES.to_string()),
        ] {
            meta.insert(k.to_string(), v);
        }
        if let Some(pool) = pool {
            meta.insert("pool".into(), pool.into());
        }
        p.save(path, &meta).unwrap();
    }

    fn load(path: &Path) -> FitNet {
        FitNet::load(WeightFile::open(path).unwrap()).unwrap()
    }

    #[test]
    fn the_averaged_field_outputs_the_mean_of_its_inputs_candidate_weights() {
        let dir = std::env::temp_dir().join(format!("gpcd-fitavg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (a, b, c, out) = (
            dir.join("a.safetensors"),
            dir.join("b.safetensors"),
            dir.join("c.safetensors"),
            dir.join("avg.safetensors"),
        );
        let lying = dir.join("lying.safetensors");
        random_field(&a, (2, 8, 8), (N_FEATURES, None), 1);
        random_field(&b, (2, 5, 5), (N_FEATURES, None), 2);
        random_field(&c, (3, 8, 8), (N_FEATURES, None), 3);
        random_field(&lying, (2, 5, 9), (N_FEATURES, None), 4);
        // Fields with pooled features average the same way; a pooled and a plain one do not.
        let (p, q, pq) = (
            dir.join("p.safetensors"),
            dir.join("q.safetensors"),
            dir.join("pq.safetensors"),
        );
        random_field(&p, (2, 6, 6), (N_FEATURES_POOLED, None), 5);
        random_field(&q, (2, 4, 4), (N_FEATURES_POOLED, None), 6);
        assert_eq!(average(&[&p, &q], &pq).unwrap(), 10);
        assert!(load(&pq).pooled());
        let mixed = average(&[&a, &p], &dir.join("never.safetensors")).unwrap_err();
        assert!(mixed.to_string().contains("features"), "{mixed}");
        // Two scales each: the same width, but other scales are another input.
        let (w1, w2, w3) = (
            dir.join("w1.safetensors"),
            dir.join("w2.safetensors"),
            dir.join("w3.safetensors"),
        );
        let wide = pooled_width(2);
        random_field(&w1, (2, 4, 4), (wide, Some("16,63")), 7);
        random_field(&w2, (2, 4, 4), (wide, Some("16,63")), 8);
        random_field(&w3, (2, 4, 4), (wide, Some("16,32")), 9);
        assert_eq!(average(&[&w1, &w2], &pq).unwrap(), 8);
        assert_eq!(load(&pq).pool.scales, [16, 63]);
        let scales = average(&[&w1, &w3], &dir.join("never.safetensors")).unwrap_err();
        assert!(scales.to_string().contains("pooling"), "{scales}");
        assert_eq!(average(&[&a, &b], &out).unwrap(), 13);
        let refused = average(&[&a, &c], &dir.join("never.safetensors")).unwrap_err();
        let shape = average(&[&a, &lying], &dir.join("never.safetensors")).unwrap_err();
        assert!(!dir.join("never.safetensors").exists());
        assert!(shape.to_string().contains("shape"), "{shape}");
        let (na, nb, navg) = (load(&a), load(&b), load(&out));
        std::fs::remove_dir_all(&dir).ok();
        assert!(refused.to_string().contains("steps"), "{refused}");
        assert!(average(&[&out], &dir.join("one.safetensors")).is_err());
        let mut rng = gpcd_core::util::Rng::new(9);
        let rows = 37;
        let x: Vec<f32> = (0..rows * N_FEATURES)
            .map(|_| rng.range(-2.0, 2.0) as f32)
            .collect();
        let (mut ya, mut yb, mut y) = (Vec::new(), Vec::new(), Vec::new());
        for s in 0..2 {
            na.forward(s, &x, Precision::F32, &mut ya);
            nb.forward(s, &x, Precision::F32, &mut yb);
            navg.forward(s, &x, Precision::F32, &mut y);
            assert_eq!(y.len(), rows * N_CANDIDATES);
            let worst = y
                .iter()
                .zip(ya.iter().zip(&yb))
                .map(|(v, (p, q))| (v - 0.5 * (p + q)).abs())
                .fold(0f32, f32::max);
            assert!(worst < 1e-4, "step {s}: {worst}");
            // Not trivially equal to either input.
            assert!(y.iter().zip(&ya).any(|(v, p)| (v - p).abs() > 1e-2));
        }
    }
}
