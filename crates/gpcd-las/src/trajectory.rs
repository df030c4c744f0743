//! A survey's trajectory (`gpcd clean --trajectory FILE`): where the scanner was at each GPS
//! time, so each point's beam origin is known.
//!
//! Mobile-mapping deliverables come as LAS/LAZ plus a trajectory (an SBET exported to text,
//! a POS file). The text format read here:
//!
//! ```text
//! # time x y z [roll pitch heading]
//! 1700000000.000  1234.500  5678.250  12.730
//! 1700000000.010  1234.600  5678.250  12.731
//! ```
//!
//! - one sample per line: `time x y z`, optionally followed by `roll pitch heading` (read
//!   and checked, not used: only the position matters for a beam origin); columns
//!   separated by whitespace and/or commas; every line the same number of columns;
//! - `time` in the LAS file's GPS time base (the same numbers as the points' GPS time:
//!   adjusted standard GPS time or GPS week seconds, whichever the file uses);
//! - `x y z` in the LAS file's CRS and units (the same numbers as the points' coordinates),
//!   the position of the scanner's optical centre (apply any lever arm before export);
//! - `#` starts a comment (whole line or the rest of it); blank lines are skipped; one
//!   header line of names (first field not a number) may come before the first sample;
//! - at least two samples, times strictly increasing, every number finite.
//!
//! A point's origin is the position linearly interpolated at its GPS time. A point whose
//! time lies outside the trajectory's span gets no origin (it is counted and left unmoved:
//! an origin is never extrapolated).

use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

/// Scanner positions at strictly increasing times.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Sample times (GPS time base of the survey), strictly increasing, ≥ 2 of them.
    t: Vec<f64>,
    /// Positions (the survey's CRS and units), one per time.
    xyz: Vec<[f64; 3]>,
    /// Where it was read from (for messages).
    source: PathBuf,
}

impl Trajectory {
    /// Checks and wraps samples: at least two, times strictly increasing, all finite.
    pub fn from_samples(t: Vec<f64>, xyz: Vec<[f64; 3]>, source: &Path) -> Result<Trajectory> {
        let bad = |m: String| Error::malformed(source, "trajectory", m);
        if t.len() != xyz.len() {
            return Err(bad(format!(
                "{} times for {} positions",
                t.len(),
                xyz.len()
            )));
        }
        if t.len() < 2 {
            return Err(bad(format!(
                "{} sample(s): at least two are needed to interpolate",
                t.len()
            )));
        }
        for (i, (ti, p)) in t.iter().zip(&xyz).enumerate() {
            if !ti.is_finite() || !p.iter().all(|v| v.is_finite()) {
                return Err(bad(format!("sample {} has a non-finite number", i + 1)));
            }
            if i > 0 && *ti <= t[i - 1] {
                return Err(bad(format!(
                    "times must increase strictly: sample {} at {ti} follows {}",
                    i + 1,
                    t[i - 1]
                )));
            }
        }
        Ok(Trajectory {
            t,
            xyz,
            source: source.to_path_buf(),
        })
    }

    /// Parses the text format (module docs); `source` names it in errors.
    pub fn parse(text: &str, source: &Path) -> Result<Trajectory> {
        let bad = |line: usize, m: String| {
            Error::malformed(source, "trajectory", format!("line {line}: {m}"))
        };
        let mut t = Vec::new();
        let mut xyz = Vec::new();
        let mut columns = None;
        let mut header_allowed = true;
        for (k, raw) in text.lines().enumerate() {
            let line = k + 1;
            let body = raw.split('#').next().unwrap_or("");
            let fields: Vec<&str> = body
                .split(|c: char| c == ',' || c.is_whitespace())
                .filter(|f| !f.is_empty())
                .collect();
            if fields.is_empty() {
                continue;
            }
            let first_is_number = fields[0].parse::<f64>().is_ok();
            if header_allowed && !first_is_number {
                header_allowed = false;
                continue;
            }
            header_allowed = false;
            if fields.len() != 4 && fields.len() != 7 {
                return Err(bad(
                    line,
                    format!(
                        "{} columns; expected `time x y z` or `time x y z roll pitch heading`",
                        fields.len()
                    ),
                ));
            }
            match columns {
                None => columns = Some(fields.len()),
                Some(c) if c != fields.len() => {
                    return Err(bad(
                        line,
                        format!("{} columns where earlier lines have {c}", fields.len()),
                    ));
                }
                _ => {}
            }
            let mut v = [0f64; 7];
            for (i, f) in fields.iter().enumerate() {
                v[i] = f
                    .parse::<f64>()
                    .map_err(|_| bad(line, format!("{f:?} is not a number")))?;
                if !v[i].is_finite() {
                    return Err(bad(line, format!("{f:?} is not a finite number")));
                }
            }
            if let Some(&prev) = t.last()
                && v[0] <= prev
            {
                return Err(bad(
                    line,
                    format!(
                        "time {} does not follow {prev}: times must increase strictly",
                        v[0]
                    ),
                ));
            }
            t.push(v[0]);
            xyz.push([v[1], v[2], v[3]]);
        }
        Trajectory::from_samples(t, xyz, source)
    }

