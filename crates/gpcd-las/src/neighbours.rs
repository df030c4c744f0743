//! Halos across files: a folder of adjacent survey tiles cleaned as one surface.
//!
//! A city arrives as thousands of tiles. Cleaned one by one, a point at a tile's edge has
//! half its neighbours in another file: local fits tilt, outlier tests see a sparse side, and
//! a seam shows. In folder mode each file that borders a file being cleaned first gives its
//! **border ring**: its points (not ignored, see [`Ignore`]) within the halo width `w` of its
//! header's X/Y box edge, as absolute file coordinates (3 × f64, 24 B) in a scratch file —
//! one streaming decode per file. Cleaning a file then adds the ring points of its
//! neighbours that lie within `w` of its own box as halo context: neighbours for the method,
//! never owned, never written (see [`crate::pipeline`]).
//!
//! Neighbours are the files whose header box, grown by `w`, overlaps the file's box, with the
//! same coordinate units (files in degrees take no part). Each file's output depends only on
//! the inputs, so shards of a folder (`--shard I/N`) produce the same files as one run.

use crate::crs::Units;
use crate::format::LasLayout;
use crate::records::{Fields, Ignore, for_each_chunk};
use crate::spill::Scratch;
use gpcd_core::error::{Error, Result};
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// Bytes per ring point on disk: absolute X, Y, Z in file units, f64 little-endian.
const RING_POINT: usize = 24;

/// One input's place in the folder.
#[derive(Clone, Debug)]
struct Footprint {
    /// X/Y box from the header (file units): `[min_x, min_y]`, `[max_x, max_y]`.
    lo: [f64; 2],
    hi: [f64; 2],
    points: u64,
    units: Units,
}

impl Footprint {
    fn of(path: &Path) -> Result<Footprint> {
        let layout = LasLayout::open(path)?;
        let (lo, hi) = layout.header_bounds();
        Ok(Footprint {
            lo: [lo[0], lo[1]],
            hi: [hi[0], hi[1]],
            points: layout.n_points,
            units: Units::of(&layout),
        })
    }

    /// Whether `self`'s box grown by `w` overlaps `other`'s box.
    fn near(&self, other: &Footprint, w: f64) -> bool {
        (0..2).all(|a| self.lo[a] - w <= other.hi[a] && other.lo[a] <= self.hi[a] + w)
    }

    fn same_units(&self, other: &Footprint) -> bool {
        !self.units.geographic
            && !other.units.geographic
            && self.units.horizontal == other.units.horizontal
            && self.units.vertical == other.units.vertical
    }
}

/// The halo context of one file: its neighbours' ring files and the width (file units).
#[derive(Clone, Copy, Debug)]
pub struct Context<'a> {
    /// Ring files of the neighbours.
    pub rings: &'a [PathBuf],
    /// Halo width, file units.
    pub width: f64,
}

/// The border rings of a folder, prepared for the files to clean.
pub struct FolderHalos {
    /// Halo width, file units of the folder's files (they share units to be neighbours).
    pub width: f64,
    /// Ring files of each file to clean (same order as the targets given to
    /// [`FolderHalos::prepare`]).
    rings: Vec<Vec<PathBuf>>,
    /// Points in all ring files.
    pub ring_points: u64,
    /// Holds the ring files; removed on drop.
    _scratch: Scratch,
}

/// The automatic width (file units) for a file of `points` over the X/Y box `lo..hi`: twice
/// the engine's halo around a typical engine patch at the file's mean planimetric density,
/// the same rule as the tiler's automatic halo ([`crate::tiling::auto_halo`]). The mean
/// density is at most the tiler's median cell density, so this width is at least the tiles'
/// own halo.
fn auto_width(f: &Footprint, engine_patch: (usize, f32)) -> f64 {
    let area = (f.hi[0] - f.lo[0]).max(0.0) * (f.hi[1] - f.lo[1]).max(0.0);
    if f.points == 0 || !(area > 0.0 && area.is_finite()) {
        return 0.0;
    }
    crate::tiling::auto_halo(area, &[f.points], engine_patch)
}

impl FolderHalos {
    /// Finds the neighbours of each of `targets` among `all` (both lists of input paths;
    /// `targets` ⊆ `all`) and writes the border ring of every file that is some target's
    /// neighbour. `width_m`: the halo width in metres (converted with each file's units), or
    /// `None` for the automatic width (the largest over the folder). Files whose header
    /// cannot be read are left out here (cleaning them reports the error).
    pub fn prepare(
        all: &[PathBuf],
        targets: &[PathBuf],
        width_m: Option<f64>,
        engine_patch: (usize, f32),
        ignore: &Ignore,
        scratch_parent: &Path,
    ) -> Result<FolderHalos> {
        let _span = tracing::info_span!("folder_halos", files = all.len()).entered();
        let feet: Vec<Option<Footprint>> = all.par_iter().map(|p| Footprint::of(p).ok()).collect();
        let width = feet
            .iter()
            .flatten()
            .filter(|f| !f.units.geographic)
            .map(|f| match width_m {
                Some(m) => m / f.units.horizontal,
                None => auto_width(f, engine_patch),
            })
            .fold(0.0f64, f64::max);
        let mut needed = vec![false; all.len()];
        let mut neighbours = Vec::with_capacity(targets.len());
        for t in targets {
            let i = all.iter().position(|p| p == t);
            let near: Vec<usize> = match i.and_then(|i| feet[i].as_ref().map(|f| (i, f))) {
                Some((i, fi)) if width > 0.0 => (0..all.len())
                    .filter(|&j| j != i)
                    .filter(|&j| {
                        feet[j]
                            .as_ref()
                            .is_some_and(|fj| fi.same_units(fj) && fi.near(fj, width))
                    })
                    .collect(),
                _ => Vec::new(),
            };
            near.iter().for_each(|&j| needed[j] = true);
            neighbours.push(near);
        }
        let scratch = Scratch::new(scratch_parent)?;
        let ring_of: Vec<Option<(PathBuf, u64)>> = (0..all.len())
            .into_par_iter()
            .map(|j| {
                let foot = feet[j].as_ref().filter(|_| needed[j])?;
                let path = scratch.file("ring");
                match write_ring(&all[j], foot, width, ignore, &path) {
                    Ok(n) => Some((path, n)),
                    Err(e) => {
                        tracing::warn!(file = %all[j].display(), error = %e, "no halo from this file");
                        None
                    }
                }
            })
            .collect();
        let rings = neighbours
            .iter()
            .map(|near| {
                near.iter()
                    .filter_map(|&j| ring_of[j].as_ref().map(|r| r.0.clone()))
                    .collect()
            })
            .collect();
        let ring_points = ring_of.iter().flatten().map(|r| r.1).sum();
        tracing::info!(width, ring_points, "border rings written");
        Ok(FolderHalos {
            width,
            rings,
            ring_points,
            _scratch: scratch,
        })
    }

