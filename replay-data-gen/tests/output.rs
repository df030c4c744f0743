//! End to end: same seed → same bytes (any thread count); clean points on the mesh and noisy
//! ones off it; frame layout round trip; PCD, LAS/LAZ, scene PLY and meta.json writers;
//! bad inputs give errors.

use gpcd_core::io::frame::native;
use replay_data_gen::frame::{frame_to_scan, scan_to_frame};
use replay_data_gen::output::{Formats, run_to_dir};
use replay_data_gen::sim::{DEFAULT_START_NS, OutputFrame, SimOptions, Simulator};
use replay_data_gen::{SceneSpec, SensorSpec, load_frames, simulate};
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rdg-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn same_seed_same_frames_regardless_of_threads() {
    let a = in_pool(1, || simulate("street-small", "vlp16", 2, 7).unwrap());
    let b = in_pool(3, || simulate("street-small", "vlp16", 2, 7).unwrap());
    assert_eq!(a.len(), 2);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(native::encode(x), native::encode(y));
    }
    let c = simulate("street-small", "vlp16", 2, 8).unwrap();
    assert_ne!(a[0].data, c[0].data, "another seed, another scan");
    assert_eq!((a[0].seq, a[1].seq), (1, 2));
    assert_eq!(a[1].stamp_ns - a[0].stamp_ns, 100_000_000, "10 Hz");
}

#[test]
fn clean_points_lie_on_the_mesh_and_noisy_ones_do_not() {
    let spec = SceneSpec::load("street-small").unwrap();
    let scene = spec.build(3).unwrap();
    let sensor = SensorSpec::load("vlp16").unwrap();
    let sigma = sensor.noise.sigma;
    let opts = SimOptions {
        seed: 3,
        start_ns: DEFAULT_START_NS,
        output_frame: OutputFrame::World,
        trajectory: spec.default_trajectory(),
    };
    let sim = Simulator::new(&scene, sensor, opts).unwrap();
    let s = sim.scan(1).unwrap();
    assert!(s.len() > 15_000, "{} returns", s.len());
    let d2 = |pts: &[[f32; 3]]| -> Vec<f64> {
        scene
            .bvh
            .closest_batch(pts)
            .into_iter()
            .map(|h| h.unwrap().dist2)
            .collect()
    };
    let clean = d2(&s.clean);
    let max_clean = clean.iter().cloned().fold(0.0, f64::max);
    assert!(max_clean < 1e-8, "clean P2M max {max_clean}");
    // The object id of each clean point is that of the nearest face.
    let hits = scene.bvh.closest_batch(&s.clean);
    let agree = hits
        .iter()
        .zip(&s.object_id)
        .filter(|(h, id)| scene.face_object[h.unwrap().face as usize] == **id)
        .count();
    assert!(agree as f64 > 0.99 * s.len() as f64);
    let noisy = d2(&s.noisy);
    let mean_noisy = noisy.iter().sum::<f64>() / noisy.len() as f64;
    // Radial noise σ plus per-laser bias: the squared distance to the surface is of order σ²
    // (less at grazing incidence), far above the clean points'.
    assert!(mean_noisy > 0.1 * sigma * sigma, "noisy P2M {mean_noisy}");
    let off = noisy.iter().filter(|&&d| d > 1e-6).count() as f64 / noisy.len() as f64;
    assert!(
        off > 0.9,
        "only {off} of the noisy points are off the surface"
    );
}

#[test]
fn frames_round_trip_through_the_native_codec() {
    let (_, scans) = replay_data_gen::simulate_scans("objects", "tof", 1, 2).unwrap();
    let s = &scans[0];
    assert_eq!((s.height, s.width), (144, 176));
    let f = scan_to_frame(s);
    assert!(!f.is_dense, "organised frame with misses");
    let back = frame_to_scan(&native::decode(&native::encode(&f)).unwrap()).unwrap();
    let same_f32 = |a: &[[f32; 3]], b: &[[f32; 3]]| {
        a.iter()
            .zip(b)
            .all(|(p, q)| (0..3).all(|k| p[k].to_bits() == q[k].to_bits()))
    };
    assert!(same_f32(&back.noisy, &s.noisy) && same_f32(&back.clean, &s.clean));
    assert_eq!(back.ring, s.ring);
    assert_eq!(back.object_id, s.object_id);
    assert_eq!(back.return_type, s.return_type);
    assert_eq!((back.seq, back.stamp_ns), (s.seq, s.stamp_ns));
    // Every field is where the documented layout says.
    let fl = f.field("object_id").unwrap();
    assert_eq!((fl.offset, f.point_step), (44, 48));
}