    /// Reads and parses a trajectory file.
    pub fn load(path: &Path) -> Result<Trajectory> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Trajectory::parse(&text, path)
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// Always false (a trajectory has at least two samples).
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// First and last sample time.
    pub fn span(&self) -> (f64, f64) {
        (self.t[0], self.t[self.t.len() - 1])
    }

    /// The file it came from.
    pub fn source(&self) -> &Path {
        &self.source
    }

    /// The position at time `time`, linearly interpolated between the samples around it;
    /// `None` outside the span (or for a NaN time): never extrapolated.
    pub fn position_at(&self, time: f64) -> Option<[f64; 3]> {
        let (lo, hi) = self.span();
        if !(time >= lo && time <= hi) {
            return None;
        }
        // First sample later than `time` (≥ 1 since t[0] ≤ time).
        let j = self.t.partition_point(|&s| s <= time).min(self.t.len() - 1);
        let i = j - 1;
        let f = (time - self.t[i]) / (self.t[j] - self.t[i]);
        let (a, b) = (self.xyz[i], self.xyz[j]);
        Some([0, 1, 2].map(|k| a[k] + f * (b[k] - a[k])))
    }
}

/// Offset of the GPS time (f64) in a point record of `format`, `None` for the formats
/// without one (0, 2).
pub fn gps_time_offset(format: u8) -> Option<usize> {
    match format {
        1 | 3 | 4 | 5 => Some(20),
        6..=10 => Some(22),
        _ => None,
    }
}

/// The GPS time of a raw record (`offset` from [`gps_time_offset`]).
#[inline]
pub fn gps_time(record: &[u8], offset: usize) -> f64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&record[offset..offset + 8]);
    f64::from_le_bytes(b)
}

/// Per-point GPS times in input order (8 bytes at `index × 8`), written during the scan
/// pass and read back by index for each tile's owned points.
pub struct TimeFile {
    path: PathBuf,
    w: Option<BufWriter<File>>,
    r: Option<File>,
}

impl TimeFile {
    /// Starts an empty file at `path`.
    pub fn create(path: &Path) -> Result<TimeFile> {
        let f = File::create(path).map_err(|e| Error::io(path, e))?;
        Ok(TimeFile {
            path: path.to_path_buf(),
            w: Some(BufWriter::with_capacity(1 << 20, f)),
            r: None,
        })
    }

    /// Appends the time of the next record.
    #[inline]
    pub fn push(&mut self, t: f64) -> Result<()> {
        match self.w.as_mut() {
            Some(w) => w
                .write_all(&t.to_le_bytes())
                .map_err(|e| Error::io(&self.path, e)),
            None => Err(Error::Other("time file already finished".into())),
        }
    }

    /// Flushes the writer and opens the file for reading.
    pub fn finish(&mut self) -> Result<()> {
        if let Some(mut w) = self.w.take() {
            w.flush().map_err(|e| Error::io(&self.path, e))?;
        }
        self.r = Some(File::open(&self.path).map_err(|e| Error::io(&self.path, e))?);
        Ok(())
    }

    /// The times of records `idx` (ascending runs are read with one call each).
    pub fn read(&self, idx: &[u64]) -> Result<Vec<f64>> {
        let f = self
            .r
            .as_ref()
            .ok_or_else(|| Error::Other("time file not finished".into()))?;
        let mut out = vec![f64::NAN; idx.len()];
        let mut buf = Vec::new();
        let mut s = 0;
        while s < idx.len() {
            let mut e = s + 1;
            while e < idx.len() && idx[e] == idx[e - 1] + 1 && e - s < 1 << 16 {
                e += 1;
            }
            buf.resize((e - s) * 8, 0);
            f.read_exact_at(&mut buf, idx[s] * 8)
                .map_err(|err| Error::io(&self.path, err))?;
            for (o, c) in out[s..e].iter_mut().zip(buf.chunks_exact(8)) {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                *o = f64::from_le_bytes(b);
            }
            s = e;
        }
        Ok(out)
    }
}

