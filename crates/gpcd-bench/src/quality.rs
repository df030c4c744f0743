//! `gpcd bench-quality`: denoising quality on the PU-Net test set in the score-denoise layout,
//! printed like the papers' tables (CD and P2M ×10⁴, uniformity ×10³, seconds per cloud).
//!
//! Layout under `--data DIR` (the public `PointCloudDenoise-data` repository):
//! - noisy inputs `DIR/examples/PUNet_{res}_poisson_{noise}/{shape}.xyz`,
//! - ground truth `DIR/PUNet/pointclouds/test/{res}_poisson/{shape}.xyz`,
//! - meshes `DIR/PUNet/meshes/test/{shape}.off`.
//!
//! Every registry method works (learned ones with the paper or the point-preserving protocol,
//! classical ones through the engine). Metrics come from [`gpcd_core::metrics::evaluate`] (the
//! papers' convention: everything normalised with the GT's unit-sphere transform, P2M with
//! the mesh's). Outputs can be saved (`out`) and reused (`resume`), which makes long sweeps
//! resumable: a cloud whose output and timing sidecar exist is evaluated, not recomputed —
//! unless the sidecar records a digest of other weights ([`inputs_digest`]).

use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{Point3, PointCloud};
use gpcd_core::metrics::{EvalReport, UniformityConfig};
use gpcd_core::noise::NoiseKind;
use gpcd_core::noise::synthesize_input;
use gpcd_denoise::StepControl;
use gpcd_model::protocol::{Progress, Protocol};
use gpcd_model::registry::{self, MethodSpec};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What to run.
#[derive(Clone, Debug)]
pub struct QualityConfig {
    /// Root of the score-denoise data layout.
    pub data: PathBuf,
    /// Methods (name, weights, parameters).
    pub methods: Vec<MethodSpec>,
    /// Point counts (10000, 50000).
    pub resolutions: Vec<u32>,
    /// Noise levels as written in the folder names ("0.01", "0.02", "0.03").
    pub noises: Vec<String>,
    /// Restrict to these shapes (file stems); all when `None`.
    pub shapes: Option<Vec<String>>,
    /// Protocol for learned methods.
    pub protocol: Protocol,
    /// Whole-procedure iterations; `None` = the published choice under the paper protocol (2
    /// for Score-based methods at σ ≥ 2.5 %, else 1) and 1 under the point-preserving one
    /// (there a second pass clumps points, which the paper's FPS merge would have thinned
    /// out: camel at 3 %, CD 4.68 with two passes vs 4.39 with one).
    pub iterations: Option<u32>,
    /// Save outputs (`{out}/{tag}_{res}_{noise}/{shape}.xyz` + `.json` timing sidecar).
    pub out: Option<PathBuf>,
    /// Reuse saved outputs instead of recomputing them.
    pub resume: bool,
    /// `None`: the published noisy inputs (`examples/`, Gaussian). `Some(kind)`: inputs made
    /// here from the GT clouds with [`gpcd_core::noise`] (level = fraction of the GT's unit-sphere
    /// radius, seed fixed per shape and level, so every method sees the same inputs); the
    /// noise column is then labelled `{kind}-{level}`.
    pub synthesize: Option<NoiseKind>,
    /// Write comparison figures (PNG) there: one strip per shape and level, one histogram of
    /// seconds per cloud per method. See [`write_strip`], [`write_seconds_histogram`].
    pub figures: Option<FigureOptions>,
}

impl QualityConfig {
    /// The papers' table on `data` for `methods`: 10K points, 1/2/3 % Gaussian, all shapes,
    /// the paper protocol with its published iterations; nothing saved, no figures.
    pub fn new(data: PathBuf, methods: Vec<MethodSpec>) -> Self {
        QualityConfig {
            data,
            methods,
            resolutions: vec![10_000],
            noises: ["0.01", "0.02", "0.03"].map(String::from).to_vec(),
            shapes: None,
            protocol: Protocol::Paper,
            iterations: None,
            out: None,
            resume: false,
            synthesize: None,
            figures: None,
        }
    }
}

/// Where and how big the `--figures` PNGs are.
#[derive(Clone, Debug)]
pub struct FigureOptions {
    /// Output folder (created).
    pub dir: PathBuf,
    /// Width and height of each strip panel in pixels.
    pub panel: u32,
}

