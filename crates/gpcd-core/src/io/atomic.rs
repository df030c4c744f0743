//! Atomic file output: write to a temporary file beside the target, then rename over it, so
//! a crash or error never leaves a half-written output.

use crate::error::{Error, Result};
use crate::util::cleanup::Registered;
use crate::util::unique::random_suffix;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Opens a fresh temporary file beside `target` (same folder, hidden, random suffix) for
/// writing. Created with `create_new` (O_EXCL): an existing file or symlink at that name is
/// never opened, truncated or followed; a name collision retries with another suffix.
/// Registered for removal on a signal (`util::cleanup`) until the returned guard drops.
pub fn create_temp_beside(target: &Path) -> Result<(PathBuf, File, Registered)> {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".to_string());
    let dir = target
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut last = None;
    for _ in 0..8 {
        let tmp = dir.join(format!(".{name}.{}.tmp", random_suffix()));
        // Made and registered in one step: a signal in between cannot leave it behind.
        match crate::util::cleanup::create_registered(&tmp, |p| {
            std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(p)
        }) {
            Ok((f, registered)) => return Ok((tmp, f, registered)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last = Some((tmp, e)),
            Err(e) => return Err(Error::io(&tmp, e)),
        }
    }
    let (tmp, e) = last.expect("the loop ran");
    Err(Error::io(&tmp, e))
}

/// Fails when `output` names the same file as `input` (the same path, a symlink to it, or a
/// hard link), so that a command never replaces its own input. A missing output is fine.
pub fn refuse_input_as_output(input: &Path, output: &Path) -> Result<()> {
    let same = match (std::fs::metadata(input), std::fs::metadata(output)) {
        (Ok(a), Ok(b)) => same_file(&a, &b, input, output),
        _ => false,
    };
    if same {
        return Err(Error::invalid(
            "output",
            format!(
                "{} is the input file {}: write the result to another file (the input is \
                 never overwritten)",
                output.display(),
                input.display()
            ),
        ));
    }
    Ok(())
}

#[cfg(unix)]
fn same_file(a: &std::fs::Metadata, b: &std::fs::Metadata, _: &Path, _: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    (a.dev(), a.ino()) == (b.dev(), b.ino())
}

#[cfg(not(unix))]
fn same_file(_: &std::fs::Metadata, _: &std::fs::Metadata, a: &Path, b: &Path) -> bool {
    matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
}

/// Runs `write` on a buffered temporary file and renames it to `target` on success; on error
/// the temporary file is removed and `target` is left as it was.
pub fn write_atomic<F>(target: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    let (tmp, file, _registered) = create_temp_beside(target)?;
    let result = (|| {
        let mut w = BufWriter::new(file);
        write(&mut w)?;
        w.flush().map_err(|e| Error::io(&tmp, e))?;
        w.get_ref().sync_all().map_err(|e| Error::io(&tmp, e))?;
        Ok(())
    })();
    match result {
        Ok(()) => std::fs::rename(&tmp, target).map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            Error::io(target, e)
        }),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The hidden temporary files left in `dir`.
    fn temps(dir: &Path) -> Vec<PathBuf> {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.to_string_lossy().ends_with(".tmp"))
            .collect()
    }

    #[test]
    fn failed_write_leaves_nothing_and_success_renames() {
        let dir = std::env::temp_dir().join(format!("gpcd-atomic-{}", random_suffix()));
        std::fs::create_dir_all(&dir).unwrap();
        let target = dir.join("out.txt");
        let err = write_atomic(&target, |w| {
            w.write_all(b"partial").map_err(Error::IoPlain)?;
            Err(Error::Other("boom".into()))
        });
        assert!(err.is_err());
        assert!(!target.exists());
        assert!(temps(&dir).is_empty());
        write_atomic(&target, |w| w.write_all(b"whole").map_err(Error::IoPlain)).unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"whole");
        assert!(temps(&dir).is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_output_that_is_the_input_is_refused() {
        let dir = std::env::temp_dir().join(format!("gpcd-atomic-{}", random_suffix()));
        std::fs::create_dir_all(&dir).unwrap();
        let input = dir.join("in.xyz");
        std::fs::write(&input, b"1 2 3\n").unwrap();
        let other = dir.join("out.xyz");
        refuse_input_as_output(&input, &other).unwrap();
        let e = refuse_input_as_output(&input, &input)
            .unwrap_err()
            .to_string();
        assert!(e.contains("is the input file"), "{e}");
        // The same file under another spelling, and through a link.
        refuse_input_as_output(&input, &dir.join(".").join("in.xyz")).unwrap_err();
        #[cfg(unix)]
        {
            let link = dir.join("link.xyz");
            std::os::unix::fs::symlink(&input, &link).unwrap();
            refuse_input_as_output(&input, &link).unwrap_err();
            let hard = dir.join("hard.xyz");
            std::fs::hard_link(&input, &hard).unwrap();
            refuse_input_as_output(&input, &hard).unwrap_err();
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn temporary_names_are_unpredictable_and_never_follow_symlinks() {
        let dir = std::env::temp_dir().join(format!("gpcd-atomic-{}", random_suffix()));
        std::fs::create_dir_all(&dir).unwrap();
        let target = dir.join("out.txt");
        // The old scheme's name (`.out.txt.<pid>.tmp`) planted as a symlink to a victim file.
        let victim = dir.join("victim");
        std::fs::write(&victim, b"keep me").unwrap();
        let old_name = dir.join(format!(".out.txt.{}.tmp", std::process::id()));
        std::os::unix::fs::symlink(&victim, &old_name).unwrap();
        let (a, fa, _ga) = create_temp_beside(&target).unwrap();
        let (b, fb, _gb) = create_temp_beside(&target).unwrap();
        assert_ne!(a, b);
        assert_ne!(a, old_name);
        drop((fa, fb));
        write_atomic(&target, |w| w.write_all(b"new").map_err(Error::IoPlain)).unwrap();
        assert_eq!(std::fs::read(&victim).unwrap(), b"keep me");
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
