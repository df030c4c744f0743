//! Spill files: the compact per-point records that flow between passes, the per-point
//! result file that brings moved coordinates back into input order, and the scratch folder
//! that holds them (removed on drop, on success and on error alike).
//!
//! A [`Rec`] is 20 bytes on disk: `u64` record index (bit 63 set when the point is *owned*
//! by the tile the file belongs to, clear for halo context) + raw `i32` X/Y/Z. A result is
//! [`RESULT_LEN`] = 13 bytes at offset `index × 13`: new raw X/Y/Z + a flag byte
//! ([`RES_WRITTEN`], [`RES_NOISE`]).

use gpcd_core::error::{Error, Result};
use gpcd_core::util::unique::random_suffix;
use std::fs::{File, OpenOptions};
use std::io::{BufReader, BufWriter, Read, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Bytes per spilled record.
pub const REC_LEN: usize = 20;
const OWNED_BIT: u64 = 1 << 63;
const IGNORED_BIT: u64 = 1 << 62;

/// One point as it travels through the tiling passes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rec {
    /// Record index in the input file.
    pub idx: u64,
    /// Whether the tile this record was read from owns it.
    pub owned: bool,
    /// Left out of denoising (an ignored class or withheld): never a neighbour, never moved.
    pub ignored: bool,
    /// Raw X/Y/Z integers.
    pub xyz: [i32; 3],
}

impl Rec {
    #[inline]
    fn encode(&self, out: &mut [u8]) {
        let i = self.idx
            | if self.owned { OWNED_BIT } else { 0 }
            | if self.ignored { IGNORED_BIT } else { 0 };
        out[0..8].copy_from_slice(&i.to_le_bytes());
        for a in 0..3 {
            out[8 + 4 * a..12 + 4 * a].copy_from_slice(&self.xyz[a].to_le_bytes());
        }
    }

    #[inline]
    fn decode(b: &[u8]) -> Rec {
        let mut i = [0u8; 8];
        i.copy_from_slice(&b[0..8]);
        let i = u64::from_le_bytes(i);
        let r = |o: usize| i32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        Rec {
            idx: i & !(OWNED_BIT | IGNORED_BIT),
            owned: i & OWNED_BIT != 0,
            ignored: i & IGNORED_BIT != 0,
            xyz: [r(8), r(12), r(16)],
        }
    }
}

/// Appends records to a spill file.
pub struct RecWriter {
    w: BufWriter<File>,
    path: PathBuf,
    /// Records written.
    pub count: u64,
    /// Owned records written.
    pub owned: u64,
}

impl RecWriter {
    /// Creates (truncates) `path` with a write buffer of `buf` bytes.
    pub fn create(path: &Path, buf: usize) -> Result<Self> {
        let f = File::create(path).map_err(|e| Error::io(path, e))?;
        Ok(RecWriter {
            w: BufWriter::with_capacity(buf.max(REC_LEN), f),
            path: path.to_path_buf(),
            count: 0,
            owned: 0,
        })
    }

    /// Appends one record.
    #[inline]
    pub fn push(&mut self, r: &Rec) -> Result<()> {
        let mut b = [0u8; REC_LEN];
        r.encode(&mut b);
        self.count += 1;
        self.owned += u64::from(r.owned);
        self.w.write_all(&b).map_err(|e| Error::io(&self.path, e))
    }

    /// Flushes and closes; returns the path.
    pub fn finish(mut self) -> Result<PathBuf> {
        self.w.flush().map_err(|e| Error::io(&self.path, e))?;
        Ok(self.path)
    }
}

/// Streams the records of a spill file in blocks.
pub struct RecReader {
    r: BufReader<File>,
    path: PathBuf,
    left: u64,
    buf: Vec<u8>,
}

impl RecReader {
    /// Opens a spill file; `block` records are decoded per [`RecReader::next_block`].
    pub fn open(path: &Path, block: usize) -> Result<Self> {
        let f = File::open(path).map_err(|e| Error::io(path, e))?;
        let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
        Ok(RecReader {
            r: BufReader::with_capacity(1 << 16, f),
            path: path.to_path_buf(),
            left: len / REC_LEN as u64,
            buf: vec![0u8; block.max(1) * REC_LEN],
        })
    }

