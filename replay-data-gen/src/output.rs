//! A whole simulation run written to a folder:
//!
//! ```text
//! DIR/meta.json            run description: sensor preset, scene objects and materials,
//!                          seed, per-frame seq / stamp / pose / point count, field table
//! DIR/scene.ply            the tagged scene mesh (world frame), for P2M
//! DIR/frame_00000.gpcf …   native gpcd frames (format "native")
//! DIR/pcd/<name>00000.pcd, DIR/pcd/<name>_noisy00000.pcd …   (format "pcd")
//! DIR/scan.las | DIR/scan.laz   every frame in one LAS 1.4 file (formats "las", "laz")
//! ```

use crate::error::{Error, Result};
use crate::frame::FIELDS;
use crate::pose::Pose;
use crate::scene::{Scene, SceneObject};
use crate::sensor::SensorSpec;
use crate::sim::{OutputFrame, Scan, Simulator};
use crate::writers::{LasOutput, native_name, write_native, write_pcd_pair, write_scene_ply};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Output formats of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Formats {
    pub native: bool,
    pub pcd: bool,
    pub las: bool,
    pub laz: bool,
}

impl Formats {
    /// Parses a comma-separated list of `native`, `pcd`, `las`, `laz`.
    pub fn parse(s: &str) -> Result<Formats> {
        let mut f = Formats::default();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            match part {
                "native" => f.native = true,
                "pcd" => f.pcd = true,
                "las" => f.las = true,
                "laz" => f.laz = true,
                other => {
                    return Err(Error::config(
                        "formats",
                        format!("unknown format {other:?} (native, pcd, las, laz)"),
                    ));
                }
            }
        }
        if f == Formats::default() {
            return Err(Error::config("formats", "no output format given"));
        }
        Ok(f)
    }
}

#[derive(Serialize)]
struct FieldDoc {
    name: &'static str,
    offset: u32,
    datatype: &'static str,
}

#[derive(Serialize)]
struct MaterialDoc<'a> {
    index: usize,
    name: &'a str,
    reflectivity: f32,
    mirror: bool,
}

/// Per-frame record of `meta.json`.
#[derive(Clone, Debug, Serialize)]
pub struct FrameMeta {
    pub seq: u64,
    pub stamp_ns: i64,
    /// Native frame file (relative), if written.
    pub file: Option<String>,
    /// Point records (returns for LiDAR, pixels for cameras).
    pub points: usize,
    /// Records with a return.
    pub returns: usize,
    /// Sensor pose in the world frame.
    pub pose: Pose,
}

#[derive(Serialize)]
struct Meta<'a> {
    tool: &'static str,
    version: &'static str,
    scene: &'a str,
    scene_mesh: &'static str,
    triangles: usize,
    seed: u64,
    coordinate_frame: OutputFrame,
    sensor: &'a SensorSpec,
    point_step: u32,
    fields: Vec<FieldDoc>,
    objects: &'a [SceneObject],
    materials: Vec<MaterialDoc<'a>>,
    frames: &'a [FrameMeta],
}

/// Summary of a finished run.
#[derive(Clone, Debug)]
pub struct RunSummary {
    pub frames: Vec<FrameMeta>,
    /// Seconds spent simulating (ray casting + noise), all frames.
    pub simulate_s: f64,
    /// Seconds spent writing files.
    pub write_s: f64,
}

