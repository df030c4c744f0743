//! A file's raw point records as the passes read them, and which records take part.
//!
//! `for_each_chunk` streams the records of a [`LasLayout`] in chunks (LAZ decoded in
//! parallel where the chunk table allows), with a third-party decoder's panics turned into
//! errors; [`Ignore`] says which records are left out of denoising.

use crate::format::{self, LasLayout};
use gpcd_core::error::{Error, Result};
use std::fs::File;
use std::io::{BufReader, Seek, SeekFrom};
use std::path::Path;

/// ASPRS class 7: low point (noise), the PDAL/LAStools convention for flagged outliers.
pub const NOISE_CLASS: u8 = 7;
/// ASPRS class 18: high noise (LAS 1.4).
pub const HIGH_NOISE_CLASS: u8 = 18;

/// Points left out of denoising: neither neighbours nor moved nor re-flagged, written back
/// as they were.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ignore {
    /// Classes to leave out (index = class).
    pub classes: [bool; 256],
    /// Leave out points with the withheld flag.
    pub withheld: bool,
}

impl Ignore {
    /// Nothing left out.
    pub const NONE: Ignore = Ignore {
        classes: [false; 256],
        withheld: false,
    };

    /// The survey default: points already classified as noise (7 low, 18 high) and withheld
    /// points.
    pub fn noise() -> Ignore {
        let mut classes = [false; 256];
        classes[NOISE_CLASS as usize] = true;
        classes[HIGH_NOISE_CLASS as usize] = true;
        Ignore {
            classes,
            withheld: true,
        }
    }

    /// Whether a raw record of point format `format` is left out.
    pub fn skips(&self, format: u8, record: &[u8]) -> bool {
        self.classes[format::classification(format, record) as usize]
            || (self.withheld && format::withheld(format, record))
    }
}

pub(crate) fn las_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::malformed(path, "LAS", e.to_string())
}

/// Runs `f` and turns a panic inside a third-party decoder into an error (without the
/// default "panicked at" print: [`gpcd_core::util::guard::catch`]).
fn guarded<T>(path: &Path, what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    gpcd_core::util::guard::catch(f).unwrap_or_else(|msg| {
        Err(las_err(
            path,
            format!("corrupt {what}: decoder failed ({msg})"),
        ))
    })
}

/// The attributes a pass needs decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Fields {
    /// Every byte of every record.
    All,
    /// X, Y, Z, the returns, the scanner channel, the classification and its flags: the
    /// other bytes of the records are unspecified where the file allows skipping them (LAZ
    /// 1.4 layered chunks read in parallel decode only those layers, ~2.4× faster on point
    /// format 7), and exact otherwise.
    Geometry,
}

/// Streams the raw records of `layout` in chunks of at most `chunk` points:
/// `f(first_index, records)`; `fields` says which bytes of them must be exact.
pub(crate) fn for_each_chunk(
    layout: &LasLayout,
    chunk: usize,
    fields: Fields,
    mut f: impl FnMut(u64, &[u8]) -> Result<()>,
) -> Result<()> {
    if fields == Fields::Geometry && layout.compressed && layout.laz_parallel {
        return for_each_geometry_chunk(layout, chunk, f);
    }
    let path = &layout.path;
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    // Parallel LAZ decoding needs a chunk table whose sizes the file bounds (checked when
    // the layout was read); otherwise decode sequentially.
    let parallel = layout.compressed && layout.laz_parallel;
    let opts = las::ReaderOptions::default().with_laz_parallelism(if parallel {
        las::LazParallelism::Yes
    } else {
        las::LazParallelism::No
    });
    let mut reader = guarded(path, "header", || {
        las::Reader::with_options(BufReader::with_capacity(1 << 20, file), opts)
            .map_err(|e| las_err(path, e))
    })?;
    let n = reader.header().number_of_points();
    if n != layout.n_points {
        return Err(las_err(
            path,
            format!(
                "the header's point counts disagree ({n} vs {})",
                layout.n_points
            ),
        ));
    }
    let mut pd = las::PointDataBuilder::new()
        .for_header(reader.header())
        .build();
    if pd.record_len() != layout.record_len as usize {
        return Err(las_err(
            path,
            format!(
                "record length {} does not match point format {}",
                layout.record_len, layout.format
            ),
        ));
    }
    let mut done = 0u64;
    while done < n {
        let want = (chunk as u64).min(n - done);
        let got = guarded(path, "point data", || {
            reader.fill_points(want, &mut pd).map_err(|e| {
                las_err(
                    path,
                    format!("truncated or corrupt point data after {done} of {n} points: {e}"),
                )
            })
        })?;
        if got == 0 {
            return Err(las_err(
                path,
                format!("truncated: only {done} of {n} points could be read"),
            ));
        }
        f(done, pd.raw_bytes())?;
        done += got;
    }
    Ok(())
}

/// [`for_each_chunk`] for [`Fields::Geometry`] of a LAZ file with a trusted chunk table:
/// the chunk-parallel decoder asked for the Z, classification and flags layers only (X, Y,
/// returns and channel are always decoded).
fn for_each_geometry_chunk(
    layout: &LasLayout,
    chunk: usize,
    mut f: impl FnMut(u64, &[u8]) -> Result<()>,
) -> Result<()> {
    use laz::DecompressionSelection as S;
    let path = &layout.path;
    let Some(data) = layout.laszip_vlr() else {
        return Err(las_err(path, "compressed but no LASzip VLR"));
    };
    let vlr = laz::LazVlr::from_buffer(data).map_err(|e| las_err(path, e))?;
    if vlr.items_size() != u64::from(layout.record_len) {
        return Err(las_err(
            path,
            format!(
                "the LASzip VLR describes {}-byte records, the header {}",
                vlr.items_size(),
                layout.record_len
            ),
        ));
    }
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    file.seek(SeekFrom::Start(layout.offset_to_points))
        .map_err(|e| Error::io(path, e))?;
    let selection = S(S::Z | S::CLASSIFICATION | S::FLAGS);
    let mut reader = guarded(path, "chunk table", || {
        laz::ParLasZipDecompressor::selective(
            BufReader::with_capacity(1 << 20, file),
            vlr,
            selection,
        )
        .map_err(|e| las_err(path, e))
    })?;
    let n = layout.n_points;
    let rl = layout.record_len as usize;
    let mut buf = Vec::new();
    let mut done = 0u64;
    while done < n {
        let want = (chunk as u64).min(n - done) as usize;
        buf.resize(want * rl, 0);
        guarded(path, "point data", || {
            reader.decompress_many(&mut buf).map_err(|e| {
                las_err(
                    path,
                    format!("truncated or corrupt point data after {done} of {n} points: {e}"),
                )
            })
        })?;
        f(done, &buf)?;
        done += want as u64;
    }
    Ok(())
}
