//! UniNet weights, the shipped training config, the data pipeline's test-shape exclusion and
//! the `gpcd train uninet` / `gpcd train backbone` commands' input checks.

use gpcd::geometry::Point3;
use gpcd::model::uninet::{UniNet, UniNetConfig};
use gpcd::train::data::{DataConfig, is_test_shape, mesh_sources};
use gpcd::train::uninet::UniNetTrainConfig;
use gpcd::util::Rng;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

mod cli_support;

fn tmp(name: &str) -> PathBuf {
    cli_support::scratch_dir("train", name)
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn shipped_config_parses_and_states_the_defaults() {
    let text = std::fs::read_to_string(repo().join("config/train-uninet.toml")).unwrap();
    let cfg: UniNetTrainConfig = toml::from_str(&text).unwrap();
    assert_eq!(cfg, UniNetTrainConfig::default());
    assert_eq!(cfg.optim.decay_epochs, vec![30, 60, 90]);
    assert_eq!(cfg.uninet.k, 8);
    // Unknown keys are rejected (typos must not silently fall back to defaults).
    assert!(toml::from_str::<UniNetTrainConfig>("[optim]\nlearning_rate = 1.0").is_err());
}

#[test]
fn uninet_weights_round_trip_through_safetensors() {
    let mut net = UniNet::init(UniNetConfig::default(), 9).unwrap();
    // Make the output non-trivial (the last layer starts at zero).
    let mut r = Rng::new(1);
    let last = net.ids.mlp_out[1].0;
    for v in &mut net.params.get_mut(last).data {
        *v = r.range(-0.2, 0.2) as f32;
    }
    let dir = tmp("weights");
    let path = dir.join("u.safetensors");
    let mut meta = BTreeMap::new();
    meta.insert("backbone".to_string(), "psr".to_string());
    net.save(&path, &meta).unwrap();
    let back = UniNet::load(&path).unwrap();
    assert_eq!(back, net);
    let pts: Vec<Point3> = (0..500)
        .map(|_| {
            let v = r.unit_vector();
            [v[0] as f32, v[1] as f32, v[2] as f32]
        })
        .collect();
    assert_eq!(back.forward(&pts).unwrap(), net.forward(&pts).unwrap());
    assert!(
        net.forward(&pts)
            .unwrap()
            .iter()
            .flatten()
            .any(|v| *v != 0.0)
    );
    // A non-default architecture round-trips too (read from the metadata).
    let small = UniNet::init(
        UniNetConfig {
            growth: 8,
            out_hidden: 32,
            ..UniNetConfig::default()
        },
        2,
    )
    .unwrap();
    small.save(&path, &BTreeMap::new()).unwrap();
    assert_eq!(UniNet::load(&path).unwrap(), small);
    // Garbage, truncation and missing files are errors, not panics.
    std::fs::write(&path, b"not safetensors").unwrap();
    assert!(UniNet::load(&path).is_err());
    assert!(UniNet::load(&dir.join("missing.safetensors")).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn test_shapes_are_never_training_sources() {
    for s in [
        "camel",
        "Cow",
        "fandisk_large",
        "ICOSAHEDRON",
        "octahedron",
        "cylinder",
    ] {
        assert!(is_test_shape(s), "{s}");
    }
    for s in ["bunny00", "armadillo", "rotor"] {
        assert!(!is_test_shape(s), "{s}");
    }
    let Some(_) = gpcd::util::paths::shared_or_skip(
        "data/cgal-meshes",
        "test_shapes_are_never_training_sources",
    ) else {
        return;
    };
    let cfg = DataConfig {
        procedural: 0,
        cgal: true,
        ..DataConfig::default()
    };
    let sources = mesh_sources(&cfg, 1).unwrap();
    assert!(sources.len() >= 15, "{} CGAL sources", sources.len());
    for s in &sources {
        let stem = s.name.trim_start_matches("cgal/");
        assert!(!is_test_shape(stem), "{} is a test shape", s.name);
        assert!((10_000..=50_000).contains(&s.points));
    }
    assert!(sources.iter().any(|s| s.name == "cgal/bunny00"));
    let val = sources.iter().filter(|s| s.val).count();
    assert_eq!(val, sources.len() / 5);
}

fn gpcd(args: &[&str], cwd: &Path) -> (i32, String) {
    let o = cli_support::run_gpcd(args, cwd, cli_support::Shared::AsFound);
    (o.code, o.stderr)
}

#[test]
fn train_command_rejects_bad_inputs_with_one_line() {
    let dir = tmp("cli");
    std::fs::write(dir.join("bad.toml"), "[optim]\nlr = -1.0\n").unwrap();
    std::fs::write(dir.join("typo.toml"), "[optim]\nlearning_rate = 1.0\n").unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--config", "bad.toml"], "lr"),
        (vec!["--config", "typo.toml"], "typo.toml"),
        (vec!["--config", "missing.toml"], "missing.toml"),
        (vec!["--resume", "nope.safetensors"], "nope.safetensors"),
        (vec!["--minutes=-3"], "minutes"),
        (
            vec!["--init", "none-uninet.safetensors"],
            "none-uninet.safetensors",
        ),
        (
            vec!["--backbone-weights", "none.safetensors"],
            "none.safetensors",
        ),
    ];
    let base = ["train", "uninet", "--backbone", "psr", "--out", "run"];
    assert_each_refused_with_one_line(&base, &cases, &dir);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Runs `gpcd BASE EXTRA…` in `dir` for every case: exit code 2 and one `error:` line that
/// contains the case's text.
fn assert_each_refused_with_one_line(base: &[&str], cases: &[(Vec<&str>, &str)], dir: &Path) {
    for (extra, want) in cases {
        let mut args = base.to_vec();
        args.extend(extra.iter().copied());
        let (code, stderr) = gpcd(&args, dir);
        assert_eq!(code, 2, "{extra:?}: {stderr}");
        let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "{extra:?}: {stderr}");
        assert!(
            lines[0].starts_with("error:") && lines[0].contains(want),
            "{stderr}"
        );
    }
}

#[test]
fn train_backbone_refuses_a_missing_teacher_with_one_line() {
    let dir = tmp("teacher");
    std::fs::write(
        dir.join("t.toml"),
        "[teacher]\nweights = \"gone.safetensors\"\nweight = 0.5\n",
    )
    .unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["--teacher", "absent.safetensors"],
            "absent.safetensors",
        ),
        (vec!["--config", "t.toml"], "gone.safetensors"),
        (vec!["--teacher-weight", "0.5"], "needs a teacher"),
        (
            vec!["--config", "t.toml", "--teacher-weight", "2"],
            "teacher.weight",
        ),
    ];
    let base = [
        "train", "backbone", "--arch", "psr", "--from", "scratch", "--out", "run",
    ];
    assert_each_refused_with_one_line(&base, &cases, &dir);
    assert!(
        !dir.join("run").exists(),
        "refused before creating the run folder"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn shipped_backbone_configs_parse() {
    use gpcd::train::fit_backbone::BackboneTrainConfig;
    let text = std::fs::read_to_string(repo().join("config/train-backbone.toml")).unwrap();
    let cfg: BackboneTrainConfig = toml::from_str(&text).unwrap();
    assert_eq!(cfg, BackboneTrainConfig::default());
    let text = std::fs::read_to_string(repo().join("config/train-backbone-psr.toml")).unwrap();
    let psr: BackboneTrainConfig = toml::from_str(&text).unwrap();
    assert_eq!(psr.patch.sigma, [0.005, 0.03]);
    assert_eq!(psr.optim.batch, 2);
}

#[test]
fn the_thin_part_validation_config_holds_out_eight_frames() {
    #[derive(serde::Deserialize)]
    struct ValConfig {
        seed: u64,
        data: DataConfig,
    }
    let text = std::fs::read_to_string(repo().join("config/val-frames.toml")).unwrap();
    let cfg: ValConfig = toml::from_str(&text).unwrap();
    let sources = mesh_sources(&cfg.data, cfg.seed).unwrap();
    let names: Vec<&str> = sources.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names.len(), 8, "{names:?}");
    for (i, s) in sources.iter().enumerate() {
        assert_eq!(s.name, format!("proc/frame-{i}"));
        assert!(s.val, "{} is not held out", s.name);
        assert!(
            s.mesh.faces.len() > 1000,
            "{}: {} faces",
            s.name,
            s.mesh.faces.len()
        );
    }
    // No training config draws these: the default set has no frames at all.
    let default = mesh_sources(
        &DataConfig {
            procedural: 14,
            cgal: false,
            ..DataConfig::default()
        },
        1,
    )
    .unwrap();
    assert!(default.iter().all(|s| !s.name.contains("frame")));
}