    /// Records not yet read.
    pub fn remaining(&self) -> u64 {
        self.left
    }

    /// Decodes the next block into `out` (cleared first); returns false at the end.
    pub fn next_block(&mut self, out: &mut Vec<Rec>) -> Result<bool> {
        out.clear();
        if self.left == 0 {
            return Ok(false);
        }
        let n = (self.buf.len() / REC_LEN).min(self.left as usize);
        let b = &mut self.buf[..n * REC_LEN];
        self.r.read_exact(b).map_err(|e| Error::io(&self.path, e))?;
        out.extend(b.chunks_exact(REC_LEN).map(Rec::decode));
        self.left -= n as u64;
        Ok(true)
    }

    /// Reads every remaining record.
    pub fn read_all(mut self) -> Result<Vec<Rec>> {
        let mut all = Vec::with_capacity(self.left as usize);
        let mut block = Vec::new();
        while self.next_block(&mut block)? {
            all.extend_from_slice(&block);
        }
        Ok(all)
    }
}

/// Bytes per result.
pub const RESULT_LEN: usize = 13;
/// Result flag: the point's tile wrote it (every point must have it).
pub const RES_WRITTEN: u8 = 1;
/// Result flag: the method flagged the point as an outlier.
pub const RES_NOISE: u8 = 2;

/// One point's outcome.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PointResult {
    /// Record index.
    pub idx: u64,
    /// New raw X/Y/Z.
    pub xyz: [i32; 3],
    /// [`RES_WRITTEN`] | optional [`RES_NOISE`].
    pub flags: u8,
}

/// The per-point result file, written tile by tile at fixed offsets, read back in order.
pub struct ResultFile {
    file: File,
    path: PathBuf,
}

impl ResultFile {
    /// Creates a (sparse) file for `n` results.
    pub fn create(path: &Path, n: u64) -> Result<Self> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        file.set_len(n * RESULT_LEN as u64)
            .map_err(|e| Error::io(path, e))?;
        Ok(ResultFile {
            file,
            path: path.to_path_buf(),
        })
    }

    /// Writes results (sorted by index here), coalescing consecutive indices into one write.
    pub fn write(&self, results: &mut [PointResult]) -> Result<()> {
        // A tile's results come as a few runs already in index order (kept, then flagged
        // records, each in input order): the stable sort merges runs in linear time.
        results.sort_by_key(|r| r.idx);
        let mut buf: Vec<u8> = Vec::with_capacity(1 << 16);
        let mut start = 0u64;
        let mut next = 0u64;
        let flush = |buf: &mut Vec<u8>, start: u64| -> Result<()> {
            if !buf.is_empty() {
                self.file
                    .write_all_at(buf, start * RESULT_LEN as u64)
                    .map_err(|e| Error::io(&self.path, e))?;
                buf.clear();
            }
            Ok(())
        };
        for r in results.iter() {
            if buf.is_empty() || r.idx != next || buf.len() >= 1 << 20 {
                flush(&mut buf, start)?;
                start = r.idx;
            }
            for a in 0..3 {
                buf.extend_from_slice(&r.xyz[a].to_le_bytes());
            }
            buf.push(r.flags);
            next = r.idx + 1;
        }
        flush(&mut buf, start)
    }

    /// A sequential reader over all results, in index order.
    pub fn reader(&self) -> Result<ResultReader> {
        let f = File::open(&self.path).map_err(|e| Error::io(&self.path, e))?;
        Ok(ResultReader {
            r: BufReader::with_capacity(1 << 16, f),
            path: self.path.clone(),
        })
    }
}

/// Reads results in index order.
pub struct ResultReader {
    r: BufReader<File>,
    path: PathBuf,
}