#[test]
fn run_folder_has_every_format_and_reads_back() {
    let dir = tmp("run");
    let spec = SceneSpec::load("street-small").unwrap();
    let scene = spec.build(5).unwrap();
    let sensor = SensorSpec::load("vlp16").unwrap();
    let opts = SimOptions {
        seed: 5,
        start_ns: DEFAULT_START_NS,
        output_frame: OutputFrame::World,
        trajectory: spec.default_trajectory(),
    };
    let sim = Simulator::new(&scene, sensor, opts).unwrap();
    let formats = Formats::parse("native,pcd,las,laz").unwrap();
    let mut calls = 0;
    let sum = run_to_dir(
        &sim,
        &scene,
        2,
        5,
        OutputFrame::World,
        formats,
        &dir,
        |_| calls += 1,
    )
    .unwrap();
    assert_eq!(calls, 2);
    let frames = load_frames(&dir).unwrap();
    assert_eq!(frames.len(), 2);
    assert_eq!(frames[1].len(), sum.frames[1].points);
    // PCD pair: header, POINTS, one line per point, label = object id.
    for name in ["vlp1600001.pcd", "vlp16_noisy00001.pcd"] {
        let text = std::fs::read_to_string(dir.join("pcd").join(name)).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[2], "FIELDS x y z rgb label");
        let n: usize = lines[9].strip_prefix("POINTS ").unwrap().parse().unwrap();
        assert_eq!(n, frames[1].len());
        assert_eq!(lines[10], "DATA ascii");
        assert_eq!(lines.len(), 11 + n);
        let first: Vec<f64> = lines[11].split(' ').map(|v| v.parse().unwrap()).collect();
        assert_eq!(first.len(), 5);
    }
    let clean_pcd = std::fs::read_to_string(dir.join("pcd/vlp1600001.pcd")).unwrap();
    let scan1 = frame_to_scan(&frames[1]).unwrap();
    let p: Vec<f32> = clean_pcd
        .lines()
        .nth(11)
        .unwrap()
        .split(' ')
        .take(3)
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(p, scan1.clean[0].to_vec());
    // LAS and LAZ: every return, clean xyz in the extra bytes (described by the VLR).
    for file in ["scan.las", "scan.laz"] {
        let mut r = las::Reader::from_path(dir.join(file)).unwrap();
        let h = r.header().clone();
        assert_eq!(
            h.number_of_points() as usize,
            frames[0].len() + frames[1].len()
        );
        let vlr = h
            .vlrs()
            .iter()
            .find(|v| v.user_id == "LASF_Spec" && v.record_id == 4)
            .unwrap();
        assert_eq!(vlr.data.len() % 192, 0);
        assert_eq!(&vlr.data[4..11], b"clean_x");
        let pts: Vec<las::Point> = r.read_all().unwrap().points().map(|p| p.unwrap()).collect();
        let s0 = frame_to_scan(&frames[0]).unwrap();
        for i in [0, 17, s0.len() - 1] {
            let q = &pts[i];
            assert!((q.x - s0.noisy[i][0] as f64).abs() < 6e-4);
            let cx = f64::from_le_bytes(q.extra_bytes[0..8].try_into().unwrap());
            assert_eq!(cx, s0.clean[i][0] as f64);
            assert_eq!(q.point_source_id, 1);
        }
    }
    // Scene mesh: binary PLY with the right counts; meta.json names every frame.
    let ply = std::fs::read(dir.join("scene.ply")).unwrap();
    let head = String::from_utf8_lossy(&ply[..400]);
    assert!(head.contains(&format!("element face {}", scene.triangles())));
    // gpcd's own mesh reader takes it (per-face tags are extra properties).
    let back = gpcd_core::io::read_mesh(&dir.join("scene.ply")).unwrap();
    assert_eq!(back, scene.mesh);
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["frames"].as_array().unwrap().len(), 2);
    assert_eq!(meta["frames"][1]["file"], "frame_00001.gpcf");
    assert_eq!(meta["fields"][12]["name"], "object_id");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn shared_meshes_can_be_placed_and_scanned() {
    let Some(_) = gpcd_core::util::paths::shared_or_skip(
        "data/cgal-meshes/bunny00.off",
        "shared_meshes_can_be_placed_and_scanned",
    ) else {
        return;
    };
    let spec = SceneSpec::load("bunny-turntable").unwrap();
    let scene = spec.build(1).unwrap();
    let bunny = scene.objects.iter().find(|o| o.name == "bunny").unwrap().id;
    // Fitted to 1 m, standing on the floor.
    let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
    for (f, tri) in scene.mesh.faces.iter().enumerate() {
        if scene.face_object[f] != bunny {
            continue;
        }
        for &v in tri {
            let p = scene.mesh.vertices[v as usize];
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
    }
    let ext = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max);
    assert!(
        (ext - 1.0).abs() < 1e-4 && lo[2].abs() < 1e-5,
        "{lo:?} {hi:?}"
    );
    let sensor = SensorSpec::load("tof").unwrap();
    let opts = SimOptions {
        seed: 1,
        start_ns: DEFAULT_START_NS,
        output_frame: OutputFrame::World,
        trajectory: spec.default_trajectory(),
    };
    let sim = Simulator::new(&scene, sensor, opts).unwrap();
    for k in 0..3 {
        let s = sim.scan(k).unwrap();
        let on_bunny = s.object_id.iter().filter(|&&id| id == bunny).count();
        assert!(on_bunny > 500, "frame {k}: {on_bunny} pixels on the bunny");
    }
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    assert!(simulate("no-such-scene", "vlp16", 1, 1).is_err());
    assert!(simulate("street-small", "no-such-sensor", 1, 1).is_err());
    let p = std::path::Path::new("x.toml");
    assert!(
        SceneSpec::parse("name = \"x\"\n[street]\nlength = -5.0", p, ".".into())
            .unwrap()
            .build(1)
            .is_err()
    );
    assert!(SceneSpec::parse("name = \"x\"\n[street]\nlengthh = 5.0", p, ".".into()).is_err());
    assert!(
        SceneSpec::parse("name = \"x\"", p, ".".into())
            .unwrap()
            .build(1)
            .is_err(),
        "empty scene"
    );
    let nan_traj = "name = \"x\"\n[ground]\nsize = 4.0\n[trajectory]\nkind = \"static\"\nposition = [0.0, nan, 1.0]";
    let spec = SceneSpec::parse(nan_traj, p, ".".into()).unwrap();
    let scene = spec.build(1).unwrap();
    let opts = SimOptions {
        seed: 1,
        start_ns: 0,
        output_frame: OutputFrame::World,
        trajectory: spec.default_trajectory(),
    };
    assert!(Simulator::new(&scene, SensorSpec::load("vlp16").unwrap(), opts).is_err());
    let missing = SceneSpec::parse(
        "name = \"x\"\n[[mesh]]\npath = \"/nonexistent/mesh.off\"",
        p,
        ".".into(),
    )
    .unwrap();
    assert!(missing.build(1).is_err());
    let empty = tmp("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(load_frames(&empty).is_err());
    std::fs::write(empty.join("frame_00000.gpcf"), b"GPCFgarbage").unwrap();
    let e = load_frames(&empty).unwrap_err().to_string();
    assert!(e.contains("frame_00000.gpcf"), "{e}");
    assert!(Formats::parse("native,tiff").is_err());
    std::fs::remove_dir_all(&empty).unwrap();
}