/// One evaluated cloud.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CloudResult {
    pub method: String,
    pub tag: String,
    pub resolution: u32,
    pub noise: String,
    pub shape: String,
    /// Wall time of the denoising run (seconds).
    pub seconds: f64,
    /// Raw metrics (unscaled).
    pub eval: EvalReport,
}

/// Mean over shapes of one (method, resolution, noise) cell.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RowSummary {
    pub method: String,
    pub tag: String,
    pub resolution: u32,
    pub noise: String,
    pub shapes: usize,
    /// Mean CD ×10⁴.
    pub cd_e4: f64,
    /// Mean P2M ×10⁴.
    pub p2m_e4: f64,
    /// Mean uniformity ×10³.
    pub uni_e3: f64,
    /// Mean seconds per cloud.
    pub seconds: f64,
    /// The paper's CD ×10⁴ for this cell, when published.
    pub paper_cd_e4: Option<f64>,
}

/// The published CD ×10⁴ (GPCD++ paper tables, PU-Net, Gaussian noise) of a method.
pub fn paper_cd(method: &str, resolution: u32, noise: &str) -> Option<f64> {
    if let Some((kind, level)) = noise.split_once('-') {
        return paper_cd_other_noise(method, resolution, kind, level);
    }
    let col = match noise {
        "0.01" => 0,
        "0.02" => 1,
        "0.03" => 2,
        _ => return None,
    };
    let row: [f64; 3] = match (method, resolution) {
        ("bilateral", 10_000) => [3.646, 5.007, 6.998],
        ("jet", 10_000) => [2.712, 4.155, 6.262],
        ("score", 10_000) => [2.521, 3.686, 4.708],
        ("psr", 10_000) => [2.353, 3.350, 4.075],
        ("gpcd-score", 10_000) => [2.312, 3.215, 4.119],
        ("gpcd-psr", 10_000) => [1.881, 2.728, 3.433],
        ("score", 50_000) => [0.716, 1.288, 1.928],
        ("psr", 50_000) => [0.649, 0.997, 1.344],
        ("gpcd-score", 50_000) => [0.639, 1.124, 1.910],
        ("gpcd-psr", 50_000) => [0.505, 0.852, 1.198],
        _ => return None,
    };
    Some(row[col])
}

/// The published CD ×10⁴ of PSR and GPCD++(PSR) under the other noise models (10K points).
fn paper_cd_other_noise(method: &str, resolution: u32, kind: &str, level: &str) -> Option<f64> {
    let col = match level {
        "0.01" => 0,
        "0.02" => 1,
        "0.03" => 2,
        _ => return None,
    };
    if resolution != 10_000 {
        return None;
    }
    let row: [f64; 3] = match (method, kind) {
        ("gpcd-psr", "laplace") => [2.218, 3.152, 4.514],
        ("psr", "laplace") => [2.663, 3.790, 5.110],
        ("gpcd-psr", "discrete") => [0.765, 1.645, 2.081],
        ("psr", "discrete") => [1.021, 1.921, 2.274],
        ("gpcd-psr", "anisotropic") => [1.846, 2.711, 3.524],
        ("psr", "anisotropic") => [2.305, 3.345, 4.152],
        ("gpcd-psr", "unidirectional") => [1.019, 1.855, 2.451],
        ("psr", "unidirectional") => [1.256, 2.196, 2.862],
        ("gpcd-psr", "uniform") => [0.762, 1.800, 2.302],
        ("psr", "uniform") => [1.056, 2.348, 2.916],
        _ => return None,
    };
    Some(row[col])
}

/// Whether `method` repeats the whole procedure at high noise in its published protocol.
fn doubles_at_high_noise(method: &str) -> bool {
    matches!(method, "score" | "gpcd-score")
}

/// The folder tag of a method run: `{name}_{protocol}` plus non-default parameters.
pub fn tag(spec: &MethodSpec, protocol: Protocol) -> String {
    let mut t = format!(
        "{}_{}",
        spec.name,
        match protocol {
            Protocol::Paper => "paper",
            Protocol::Preserve => "preserve",
        }
    );
    if let Some(stem) = spec.weights.as_ref().and_then(|w| w.file_stem()) {
        t.push_str(&format!("_w-{}", stem.to_string_lossy()));
    }
    for (k, v) in &spec.params {
        match k.as_str() {
            "iterations" => {}
            "precision" if v == "f32" => {}
            "precision" => t.push_str(&format!("_{v}")),
            _ => t.push_str(&format!("_{}", MethodSpec::param_label(k, v))),
        }
    }
    t
}