impl ResultReader {
    /// Reads the next `n` results into `out` as (xyz, flags).
    pub fn read(&mut self, n: usize, out: &mut Vec<([i32; 3], u8)>) -> Result<()> {
        out.clear();
        let mut b = vec![0u8; n * RESULT_LEN];
        self.r
            .read_exact(&mut b)
            .map_err(|e| Error::io(&self.path, e))?;
        out.extend(b.chunks_exact(RESULT_LEN).map(|c| {
            let r = |o: usize| i32::from_le_bytes([c[o], c[o + 1], c[o + 2], c[o + 3]]);
            ([r(0), r(4), r(8)], c[12])
        }));
        Ok(())
    }
}

/// A scratch folder removed (with its contents) when dropped.
pub struct Scratch {
    dir: PathBuf,
    next: AtomicU64,
    /// Removed by the binary's signal handler if the process is interrupted.
    _registered: gpcd_core::util::cleanup::Registered,
}

impl Scratch {
    /// Creates a fresh hidden folder under `parent` (created if missing): a random name,
    /// made with `create_dir` so an existing folder or symlink of that name is never
    /// reused, and private to the user on unix (mode 0700).
    pub fn new(parent: &Path) -> Result<Self> {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        let mut attempt = 0;
        let (dir, registered) = loop {
            let dir = parent.join(format!(".gpcd-clean-{}", random_suffix()));
            let mut b = std::fs::DirBuilder::new();
            #[cfg(unix)]
            std::os::unix::fs::DirBuilderExt::mode(&mut b, 0o700);
            // Made and registered in one step: a signal in between cannot leave it behind.
            match gpcd_core::util::cleanup::create_registered(&dir, |d| b.create(d)) {
                Ok(((), registered)) => break (dir, registered),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && attempt < 8 => {
                    attempt += 1;
                }
                Err(e) => return Err(Error::io(&dir, e)),
            }
        };
        Ok(Scratch {
            _registered: registered,
            dir,
            next: AtomicU64::new(0),
        })
    }

    /// A new unique file path inside the folder.
    pub fn file(&self, stem: &str) -> PathBuf {
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        self.dir.join(format!("{stem}-{n}.bin"))
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.dir
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_and_results_roundtrip_through_files() {
        let s = Scratch::new(&std::env::temp_dir()).unwrap();
        let p = s.file("recs");
        let mut w = RecWriter::create(&p, 64).unwrap();
        let recs: Vec<Rec> = (0..1000u64)
            .map(|i| Rec {
                idx: i * 3 + (1 << 40),
                owned: i % 3 == 0,
                ignored: i % 5 == 0,
                xyz: [i as i32, -(i as i32), i32::MIN + i as i32],
            })
            .collect();
        for r in &recs {
            w.push(r).unwrap();
        }
        assert_eq!(w.owned, 334);
        let p = w.finish().unwrap();
        let mut rd = RecReader::open(&p, 77).unwrap();
        assert_eq!(rd.remaining(), 1000);
        let mut blk = Vec::new();
        let mut back = Vec::new();
        while rd.next_block(&mut blk).unwrap() {
            assert!(blk.len() <= 77);
            back.extend_from_slice(&blk);
        }
        assert_eq!(back, recs);

        let rf = ResultFile::create(&s.file("res"), 10).unwrap();
        let mut a = vec![
            PointResult {
                idx: 7,
                xyz: [7, 7, 7],
                flags: RES_WRITTEN,
            },
            PointResult {
                idx: 2,
                xyz: [2, -2, 2],
                flags: RES_WRITTEN | RES_NOISE,
            },
            PointResult {
                idx: 3,
                xyz: [3, 3, 3],
                flags: RES_WRITTEN,
            },
        ];
        rf.write(&mut a).unwrap();
        let mut out = Vec::new();
        rf.reader().unwrap().read(10, &mut out).unwrap();
        assert_eq!(out[2], ([2, -2, 2], 3));
        assert_eq!(out[3], ([3, 3, 3], 1));
        assert_eq!(out[7], ([7, 7, 7], 1));
        assert_eq!(out[0].1, 0, "never-written results read as flag 0");
        let dir = s.path().to_path_buf();
        drop(s);
        assert!(!dir.exists());
    }
}
