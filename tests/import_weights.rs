//! Reading PyTorch checkpoints: fixtures written by tests/fixtures/torch/make_fixtures.py
//! (standard-library Python mimicking torch.save), and — when present locally — the original
//! published checkpoints, which must convert to exactly the tensors in ../shared/models.

use gpcd::io::torch::{Checkpoint, Tensor};
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/torch")
        .join(name)
}

fn check_small(sd: &[(String, Tensor)]) {
    let names: Vec<&str> = sd.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "layer.weight",
            "layer.weight_t",
            "layer.bias",
            "bn.running_var"
        ]
    );
    let w: Vec<f32> = (0..12).map(|i| 0.5 * i as f32 - 3.0).collect();
    assert_eq!(sd[0].1.shape, vec![3, 4]);
    assert_eq!(sd[0].1.data, w);
    // The transposed view: element (r, c) = w[c * 4 + r].
    assert_eq!(sd[1].1.shape, vec![4, 3]);
    for r in 0..4 {
        for c in 0..3 {
            assert_eq!(sd[1].1.data[r * 3 + c], w[c * 4 + r]);
        }
    }
    assert_eq!(sd[2].1.data, vec![4.0, 5.0, 6.0]);
    assert_eq!(sd[3].1.data, vec![0.25, -1.5, 1e-3]);
}

#[test]
fn legacy_and_zip_fixtures_read_identically() {
    let legacy = Checkpoint::read(&fixture("small_legacy.pt")).unwrap();
    check_small(&legacy.state_dict().unwrap());
    // The legacy file also carries an argparse Namespace and other entries beside state_dict.
    assert!(legacy.root.get("args").is_some());
    let zip = Checkpoint::read(&fixture("small_zip.pth")).unwrap();
    check_small(&zip.state_dict().unwrap());
}

#[test]
fn truncated_and_garbage_files_are_clear_errors() {
    for name in ["small_legacy.pt", "small_zip.pth"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        for cut in [1, 10, bytes.len() / 2, bytes.len() - 1] {
            let r = Checkpoint::parse(&bytes[..cut], Path::new(name)).and_then(|c| c.state_dict());
            let e = r.expect_err("a truncated checkpoint must not parse");
            assert!(e.to_string().contains(name), "{e}");
        }
    }
    assert!(Checkpoint::parse(b"hello world", Path::new("x.pt")).is_err());
}

#[test]
fn cli_converts_and_checks_the_architecture() {
    let out = std::env::temp_dir().join(format!("gpcd-import-{}.safetensors", std::process::id()));
    // The small fixture is no Score network: refused with a clear message, exit 2, no output.
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .args(["import-weights", "--arch", "score"])
        .arg(fixture("small_legacy.pt"))
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("does not belong"));
    assert!(!out.exists());
}

/// The published checkpoints are not part of the project; when a developer has them (fetched
/// from luost26/score-denoise and ChenhLiwnl/deep-rs) at $GPCD_TORCH_CKPTS, the conversion
/// must reproduce ../shared/models bit for bit.
#[test]
fn published_checkpoints_match_shared_safetensors() {
    let Some(dir) = std::env::var_os("GPCD_TORCH_CKPTS").map(PathBuf::from) else {
        eprintln!(
            "SKIP published_checkpoints_match_shared_safetensors: set GPCD_TORCH_CKPTS to a folder with score-ckpt.pt and psr-denoise.pth"
        );
        return;
    };
    let Some(models) = gpcd::util::paths::shared_or_skip(
        "models",
        "published_checkpoints_match_shared_safetensors",
    ) else {
        return;
    };
    for (arch, ckpt, st) in [
        ("score", "score-ckpt.pt", "score-denoise.safetensors"),
        ("psr", "psr-denoise.pth", "psr-denoise.safetensors"),
    ] {
        let out = std::env::temp_dir().join(format!(
            "gpcd-import-{arch}-{}.safetensors",
            std::process::id()
        ));
        let r = std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"))
            .args(["import-weights", "--arch", arch])
            .arg(dir.join(ckpt))
            .arg("-o")
            .arg(&out)
            .output()
            .unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let ours = std::fs::read(&out).unwrap();
        let theirs = std::fs::read(models.join(st)).unwrap();
        let a = safetensors::SafeTensors::deserialize(&ours).unwrap();
        let b = safetensors::SafeTensors::deserialize(&theirs).unwrap();
        let mut na: Vec<_> = a.names();
        let mut nb: Vec<_> = b.names();
        na.sort();
        nb.sort();
        assert_eq!(na, nb, "{arch}: tensor names differ");
        for n in na {
            let (x, y) = (a.tensor(n).unwrap(), b.tensor(n).unwrap());
            assert_eq!(x.shape(), y.shape(), "{arch}: {n}");
            assert!(x.data() == y.data(), "{arch}: {n} differs");
        }
        std::fs::remove_file(&out).unwrap();
    }
}