    /// The context of the `k`-th target.
    pub fn context(&self, k: usize) -> Option<Context<'_>> {
        self.rings
            .get(k)
            .filter(|r| !r.is_empty())
            .map(|rings| Context {
                rings,
                width: self.width,
            })
    }
}

/// Streams `input` and writes its points within `w` of its header box's X/Y edges (outside
/// the box too, should the header lie) to `dest`; returns how many.
fn write_ring(input: &Path, foot: &Footprint, w: f64, ignore: &Ignore, dest: &Path) -> Result<u64> {
    let layout = LasLayout::open(input)?;
    let mut out = BufWriter::new(File::create(dest).map_err(|e| Error::io(dest, e))?);
    let rl = layout.record_len as usize;
    let mut n = 0u64;
    for_each_chunk(&layout, 1 << 16, Fields::Geometry, |_, raw| {
        for rec in raw.chunks_exact(rl) {
            if ignore.skips(layout.format, rec) {
                continue;
            }
            let p = layout.absolute(crate::format::xyz_raw(rec));
            let inner = (0..2).all(|a| p[a] > foot.lo[a] + w && p[a] < foot.hi[a] - w);
            if inner {
                continue;
            }
            let mut b = [0u8; RING_POINT];
            for a in 0..3 {
                b[8 * a..8 * a + 8].copy_from_slice(&p[a].to_le_bytes());
            }
            out.write_all(&b).map_err(|e| Error::io(dest, e))?;
            n += 1;
        }
        Ok(())
    })?;
    out.flush().map_err(|e| Error::io(dest, e))?;
    Ok(n)
}

/// Calls `f` with every ring point of `ctx` (absolute file coordinates) within `ctx.width` of
/// the X/Y box `lo..hi` (absolute file coordinates).
pub(crate) fn for_each_context_point(
    ctx: &Context<'_>,
    lo: [f64; 2],
    hi: [f64; 2],
    mut f: impl FnMut([f64; 3]) -> Result<()>,
) -> Result<()> {
    let w = ctx.width;
    let mut buf = vec![0u8; RING_POINT << 12];
    for ring in ctx.rings {
        let mut r = BufReader::new(File::open(ring).map_err(|e| Error::io(ring, e))?);
        loop {
            let got = read_full(&mut r, &mut buf).map_err(|e| Error::io(ring, e))?;
            for c in buf[..got - got % RING_POINT].chunks_exact(RING_POINT) {
                let v = |a: usize| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(&c[8 * a..8 * a + 8]);
                    f64::from_le_bytes(b)
                };
                let p = [v(0), v(1), v(2)];
                if (0..2).all(|a| p[a] >= lo[a] - w && p[a] <= hi[a] + w) {
                    f(p)?;
                }
            }
            if got < buf.len() {
                break;
            }
        }
    }
    Ok(())
}

/// Reads until `buf` is full or the end of input; returns the bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..])? {
            0 => break,
            k => got += k,
        }
    }
    Ok(got)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn foot(lo: [f64; 2], hi: [f64; 2]) -> Footprint {
        Footprint {
            lo,
            hi,
            points: 1000,
            units: Units::assumed_metres(),
        }
    }

    #[test]
    fn neighbours_are_boxes_within_the_width() {
        let a = foot([0.0, 0.0], [100.0, 100.0]);
        let right = foot([100.5, 0.0], [200.0, 100.0]);
        let corner = foot([101.0, 101.0], [200.0, 200.0]);
        let far = foot([110.0, 0.0], [200.0, 100.0]);
        assert!(a.near(&right, 1.0) && right.near(&a, 1.0));
        assert!(a.near(&corner, 1.0) && !a.near(&corner, 0.9));
        assert!(!a.near(&far, 5.0));
        // 1000 points on 100 m × 100 m: the engine's halo 0.2 around a 100-point patch
        // (√(100 / 0.1) ≈ 31.6 m wide) gives 2 · 0.2 · 31.6 m.
        assert!(
            (auto_width(&a, (100, 0.2)) - 2.0 * f64::from(0.2f32) * 1000f64.sqrt()).abs() < 1e-9
        );
        assert_eq!(auto_width(&foot([0.0, 0.0], [0.0, 5.0]), (100, 0.2)), 0.0);
    }
}
