//! A file's raw point records as the passes read them, and which records take part.
//!
//! [`for_each_chunk`] streams the records of a [`LasLayout`] in chunks (LAZ decoded in
//! parallel where the chunk table allows), with a third-party decoder's panics turned into
//! errors; [`Ignore`] says which records are left out of denoising.

use crate::format::{self, LasLayout};
use gpcd_core::error::{Error, Result};
use std::fs::File;
use std::io::BufReader;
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

/// Streams the raw records of `layout` in chunks of at most `chunk` points:
/// `f(first_index, records)`.
pub(crate) fn for_each_chunk(
    layout: &LasLayout,
    chunk: usize,
    mut f: impl FnMut(u64, &[u8]) -> Result<()>,
) -> Result<()> {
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
