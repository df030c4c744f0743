//! Helpers shared by the LAS integration tests: scratch folders, test denoisers, and the
//! byte-level comparison of an input file with its cleaned output.
#![allow(dead_code)]

use gpcd::denoise::{Denoiser, Patch, PatchReport, StepControl, TileSpec};
use gpcd::geometry::knn::knn_self;
use gpcd::las::LasLayout;
use gpcd::las::format;
use std::path::{Path, PathBuf};

/// A fresh folder under the target directory's tmp (folders of earlier runs of the same test
/// are removed first).
pub fn scratch(name: &str) -> PathBuf {
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    if let Ok(rd) = std::fs::read_dir(&root) {
        for e in rd.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            let earlier = n
                .strip_prefix(name)
                .and_then(|r| r.strip_prefix('-'))
                .is_some_and(|r| r.chars().all(|c| c.is_ascii_digit()));
            if earlier {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    let d = root.join(format!("{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Leaves every point where it is and reports that nothing ran.
pub struct Keep;
impl Denoiser for Keep {
    fn name(&self) -> &str {
        "keep"
    }
    fn denoise_patch(&self, _p: &mut Patch<'_>, _c: &StepControl) -> gpcd::Result<PatchReport> {
        Ok(PatchReport::default())
    }
}

/// Flags points whose distance to their k-th neighbour exceeds `factor` × the patch median
/// (a plain statistical outlier test); moves nothing.
pub struct KnnOutlier {
    pub k: usize,
    pub factor: f32,
}
impl Denoiser for KnnOutlier {
    fn name(&self) -> &str {
        "knn-outlier"
    }
    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            min_points: self.k + 1,
            ..TileSpec::default()
        }
    }
    fn denoise_patch(&self, p: &mut Patch<'_>, _c: &StepControl) -> gpcd::Result<PatchReport> {
        let nb = knn_self(p.points, self.k, false);
        let d: Vec<f32> = (0..p.points.len())
            .map(|i| nb.row_dist2(i)[self.k - 1].sqrt())
            .collect();
        let mut s = d.clone();
        let mid = s.len() / 2;
        let (_, m, _) = s.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        let lim = *m * self.factor;
        for (f, &di) in p.flags.iter_mut().zip(&d) {
            *f = di > lim;
        }
        Ok(PatchReport {
            steps_done: 1,
            steps_planned: 1,
        })
    }
}

/// All raw records of a file, read with the `las` crate.
pub fn records(path: &Path) -> (las::Header, Vec<u8>) {
    let mut r = las::Reader::from_path(path).unwrap();
    let pd = r.read_all().unwrap();
    (r.header().clone(), pd.raw_bytes().to_vec())
}

/// The bytes of every EVLR (header + payload) of a file, in order.
pub fn evlr_bytes(l: &LasLayout) -> Vec<Vec<u8>> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(&l.path).unwrap();
    l.evlrs
        .iter()
        .map(|e| {
            let mut b = vec![0u8; e.len() as usize];
            f.seek(SeekFrom::Start(e.file_offset)).unwrap();
            f.read_exact(&mut b).unwrap();
            b
        })
        .collect()
}

/// What a comparison found.
#[derive(Debug, Default)]
pub struct Diff {
    pub points: usize,
    pub moved: usize,
    pub reclassified: usize,
    pub max_move: f64,
    /// Per point: (input record, output record).
    pub pairs: Vec<(Vec<u8>, Vec<u8>)>,
}

/// Checks everything `gpcd clean` promises between `input` and `output`:
/// every non-XYZ byte identical (except the classification of reclassified points, which must
/// become 7 with X/Y/Z kept), the header identical outside the fields it must patch, the
/// same version and point format, VLRs (less the LASzip VLR and, with a displacement field,
/// the Extra Bytes VLR) byte-identical, EVLRs byte-identical, header bounds equal to the
/// points' bounds, and an appended displacement field equal to the distance moved.
pub fn check_roundtrip(input: &Path, output: &Path, displacement: bool) -> Diff {
    let li = LasLayout::open(input).unwrap();
    let units = gpcd::las::crs::Units::of(&li);
    let metres = if units.geographic {
        [1.0; 3]
    } else {
        [units.horizontal, units.horizontal, units.vertical]
    };
    let lo = LasLayout::open(output).unwrap();
    assert_eq!(li.version, lo.version, "version kept");
    assert_eq!(li.format, lo.format, "point format kept");
    assert_eq!(li.n_points, lo.n_points);
    let add = if displacement { 4 } else { 0 };
    assert_eq!(lo.record_len, li.record_len + add);
    // Header: identical except offsets/counts of VLRs, format byte, record length, bounds,
    // waveform/EVLR start.
    let patched = |o: usize| (96..107).contains(&o) || (179..243).contains(&o);
    assert_eq!(li.header[104] & 0x3F, lo.header[104] & 0x3F);
    assert_eq!(lo.header[104] & 0x80 != 0, lo.compressed);
    assert_eq!(li.header.len(), lo.header.len());
    for o in 0..li.header.len() {
        if !patched(o) {
            assert_eq!(li.header[o], lo.header[o], "header byte {o} changed");
        }
    }
    let keep = |l: &LasLayout| -> Vec<Vec<u8>> {
        l.vlrs
            .iter()
            .filter(|v| !(v.user_id() == "laszip encoded" && v.record_id() == 22204))
            .filter(|v| !(displacement && v.user_id() == "LASF_Spec" && v.record_id() == 4))
            .map(|v| v.bytes.clone())
            .collect()
    };
    assert_eq!(keep(&li), keep(&lo), "VLRs kept byte for byte");
    assert_eq!(evlr_bytes(&li), evlr_bytes(&lo), "EVLRs kept byte for byte");
    if displacement {
        let eb = lo
            .vlrs
            .iter()
            .find(|v| v.user_id() == "LASF_Spec" && v.record_id() == 4)
            .expect("Extra Bytes VLR");
        let d = eb.data();
        assert_eq!(d.len() % 192, 0);
        let last = &d[d.len() - 192..];
        assert_eq!(last[2], 9, "f32 descriptor");
        assert!(last[4..].starts_with(b"gpcd_displacement"));
        // Descriptors cover exactly the output's extra bytes.
        let described: usize = d
            .chunks(192)
            .map(|c| match c[2] {
                0 => c[3] as usize,
                9 | 5 | 6 => 4,
                1 | 2 => 1,
                3 | 4 => 2,
                _ => 8,
            })
            .sum();
        assert_eq!(described, lo.extra_bytes() as usize);
    }

    let (hi_in, ri) = records(input);
    let (ho, ro) = records(output);
    let rl = li.record_len as usize;
    let orl = lo.record_len as usize;
    let fmt = li.format;
    let co = format::class_offset(fmt);
    let mut diff = Diff::default();
    let mut lo_b = [f64::INFINITY; 3];
    let mut hi_b = [f64::NEG_INFINITY; 3];
    for (a, b) in ri.chunks_exact(rl).zip(ro.chunks_exact(orl)) {
        diff.points += 1;
        let xa = format::xyz_raw(a);
        let xb = format::xyz_raw(b);
        let reclass = format::classification(fmt, a) != format::classification(fmt, b);
        for o in 12..rl {
            if reclass && o == co {
                continue;
            }
            assert_eq!(a[o], b[o], "record {} byte {o} changed", diff.points - 1);
        }
        if reclass {
            diff.reclassified += 1;
            assert_eq!(format::classification(fmt, b), 7);
            assert_eq!(xa, xb, "a reclassified point keeps its coordinates");
            if fmt <= 5 {
                assert_eq!(a[co] & 0xE0, b[co] & 0xE0, "flag bits kept");
            }
        }
        let mut d2 = 0.0;
        let mut d2_metres = 0.0;
        for k in 0..3 {
            let s = li.scale[k];
            let v = xb[k] as f64 * s + li.offset[k];
            lo_b[k] = lo_b[k].min(v);
            hi_b[k] = hi_b[k].max(v);
            d2 += ((xb[k] - xa[k]) as f64 * s).powi(2);
            d2_metres += ((xb[k] - xa[k]) as f64 * s * metres[k]).powi(2);
        }
        if xa != xb {
            diff.moved += 1;
        }
        diff.max_move = diff.max_move.max(d2.sqrt());
        if displacement {
            let v = f32::from_le_bytes([b[rl], b[rl + 1], b[rl + 2], b[rl + 3]]);
            // The field is in metres (the file's CRS units converted).
            let want = d2_metres.sqrt();
            assert!(
                (v as f64 - want).abs() < 1e-6 + 1e-6 * want,
                "field {v} vs {want}"
            );
        }
        diff.pairs.push((a.to_vec(), b.to_vec()));
    }
    assert_eq!(diff.points as u64, li.n_points);
    if diff.points > 0 {
        let b = ho.bounds();
        let got = [b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z];
        let want = [lo_b[0], lo_b[1], lo_b[2], hi_b[0], hi_b[1], hi_b[2]];
        // Exact, or rounded outward by at most one quantisation step.
        for k in 0..6 {
            let step = li.scale[k % 3] + 1e-9 * want[k].abs();
            let out = if k < 3 {
                want[k] - got[k]
            } else {
                got[k] - want[k]
            };
            assert!(
                out >= -1e-9 * want[k].abs() && out <= step,
                "bounds {got:?} vs {want:?}"
            );
        }
    }
    let _ = hi_in;
    diff
}

/// Runs `gpcd clean INPUT -o OUTPUT EXTRA…` (the embedded defaults: `GPCD_MODELS_DIR`
/// unset), asserts it succeeded and returns its stdout, the per-file report.
pub fn clean_ok(input: &Path, output: &Path, extra: &[&str]) -> String {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .env_remove("GPCD_MODELS_DIR")
        .arg("clean")
        .arg(input)
        .arg("-o")
        .arg(output)
        .args(extra)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    stdout
}
