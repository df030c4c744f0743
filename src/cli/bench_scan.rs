//! `gpcd bench-scan`: quality of every method on held-out simulated LiDAR and depth frames.

use gpcd::bench::scan::{self, ScanRow};
use gpcd::denoise::MethodSpec;
use std::path::PathBuf;

/// Measure methods on held-out replay-data-gen frames (sensor frame, metres, per-point truth).
///
/// Each case is one frame of `scene:sensor` at range noise σ from a held-out seed (< 1000;
/// training uses ≥ 1000). Reported per (sensor, σ, method), averaged over seeds: RMS distance
/// of the output points to the true surface (the scene mesh) and its ratio to the noisy
/// input's and to the reference method's, RMS/mean distance to each point's true position,
/// largest and p99 displacement, and seconds per frame.
///
/// Example: `gpcd bench-scan --sigmas 0.01,0.03 --methods bilateral,gpcd-scan`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Cases as scene:sensor (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "street:vlp16,street:hdl64,objects:kinect,objects:tof"
    )]
    pub cases: Vec<String>,
    /// Range noise levels, metres (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0.01,0.03")]
    pub sigmas: Vec<f64>,
    /// Held-out seeds (comma-separated, each < 1000).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub seeds: Vec<u64>,
    /// Frames of each seed's trajectory (comma-separated indices; the tables use 0).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub frames: Vec<usize>,
    /// Methods as name or name:key=value:… (comma-separated; `gpcd methods` lists them).
    #[arg(long, default_value = "bilateral,gpcd-scan")]
    pub methods: String,
    /// The method the `× ref` column compares against.
    #[arg(long, default_value = "bilateral")]
    pub reference: String,
    /// Present every frame as an unorganised cloud: non-finite points (camera pixels without
    /// a return) removed, no grid declared (gpcd-scan runs its k-NN class).
    #[arg(long)]
    pub unorganised: bool,
    /// Also measure uniformity (GPCD++'s metric, the clean frame's median spacing scaled to
    /// 0.02) and Chamfer distance to the clean frame (slower).
    #[arg(long)]
    pub shape: bool,
    /// Also write every row as JSON lines here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let pairs: Vec<(&str, &str)> = a
        .cases
        .iter()
        .map(|c| {
            c.split_once(':')
                .ok_or_else(|| anyhow::anyhow!("--cases {c:?}: expected scene:sensor"))
        })
        .collect::<anyhow::Result<_>>()?;
    anyhow::ensure!(
        a.sigmas
            .iter()
            .all(|s| s.is_finite() && *s >= 0.0 && *s < 1.0),
        "--sigmas: each in [0, 1) metres"
    );
    let methods = MethodSpec::parse_list(&a.methods)?;
    let cases = scan::cases(&pairs, &a.sigmas, &a.seeds, &a.frames);
    let mut lines = Vec::new();
    let opt = scan::RunOptions {
        unorganised: a.unorganised,
        shape: a.shape,
    };
    let rows: Vec<ScanRow> = scan::run_with(&cases, &methods, opt, |r| {
        eprintln!(
            "{:<32} {:<12} RMS surface {:7.2} mm, true {:7.2} mm, max move {:7.1} mm, {:.3} s, Uni×10³ {:.3}, CD {:.2} mm²",
            r.case,
            r.method,
            r.rms_surface_mm,
            r.rms_true_mm,
            r.max_move_mm,
            r.seconds,
            r.uniformity * 1e3,
            r.chamfer_mm2
        );
        lines.push(serde_json::to_string(r).unwrap_or_default());
    })?;
    if let Some(p) = &a.json {
        gpcd::io::atomic::write_atomic(p, |w| {
            use std::io::Write;
            for l in &lines {
                writeln!(w, "{l}").map_err(|e| gpcd::Error::io(p, e))?;
            }
            Ok(())
        })?;
    }
    println!("{}", scan::markdown(&rows, &a.reference));
    println!("gpcd-scan CPU paths: {}", gpcd::model::scan::cpu_paths());
    Ok(())
}