/// Beam origins of points in a tile's local frame: the trajectory position at each time,
/// minus the file offset (`offset`) and the tile centre `centre` (file units), Z multiplied
/// by `z_factor` like the points; NaN where the time lies outside the trajectory.
pub fn local_origins(
    traj: &Trajectory,
    times: &[f64],
    offset: [f64; 3],
    centre: [f64; 3],
    z_factor: f64,
) -> Vec<Point3> {
    times
        .iter()
        .map(|&t| match traj.position_at(t) {
            Some(p) => [
                (p[0] - offset[0] - centre[0]) as f32,
                (p[1] - offset[1] - centre[1]) as f32,
                ((p[2] - offset[2] - centre[2]) * z_factor) as f32,
            ],
            None => [f32::NAN; 3],
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Trajectory> {
        Trajectory::parse(s, Path::new("t.txt"))
    }

    #[test]
    fn parses_comments_headers_commas_and_attitude_columns() {
        let t = parse(
            "# SBET export\ntime,x,y,z\n10.0, 0, 0, 1.5 # start\n\n10.5 5 0 1.5\n11.0,10,2,1.5\n",
        )
        .unwrap();
        assert_eq!(t.len(), 3);
        assert_eq!(t.span(), (10.0, 11.0));
        let t7 = parse("1 0 0 0 0.1 0.2 90\n2 1 1 1 0.1 0.2 91\n").unwrap();
        assert_eq!(t7.position_at(1.5), Some([0.5, 0.5, 0.5]));
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let cases = [
            ("1 0 0 0\n1 1 1 1\n", "increase strictly"),
            ("2 0 0 0\n1 1 1 1\n", "increase strictly"),
            ("1 0 0 0\n2 nan 1 1\n", "not a finite number"),
            ("1 0 0 0\n2 inf 1 1\n", "not a finite number"),
            ("1 0 0 0\n", "at least two"),
            ("# nothing\n", "at least two"),
            ("1 0 0\n2 1 1\n", "3 columns"),
            ("1 0 0 0\n2 1 1 1 0 0 0\n", "earlier lines have 4"),
            ("1 0 0 0\n2 1 x 1\n", "\"x\" is not a number"),
            ("time x y z\nt x y z\n", "is not a number"),
        ];
        for (text, want) in cases {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
            assert!(e.contains("t.txt"), "{e}");
        }
        assert!(
            parse("1 0 0 0\n2 1 1 x\n")
                .unwrap_err()
                .to_string()
                .contains("line 2")
        );
    }

    #[test]
    fn interpolation_is_exact_on_a_piecewise_linear_path_and_never_extrapolates() {
        // Samples of a known piecewise-linear path with uneven steps.
        let times = [100.0, 100.1, 100.35, 101.0, 103.0];
        let pos = |t: f64| -> [f64; 3] {
            // Linear between samples by construction: evaluate the segments directly.
            let segs = [
                (100.0, [0.0, 0.0, 2.0], [1.0, 0.0, 2.0]),
                (100.1, [1.0, 0.0, 2.0], [3.5, 0.5, 2.0]),
                (100.35, [3.5, 0.5, 2.0], [3.5, 7.0, 2.5]),
                (101.0, [3.5, 7.0, 2.5], [-4.0, 7.0, 2.5]),
            ];
            let k = times.iter().rposition(|&s| s <= t).unwrap().min(3);
            let (t0, a, b) = segs[k];
            let f = (t - t0) / (times[k + 1] - t0);
            [0, 1, 2].map(|i| a[i] + f * (b[i] - a[i]))
        };
        let xyz: Vec<[f64; 3]> = times.iter().map(|&t| pos(t)).collect();
        let traj = Trajectory::from_samples(times.to_vec(), xyz.clone(), Path::new("x")).unwrap();
        for (t, p) in times.iter().zip(&xyz) {
            assert_eq!(traj.position_at(*t), Some(*p), "at sample {t}");
        }
        for k in 0..=300 {
            let t = 100.0 + 3.0 * k as f64 / 300.0;
            let got = traj.position_at(t).unwrap();
            let want = pos(t);
            for a in 0..3 {
                assert!(
                    (got[a] - want[a]).abs() < 1e-9,
                    "t {t}: {got:?} vs {want:?}"
                );
            }
        }
        assert_eq!(traj.position_at(99.999), None);
        assert_eq!(traj.position_at(103.001), None);
        assert_eq!(traj.position_at(f64::NAN), None);
    }

    #[test]
    fn times_come_back_by_index_and_origins_are_local() {
        let dir = std::env::temp_dir().join(format!("gpcd-timefile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut f = TimeFile::create(&dir.join("t")).unwrap();
        for i in 0..1000 {
            f.push(i as f64 * 0.5).unwrap();
        }
        f.finish().unwrap();
        let got = f.read(&[3, 4, 5, 900, 2, 999]).unwrap();
        assert_eq!(got, vec![1.5, 2.0, 2.5, 450.0, 1.0, 499.5]);
        let traj = Trajectory::from_samples(
            vec![0.0, 10.0],
            vec![[100.0, 200.0, 10.0], [110.0, 200.0, 10.0]],
            Path::new("x"),
        )
        .unwrap();
        let o = local_origins(
            &traj,
            &[5.0, 11.0],
            [100.0, 0.0, 0.0],
            [1.0, 190.0, 2.0],
            2.0,
        );
        assert_eq!(o[0], [4.0, 10.0, 16.0]);
        assert!(o[1][0].is_nan());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