/// Simulates `frames` frames and writes them to `dir` in `formats`. `progress` is called after
/// each frame with the number done.
pub fn run_to_dir(
    sim: &Simulator,
    scene: &Scene,
    frames: usize,
    seed: u64,
    output_frame: OutputFrame,
    formats: Formats,
    dir: &Path,
    mut progress: impl FnMut(usize),
) -> Result<RunSummary> {
    let _span = tracing::info_span!("run", frames, dir = %dir.display()).entered();
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let pcd_dir = dir.join("pcd");
    if formats.pcd {
        std::fs::create_dir_all(&pcd_dir).map_err(|e| Error::io(&pcd_dir, e))?;
    }
    let t = Instant::now();
    write_scene_ply(&dir.join("scene.ply"), scene)?;
    let mut write_s = t.elapsed().as_secs_f64();
    let centre = gpcd_core::geometry::bbox_centre(&scene.mesh.vertices);
    let mut las: Vec<LasOutput> = Vec::new();
    if formats.las {
        las.push(LasOutput::create(&dir.join("scan.las"), centre)?);
    }
    if formats.laz {
        las.push(LasOutput::create(&dir.join("scan.laz"), centre)?);
    }
    let name = &sim.sensor().name;
    let mut metas = Vec::with_capacity(frames);
    let mut simulate_s = 0.0;
    for k in 0..frames {
        let t = Instant::now();
        let scan: Scan = sim.scan(k)?;
        simulate_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let file = if formats.native {
            let n = native_name(k);
            write_native(&dir.join(&n), &scan)?;
            Some(n)
        } else {
            None
        };
        if formats.pcd {
            write_pcd_pair(
                &pcd_dir,
                name,
                k,
                &scan,
                Some(&scene.materials),
                output_frame == OutputFrame::World,
            )?;
        }
        for l in &mut las {
            l.push(&scan, Some(scene))?;
        }
        write_s += t.elapsed().as_secs_f64();
        tracing::debug!(frame = k, points = scan.len(), "frame written");
        metas.push(FrameMeta {
            seq: scan.seq,
            stamp_ns: scan.stamp_ns,
            file,
            points: scan.len(),
            returns: scan.returns(),
            pose: scan.pose,
        });
        progress(k + 1);
    }
    let t = Instant::now();
    for l in las {
        l.finish()?;
    }
    let meta = Meta {
        tool: "replay-data-gen",
        version: env!("CARGO_PKG_VERSION"),
        scene: &scene.name,
        scene_mesh: "scene.ply",
        triangles: scene.triangles(),
        seed,
        coordinate_frame: output_frame,
        sensor: sim.sensor(),
        point_step: crate::frame::POINT_STEP,
        fields: FIELDS
            .iter()
            .map(|&(name, offset, dt)| FieldDoc {
                name,
                offset,
                datatype: datatype_name(dt),
            })
            .collect(),
        objects: &scene.objects,
        materials: scene
            .materials
            .materials
            .iter()
            .enumerate()
            .map(|(index, m)| MaterialDoc {
                index,
                name: &m.name,
                reflectivity: m.reflectivity,
                mirror: m.mirror,
            })
            .collect(),
        frames: &metas,
    };
    let json =
        serde_json::to_vec_pretty(&meta).map_err(|e| Error::config("meta.json", e.to_string()))?;
    let mp = dir.join("meta.json");
    gpcd_core::io::atomic::write_atomic(&mp, |w| {
        std::io::Write::write_all(w, &json).map_err(|e| gpcd_core::Error::io(&mp, e))
    })?;
    write_s += t.elapsed().as_secs_f64();
    Ok(RunSummary {
        frames: metas,
        simulate_s,
        write_s,
    })
}

fn datatype_name(dt: gpcd_core::io::frame::Datatype) -> &'static str {
    use gpcd_core::io::frame::Datatype::*;
    match dt {
        I8 => "int8",
        U8 => "uint8",
        I16 => "int16",
        U16 => "uint16",
        I32 => "int32",
        U32 => "uint32",
        F32 => "float32",
        F64 => "float64",
    }
}

/// The native frame files of a run folder, sorted by name.
pub fn frame_files(dir: &Path) -> Result<Vec<PathBuf>> {
    Ok(gpcd_core::io::files_with_extension(dir, &["gpcf"])?)
}

/// Reads every native frame of a run folder (sorted by file name). Fails on an empty folder
/// or a malformed frame, naming the file.
pub fn load_frames(dir: &Path) -> Result<Vec<gpcd_core::io::frame::Frame>> {
    let files = frame_files(dir)?;
    if files.is_empty() {
        return Err(Error::config(
            format!("{}", dir.display()),
            "contains no *.gpcf frames",
        ));
    }
    files
        .iter()
        .map(|p| {
            let b = std::fs::read(p).map_err(|e| Error::io(p, e))?;
            gpcd_core::io::frame::native::decode(&b).map_err(|e| {
                Error::Core(gpcd_core::Error::malformed(
                    p,
                    "native frame",
                    e.to_string(),
                ))
            })
        })
        .collect()
}