fn io_err(p: &Path, e: std::io::Error) -> Error {
    Error::io(p, e)
}

/// Shapes (file stems) of one noisy-input folder, sorted.
pub fn list_shapes(dir: &Path) -> Result<Vec<String>> {
    let mut v: Vec<String> = gpcd_core::io::files_with_extension(dir, &["xyz"])?
        .iter()
        .filter_map(|p| p.file_stem().and_then(|s| s.to_str()).map(str::to_string))
        .collect();
    v.sort();
    Ok(v)
}

/// Digest (FNV-1a 64, hex) of the files a method spec names — its weights and any
/// path-valued parameter such as `backbone_weights` — or `None` when it names none. Saved
/// outputs are keyed by folder tags that only carry file *stems*, so `resume` compares this
/// digest with the one in the timing sidecar and recomputes when the weights changed under
/// the same file name.
pub fn inputs_digest(spec: &MethodSpec) -> Result<Option<String>> {
    let mut files: Vec<&Path> = spec.weights.iter().map(PathBuf::as_path).collect();
    files.extend(
        spec.params
            .iter()
            .filter_map(|(_, v)| MethodSpec::path_param(v))
            .filter(|p| p.is_file()),
    );
    if files.is_empty() {
        return Ok(None);
    }
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for f in files {
        for b in std::fs::read(f).map_err(|e| io_err(f, e))? {
            h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    Ok(Some(format!("{h:016x}")))
}

/// Seconds recorded in a timing sidecar if its output may be reused for inputs of `digest`:
/// the sidecar names the same digest, or (written before digests were recorded) none.
fn reusable_seconds(path: &Path, digest: Option<&str>) -> Option<f64> {
    let text = std::fs::read_to_string(path).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let recorded = v.get("inputs").and_then(|d| d.as_str());
    if recorded.is_some_and(|r| Some(r) != digest) {
        tracing::warn!(sidecar = %path.display(), "weights changed since this output was saved; recomputing");
        return None;
    }
    v.get("seconds")?.as_f64()
}

/// The noisy input of one shape: the published file, or made from the GT (`synthesize`).
fn noisy_input(
    cfg: &QualityConfig,
    indir: &Path,
    gt_path: &Path,
    shape: &str,
    noise: &str,
) -> Result<PointCloud> {
    let noisy = match cfg.synthesize {
        None => gpcd_core::io::read_cloud(&indir.join(format!("{shape}.xyz")))?,
        Some(kind) => {
            let gt = gpcd_core::io::read_cloud(gt_path)?;
            PointCloud::new(synthesize_input(&gt.xyz, shape, kind, noise)?)
        }
    };
    noisy.check_finite_nonempty(shape)?;
    Ok(noisy)
}

/// Panel titles of the methods: their names, or their tags where two share a name.
fn panel_titles(cfg: &QualityConfig) -> Vec<String> {
    cfg.methods
        .iter()
        .map(|m| {
            if cfg.methods.iter().filter(|o| o.name == m.name).count() > 1 {
                tag(m, cfg.protocol)
            } else {
                m.name.clone()
            }
        })
        .collect()
}

/// Runs the benchmark; `on_cloud` sees every result as it is produced (for live printing).
pub fn run(
    cfg: &QualityConfig,
    mut on_cloud: impl FnMut(&CloudResult),
) -> Result<Vec<CloudResult>> {
    if !cfg.data.join("PUNet").is_dir() || !cfg.data.join("examples").is_dir() {
        return Err(Error::invalid(
            "--data",
            format!(
                "{} does not look like the score-denoise layout (PUNet/, examples/)",
                cfg.data.display()
            ),
        ));
    }
    // Fail before the sweep, not hours into it, on an unknown method, a bad parameter or a
    // missing weights file.
    for spec in &cfg.methods {
        registry::build_cloud(spec, cfg.protocol)?;
    }
    let uni = UniformityConfig::default();
    let titles = panel_titles(cfg);
    let mut results = Vec::new();
    for &res in &cfg.resolutions {
        for noise in &cfg.noises {
            let indir = cfg
                .data
                .join(format!("examples/PUNet_{res}_poisson_{noise}"));
            let gt_dir = cfg
                .data
                .join(format!("PUNet/pointclouds/test/{res}_poisson"));
            let label = match cfg.synthesize {
                None => noise.clone(),
                Some(kind) => format!("{}-{noise}", kind.name()),
            };
            let mut shapes = list_shapes(if cfg.synthesize.is_some() {
                &gt_dir
            } else {
                &indir
            })?;
            if let Some(only) = &cfg.shapes {
                shapes.retain(|s| only.contains(s));
            }
            // Outputs kept for the figures: per shape, (panel title, points) per method.
            let mut kept: Vec<Vec<(String, Vec<Point3>)>> = vec![Vec::new(); shapes.len()];
            for (mi, base) in cfg.methods.iter().enumerate() {
                let mut spec = base.clone();
                let iters = cfg.iterations.unwrap_or(
                    if cfg.protocol == Protocol::Paper
                        && doubles_at_high_noise(&spec.name)
                        && cfg.synthesize.is_none()
                        && noise.parse::<f64>().unwrap_or(0.0) >= 0.025
                    {
                        2
                    } else {
                        1
                    },
                );
                if doubles_at_high_noise(&spec.name) || cfg.iterations.is_some() {
                    spec.params.push(("iterations".into(), iters.to_string()));
                }
                let tag = tag(&spec, cfg.protocol);
                let save_dir = cfg
                    .out
                    .as_ref()
                    .map(|o| o.join(format!("{tag}_{res}_{label}")));
                if let Some(d) = &save_dir {
                    std::fs::create_dir_all(d).map_err(|e| io_err(d, e))?;
                }
                let digest = if cfg.out.is_some() {
                    inputs_digest(&spec)?
                } else {
                    None
                };
                let mut method = None;
                for (si, shape) in shapes.iter().enumerate() {
                    let _s = tracing::info_span!("cloud", method = %tag, res, noise = %noise, shape = %shape).entered();
                    let gt_path = gt_dir.join(format!("{shape}.xyz"));
                    let mesh_path = cfg.data.join(format!("PUNet/meshes/test/{shape}.off"));
                    let saved = save_dir.as_ref().map(|d| {
                        (
                            d.join(format!("{shape}.xyz")),
                            d.join(format!("{shape}.json")),
                        )
                    });
                    let reused = saved
                        .as_ref()
                        .filter(|(x, _)| cfg.resume && x.is_file())
                        .and_then(|(x, j)| {
                            reusable_seconds(j, digest.as_deref()).map(|secs| (x, secs))
                        });
                    let (pred, seconds): (Vec<Point3>, f64) = if let Some((x, secs)) = reused {
                        (gpcd_core::io::read_cloud(x)?.xyz, secs)
                    } else {
                        let noisy = noisy_input(cfg, &indir, &gt_path, shape, noise)?;
                        if method.is_none() {
                            method = Some(registry::build_cloud(&spec, cfg.protocol)?);
                        }
                        let m = method.as_ref().expect("built above");
                        let t = Instant::now();
                        let out =
                            m.run(&noisy.xyz, &StepControl::UNLIMITED, &Progress::default())?;
                        let secs = t.elapsed().as_secs_f64();
                        if let Some((x, j)) = &saved {
                            gpcd_core::io::write_cloud(x, &PointCloud::new(out.points.clone()))?;
                            let side = serde_json::json!({
                                "seconds": secs, "points": out.points.len(),
                                "iterations": iters, "inputs": digest,
                            });
                            gpcd_core::io::atomic::write_atomic(j, |w| {
                                use std::io::Write;
                                writeln!(w, "{side}").map_err(|e| io_err(j, e))
                            })?;
                        }
                        (out.points, secs)
                    };
                    let gt = gpcd_core::io::read_cloud(&gt_path)?;
                    let mesh = gpcd_core::io::read_mesh(&mesh_path)?;
                    let eval = gpcd_core::metrics::evaluate(&pred, &gt.xyz, Some(&mesh), &uni)?;
                    let r = CloudResult {
                        method: spec.name.clone(),
                        tag: tag.clone(),
                        resolution: res,
                        noise: label.clone(),
                        shape: shape.clone(),
                        seconds,
                        eval,
                    };
                    on_cloud(&r);
                    results.push(r);
                    if cfg.figures.is_some() {
                        kept[si].push((titles[mi].clone(), pred));
                    }
                }
            }
            if let Some(fig) = &cfg.figures {
                for (shape, outputs) in shapes.iter().zip(&kept) {
                    let gt_path = gt_dir.join(format!("{shape}.xyz"));
                    let noisy = noisy_input(cfg, &indir, &gt_path, shape, noise)?;
                    let gt = gpcd_core::io::read_cloud(&gt_path)?;
                    let name = format!("{shape}_{res}_{label}");
                    let caption = format!("{shape}, {res} points, noise {label}");
                    write_strip(fig, &name, &caption, &noisy.xyz, &gt.xyz, outputs)?;
                }
            }
        }
    }
    if let Some(fig) = &cfg.figures {
        write_seconds_histogram(fig, &results)?;
    }
    Ok(results)
}

/// Writes `{dir}/{name}.png`: a comparison strip noisy / GT / each method's output (in the
/// order given), framed on the GT and coloured by the distance to the nearest GT point on
/// the noisy input's scale (0 to its 99th percentile, cloud units), with `caption` above.
/// Each panel is `opt.panel` pixels square. Returns the path.
pub fn write_strip(
    opt: &FigureOptions,
    name: &str,
    caption: &str,
    noisy: &[Point3],
    gt: &[Point3],
    outputs: &[(String, Vec<Point3>)],
) -> Result<PathBuf> {
    use gpcd_core::render::figure::{Panel, StripOptions, comparison_strip};
    let _s = tracing::info_span!("figure", name).entered();
    let mut panels = vec![
        Panel {
            title: "noisy".into(),
            points: noisy,
        },
        Panel {
            title: "GT".into(),
            points: gt,
        },
    ];
    panels.extend(outputs.iter().map(|(t, p)| Panel {
        title: t.clone(),
        points: p,
    }));
    let so = StripOptions {
        panel_width: opt.panel,
        panel_height: opt.panel,
        caption: Some(caption.to_string()),
        ..StripOptions::default()
    };
    std::fs::create_dir_all(&opt.dir).map_err(|e| io_err(&opt.dir, e))?;
    let png = opt.dir.join(format!("{name}.png"));
    comparison_strip(gt, &panels, &so)?.write_png(&png)?;
    Ok(png)
}

/// Writes `{dir}/seconds-per-cloud.png`: one histogram of seconds per cloud per method run
/// (tag), over every resolution and level in `results`, in first-seen order. Returns the path.
pub fn write_seconds_histogram(opt: &FigureOptions, results: &[CloudResult]) -> Result<PathBuf> {
    use gpcd_core::render::plot::{HistogramOptions, histogram_stack};
    let mut series: Vec<(String, Vec<f64>)> = Vec::new();
    for r in results {
        match series.iter_mut().find(|(t, _)| *t == r.tag) {
            Some((_, v)) => v.push(r.seconds),
            None => series.push((r.tag.clone(), vec![r.seconds])),
        }
    }
    let ho = HistogramOptions {
        width: 480,
        height: 200,
        bins: 20,
        title: "seconds per cloud".into(),
        x_label: "s".into(),
        mark_percentiles: true,
    };
    std::fs::create_dir_all(&opt.dir).map_err(|e| io_err(&opt.dir, e))?;
    let png = opt.dir.join("seconds-per-cloud.png");
    histogram_stack(&series, &ho)?.write_png(&png)?;
    Ok(png)
}

/// Means per (tag, resolution, noise), in first-seen order.
pub fn summarize(results: &[CloudResult]) -> Vec<RowSummary> {
    let mut rows: Vec<RowSummary> = Vec::new();
    for r in results {
        let idx = rows
            .iter()
            .position(|s| s.tag == r.tag && s.resolution == r.resolution && s.noise == r.noise);
        let s = match idx {
            Some(i) => &mut rows[i],
            None => {
                rows.push(RowSummary {
                    method: r.method.clone(),
                    tag: r.tag.clone(),
                    resolution: r.resolution,
                    noise: r.noise.clone(),
                    shapes: 0,
                    cd_e4: 0.0,
                    p2m_e4: 0.0,
                    uni_e3: 0.0,
                    seconds: 0.0,
                    paper_cd_e4: paper_cd(&r.method, r.resolution, &r.noise),
                });
                rows.last_mut().expect("just pushed")
            }
        };
        s.shapes += 1;
        s.cd_e4 += r.eval.cd * 1e4;
        s.p2m_e4 += r.eval.p2m.unwrap_or(f64::NAN) * 1e4;
        s.uni_e3 += r.eval.uni * 1e3;
        s.seconds += r.seconds;
    }
    for s in &mut rows {
        let n = s.shapes.max(1) as f64;
        s.cd_e4 /= n;
        s.p2m_e4 /= n;
        s.uni_e3 /= n;
        s.seconds /= n;
    }
    rows
}

/// The paper-style table: one line per method run, one column group per noise level.
/// `dataset` names the data in each heading (`PU-Net`, `validation shapes`).
pub fn table(rows: &[RowSummary], dataset: &str) -> String {
    let mut out = String::new();
    let mut res: Vec<u32> = rows.iter().map(|r| r.resolution).collect();
    res.dedup();
    res.sort_unstable();
    res.dedup();
    for r in res {
        let cells: Vec<&RowSummary> = rows.iter().filter(|x| x.resolution == r).collect();
        let mut noises: Vec<String> = Vec::new();
        let mut tags: Vec<String> = Vec::new();
        for c in &cells {
            if !noises.contains(&c.noise) {
                noises.push(c.noise.clone());
            }
            if !tags.contains(&c.tag) {
                tags.push(c.tag.clone());
            }
        }
        out.push_str(&format!(
            "{dataset} {r} points (CD, P2M x1e4; Uni x1e3; s = seconds per cloud; paper = published CD)\n"
        ));
        let mut head = format!("{:<24}", "method");
        for nz in &noises {
            let pct = nz
                .parse::<f64>()
                .map(|v| format!("{}%", v * 100.0))
                .unwrap_or(nz.clone());
            head.push_str(&format!(
                " | {:<37}",
                format!("{pct}: CD  P2M  Uni  s  (paper CD)")
            ));
        }
        out.push_str(&head);
        out.push('\n');
        for t in &tags {
            let mut line = format!("{t:<24}");
            for nz in &noises {
                match cells.iter().find(|c| &c.tag == t && &c.noise == nz) {
                    Some(c) => {
                        let paper = c
                            .paper_cd_e4
                            .map(|p| format!("({p:.3}, {:+.1}%)", (c.cd_e4 / p - 1.0) * 100.0))
                            .unwrap_or_default();
                        line.push_str(&format!(
                            " | {:.3} {:.3} {:.3} {:5.1} {paper:<14}",
                            c.cd_e4, c.p2m_e4, c.uni_e3, c.seconds
                        ));
                    }
                    None => line.push_str(&format!(" | {:<37}", "-")),
                }
            }
            out.push_str(&line);
            out.push('\n');
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(tag: &str, noise: &str, cd: f64, secs: f64) -> CloudResult {
        CloudResult {
            method: "score".into(),
            tag: tag.into(),
            resolution: 10_000,
            noise: noise.into(),
            shape: "s".into(),
            seconds: secs,
            eval: EvalReport {
                cd,
                p2m: Some(cd / 2.0),
                uni: cd * 10.0,
                hausdorff: 0.0,
                n_pred: 1,
                n_gt: 1,
                uni_skipped: 0,
            },
        }
    }

    #[test]
    fn summary_means_and_table_layout() {
        let rs = vec![
            result("score_paper", "0.01", 2e-4, 1.0),
            result("score_paper", "0.01", 4e-4, 3.0),
            result("score_paper", "0.02", 5e-4, 2.0),
        ];
        let rows = summarize(&rs);
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].shapes, 2);
        assert!((rows[0].cd_e4 - 3.0).abs() < 1e-12);
        assert!((rows[0].p2m_e4 - 1.5).abs() < 1e-12);
        assert!((rows[0].uni_e3 - 3.0).abs() < 1e-12);
        assert!((rows[0].seconds - 2.0).abs() < 1e-12);
        assert_eq!(rows[0].paper_cd_e4, Some(2.521));
        let t = table(&rows, "PU-Net");
        assert!(t.contains("score_paper"), "{t}");
        assert!(t.contains("3.000 1.500 3.000"), "{t}");
        assert!(t.contains("(2.521, +19.0%)"), "{t}");
    }

    #[test]
    fn tags_name_non_default_parameters() {
        let mut s = MethodSpec::named("psr");
        assert_eq!(tag(&s, Protocol::Paper), "psr_paper");
        s.params.push(("precision".into(), "bf16".into()));
        s.params.push(("iterations".into(), "2".into()));
        s.params.push(("tile".into(), "4000".into()));
        assert_eq!(tag(&s, Protocol::Preserve), "psr_preserve_bf16_tile-4000");
    }

    #[test]
    fn resume_reuses_outputs_only_for_the_same_weights() {
        let dir = std::env::temp_dir().join(format!("gpcd-digest-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let w = dir.join("psr-x.safetensors");
        let side = dir.join("shape.json");
        std::fs::write(&w, b"first weights").unwrap();
        let spec = MethodSpec::parse(&format!("psr:weights={}", w.display())).unwrap();
        let first = inputs_digest(&spec).unwrap().unwrap();
        std::fs::write(&side, format!(r#"{{"seconds": 2.5, "inputs": "{first}"}}"#)).unwrap();
        assert_eq!(reusable_seconds(&side, Some(&first)), Some(2.5));
        // Same file name, new contents (a retrained model): a new digest, no reuse.
        std::fs::write(&w, b"retrained weights").unwrap();
        let second = inputs_digest(&spec).unwrap().unwrap();
        assert_ne!(first, second);
        assert_eq!(reusable_seconds(&side, Some(&second)), None);
        // A path-valued parameter counts too.
        let b = dir.join("backbone.safetensors");
        std::fs::write(&b, b"backbone").unwrap();
        let mut with_b = spec.clone();
        with_b
            .params
            .push(("backbone_weights".into(), b.display().to_string()));
        assert_ne!(inputs_digest(&with_b).unwrap().unwrap(), second);
        // Sidecars from before digests were recorded stay reusable; methods without files
        // have no digest.
        std::fs::write(&side, r#"{"seconds": 1.0, "points": 10}"#).unwrap();
        assert_eq!(reusable_seconds(&side, Some(&second)), Some(1.0));
        assert_eq!(
            inputs_digest(&MethodSpec::named("bilateral")).unwrap(),
            None
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn wrong_layout_is_a_clear_error() {
        let cfg = QualityConfig::new(
            std::env::temp_dir().join("gpcd-no-such-layout"),
            vec![MethodSpec::named("laplacian")],
        );
        let e = run(&cfg, |_| {}).unwrap_err().to_string();
        assert!(e.contains("score-denoise layout"), "{e}");
    }

    #[test]
    fn synthesized_inputs_are_seeded_per_shape_and_scaled_to_the_gt() {
        let gt: Vec<Point3> = (0..2000)
            .map(|i| {
                let t = i as f32 * 0.01;
                [10.0 * t.cos(), 10.0 * t.sin(), 0.5 * (3.0 * t).sin()]
            })
            .collect();
        let a = synthesize_input(&gt, "camel", NoiseKind::Gaussian, "0.02").unwrap();
        let b = synthesize_input(&gt, "camel", NoiseKind::Gaussian, "0.02").unwrap();
        let c = synthesize_input(&gt, "duck", NoiseKind::Gaussian, "0.02").unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        // Radius ≈ 10, so σ ≈ 0.2 per coordinate.
        let n = (gt.len() * 3) as f64;
        let var: f64 = a
            .iter()
            .zip(&gt)
            .flat_map(|(p, q)| (0..3).map(move |k| ((p[k] - q[k]) as f64).powi(2)))
            .sum::<f64>()
            / n;
        let scale = gpcd_core::geometry::Normalization::unit_sphere(&gt)
            .unwrap()
            .scale;
        let sigma = 0.02 * scale;
        assert!(
            (var.sqrt() / sigma - 1.0).abs() < 0.05,
            "{} vs {sigma}",
            var.sqrt()
        );
        assert!(synthesize_input(&gt, "camel", NoiseKind::Laplace, "x").is_err());
        assert_eq!(paper_cd("psr", 10_000, "laplace-0.02"), Some(3.790));
        assert_eq!(paper_cd("psr", 10_000, "0.02"), Some(3.350));
    }
}
