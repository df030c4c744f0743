//! Runs gpcd's methods (any registry name, e.g. the classical baselines) on a list of .xyz
//! inputs in the peers' layout — OUT/<method>/<input file name> plus OUT/<method>/timings.tsv
//! — so `benches/peers/score.py`, `reconstruct.py` and `gpcd eval` score ours and the peers'
//! outputs alike. Optionally writes comparison strips (noisy / GT / each method) as PNG.
//!
//! ```text
//! cargo bench --no-default-features --bench classical_peers -- \
//!     --out DIR [--methods bilateral,jet,resample] [--figures FIGDIR [--gt-dir GT] [--panel PX]] IN.xyz ...
//! ```
//! `--figures` writes `seconds-per-cloud.png` (a time histogram per method) and, with
//! `--gt-dir`, one comparison strip per input whose GT (same file name) exists.
//! A method may carry parameters: `jet:k=30,degree=2,bilateral` (the registry's
//! `name[:key=value,...]` list syntax; `;` also separates methods). Seconds per cloud are the engine's
//! wall time (file I/O excluded), on the current rayon pool (`RAYON_NUM_THREADS`).

use gpcd::denoise::{Engine, EngineConfig};
use gpcd::geometry::PointCloud;
use gpcd::model::registry::{self, MethodSpec};
use gpcd::render::figure::{Panel, StripOptions, comparison_strip};
use gpcd::render::plot::{HistogramOptions, histogram_stack};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The output folder name of a method: its name plus `_key-value` per parameter.
fn label(spec: &MethodSpec) -> String {
    let mut l = spec.name.clone();
    if let Some(stem) = spec.weights.as_ref().and_then(|w| w.file_stem()) {
        l.push_str(&format!("_w-{}", stem.to_string_lossy()));
    }
    for (k, v) in &spec.params {
        l.push_str(&format!("_{}", MethodSpec::param_label(k, v)));
    }
    l
}

fn main() -> anyhow::Result<()> {
    let mut out: Option<PathBuf> = None;
    let mut methods = "bilateral,jet,resample".to_string();
    let mut gt_dir: Option<PathBuf> = None;
    let mut figures: Option<PathBuf> = None;
    let mut panel: u32 = 320;
    let mut inputs: Vec<PathBuf> = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |what: &str| {
            args.next()
                .ok_or_else(|| anyhow::anyhow!("{what} needs a value"))
        };
        match a.as_str() {
            "--bench" => {}
            "--out" => out = Some(value("--out")?.into()),
            "--methods" => methods = value("--methods")?,
            "--gt-dir" => gt_dir = Some(value("--gt-dir")?.into()),
            "--figures" => figures = Some(value("--figures")?.into()),
            "--panel" => panel = value("--panel")?.parse()?,
            _ if a.starts_with("--") => anyhow::bail!("unknown option {a}"),
            _ => inputs.push(a.into()),
        }
    }
    let out = out.ok_or_else(|| anyhow::anyhow!("--out DIR is required"))?;
    if inputs.is_empty() {
        anyhow::bail!("no input .xyz files given");
    }
    // `;` separates methods as well as `,` (kept for older command lines).
    let methods: Vec<(String, MethodSpec)> = methods
        .split(';')
        .filter(|g| !g.trim().is_empty())
        .map(MethodSpec::parse_list)
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .flatten()
        .map(|spec| (label(&spec), spec))
        .collect();
    let clouds: Vec<(String, PointCloud)> = inputs
        .iter()
        .map(|p| -> anyhow::Result<_> {
            let name = p
                .file_name()
                .and_then(|n| n.to_str())
                .ok_or_else(|| anyhow::anyhow!("bad input name {}", p.display()))?
                .to_string();
            Ok((name, gpcd::io::read_cloud(p)?))
        })
        .collect::<anyhow::Result<_>>()?;
    let mut outputs: Vec<Vec<PointCloud>> = Vec::new();
    let mut seconds: Vec<Vec<f64>> = Vec::new();
    for (label, spec) in &methods {
        let d = registry::build(spec)?;
        let dir = out.join(label);
        std::fs::create_dir_all(&dir)?;
        let mut tsv = String::from("file\tseconds\tn_in\tn_out\tnote\n");
        let mut outs = Vec::new();
        let mut secs_all = Vec::new();
        for (name, cloud) in &clouds {
            let res = Engine::run(d.as_ref(), &cloud.xyz, &EngineConfig::default())?;
            let secs = res.report.elapsed.as_secs_f64();
            secs_all.push(secs * 1e3);
            let o = PointCloud::new(res.points);
            gpcd::io::write_cloud(&dir.join(name), &o)?;
            tsv.push_str(&format!(
                "{name}\t{secs:.4}\t{}\t{}\t\n",
                cloud.len(),
                o.len()
            ));
            println!("{label:18} {name:28} {:7} points {secs:8.3} s", cloud.len());
            outs.push(o);
        }
        std::fs::File::create(dir.join("timings.tsv"))?.write_all(tsv.as_bytes())?;
        outputs.push(outs);
        seconds.push(secs_all);
    }
    if let Some(fig) = &figures {
        // Per-method time-per-cloud histograms, stacked in one PNG.
        std::fs::create_dir_all(fig)?;
        let series: Vec<(String, Vec<f64>)> = methods
            .iter()
            .zip(&seconds)
            .map(|((label, _), v)| (label.clone(), v.clone()))
            .collect();
        let opt = HistogramOptions {
            width: 480,
            height: 200,
            bins: 20,
            title: "time per cloud".into(),
            x_label: "ms".into(),
            mark_percentiles: true,
        };
        let png = fig.join("seconds-per-cloud.png");
        histogram_stack(&series, &opt)?.write_png(&png)?;
        println!("figure {}", png.display());
    }
    if let (Some(fig), Some(gt_dir)) = (figures, gt_dir) {
        for (ci, (name, noisy)) in clouds.iter().enumerate() {
            let gt_path = gt_dir.join(name);
            if !Path::new(&gt_path).exists() {
                continue;
            }
            let gt = gpcd::io::read_cloud(&gt_path)?;
            let mut panels = vec![
                Panel {
                    title: "noisy".into(),
                    points: &noisy.xyz,
                },
                Panel {
                    title: "GT".into(),
                    points: &gt.xyz,
                },
            ];
            for (mi, (label, _)) in methods.iter().enumerate() {
                panels.push(Panel {
                    title: label.clone(),
                    points: &outputs[mi][ci].xyz,
                });
            }
            let opt = StripOptions {
                caption: Some(name.trim_end_matches(".xyz").to_string()),
                panel_width: panel,
                panel_height: panel,
                ..StripOptions::default()
            };
            let png = fig.join(format!("{}.png", name.trim_end_matches(".xyz")));
            comparison_strip(&gt.xyz, &panels, &opt)?.write_png(&png)?;
            println!("figure {}", png.display());
        }
    }
    Ok(())
}
