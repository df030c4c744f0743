//! Ray hits on analytic shapes at known ranges, and ring/azimuth bookkeeping per turn.

mod common;
use common::*;
use gpcd_core::geometry::primitives::{cuboid, icosphere, plane};
use replay_data_gen::SensorSpec;
use replay_data_gen::sim::Simulator;

#[test]
fn plane_ranges_are_height_over_sine_of_depression() {
    let scene = scene_of(&[(plane(400.0, 4), "default")], &[]);
    let h = 2.0;
    let spec = lidar(&[-10.0, -20.0, -35.0], (0.0, 360.0, 1.0), 120.0);
    let sim = Simulator::new(&scene, spec, standing([0.0, 0.0, h], 1)).unwrap();
    let s = sim.scan(0).unwrap();
    assert_eq!(s.len(), 360 * 3, "every ray hits the floor");
    for i in 0..s.len() {
        let el = [-10.0f64, -20.0, -35.0][i % 3].to_radians();
        let expect = h / (-el).sin();
        assert!(
            (s.range[i] as f64 - expect).abs() < 1e-4,
            "{} vs {expect}",
            s.range[i]
        );
        assert!(s.clean[i][2].abs() < 1e-5, "clean point on the plane");
        assert_eq!(s.noisy[i], s.clean[i], "no noise configured");
        assert_eq!(s.object_id[i], 1);
    }
}

#[test]
fn incidence_intensity_and_sensor_frame_output() {
    let scene = scene_of(&[(plane(400.0, 4), "default")], &[]);
    let mut spec = lidar(&[-10.0, -40.0], (0.0, 360.0, 10.0), 120.0);
    spec.noise.incidence_intensity = true;
    let mut opts = standing([3.0, -2.0, 2.0], 1);
    opts.trajectory = replay_data_gen::Trajectory::Static {
        position: [3.0, -2.0, 2.0],
        yaw_deg: 30.0,
        pitch_deg: 0.0,
    };
    opts.output_frame = replay_data_gen::OutputFrame::Sensor;
    let sim = Simulator::new(&scene, spec, opts).unwrap();
    let s = sim.scan(0).unwrap();
    assert_eq!(s.len(), 72);
    for i in 0..s.len() {
        let el = [-10.0f64, -40.0][i % 2].to_radians();
        // Reflectivity 0.5 ("default") × cos(incidence) = 0.5·sin(depression) on a floor.
        assert!((s.intensity[i] as f64 - 0.5 * (-el).sin()).abs() < 1e-5);
        // Sensor frame: the point is range × the body direction.
        let p = s.clean[i];
        assert!((dist(p, [0.0; 3]) - s.range[i] as f64).abs() < 1e-4);
        assert!((p[2] as f64 - s.range[i] as f64 * el.sin()).abs() < 1e-4);
        let az = (p[1] as f64).atan2(p[0] as f64);
        let d = (az - s.azimuth[i] as f64).rem_euclid(std::f64::consts::TAU);
        assert!(
            d.min(std::f64::consts::TAU - d) < 1e-4,
            "{az} vs {}",
            s.azimuth[i]
        );
    }
}

#[test]
fn sphere_ranges_follow_the_closed_form() {
    let (r, d) = (1.0f64, 5.0f64);
    let scene = scene_of(
        &[(at(icosphere(r as f32, 6), [d, 0.0, 0.0]), "default")],
        &[],
    );
    let spec = lidar(&[0.0], (-8.0, 8.0, 0.5), 120.0);
    let sim = Simulator::new(&scene, spec, standing([0.0; 3], 1)).unwrap();
    let s = sim.scan(0).unwrap();
    // Rays with d·sin(a) < r hit: |a| < asin(0.2) = 11.5°, so all 33 rays hit.
    assert_eq!(s.len(), 33);
    // Facets lie inside the sphere by at most r(1 − cos(edge/2)); with 6 subdivisions < 2e-4.
    for i in 0..s.len() {
        let a = s.azimuth[i] as f64;
        let expect = d * a.cos() - (r * r - d * d * a.sin() * a.sin()).sqrt();
        let got = s.range[i] as f64;
        assert!(
            got >= expect - 1e-4 && got <= expect + 2e-3,
            "az {a}: {got} vs {expect}"
        );
    }
    let mid = s.azimuth.iter().position(|a| a.abs() < 1e-6).unwrap();
    assert!((s.range[mid] as f64 - (d - r)).abs() < 2e-4);
}

#[test]
fn box_face_ranges_and_misses() {
    // Unit-half-size cube centred at x = 4: the face x = 3 spans |y| ≤ 1.
    let scene = scene_of(
        &[(at(cuboid([1.0, 1.0, 1.0]), [4.0, 0.0, 0.0]), "default")],
        &[],
    );
    let spec = lidar(&[0.0], (-30.0, 30.0, 1.0), 120.0);
    let sim = Simulator::new(&scene, spec, standing([0.0; 3], 1)).unwrap();
    let s = sim.scan(0).unwrap();
    for i in 0..s.len() {
        let a = s.azimuth[i] as f64;
        // Front face: 3·tan(a) ≤ 1 (|a| ≤ 18.43°); else the side face y = ±1 for x in [3, 5].
        if (3.0 * a.tan()).abs() <= 1.0 {
            assert!((s.range[i] as f64 - 3.0 / a.cos()).abs() < 1e-5);
        } else {
            assert!((s.range[i] as f64 - 1.0 / a.sin().abs()).abs() < 1e-5);
        }
    }
    // Rays beyond atan(1/5) = 11.3°… the back corner at (5, ±1) is at 11.31°, the front at
    // 18.43°: between, rays hit the side faces; beyond 18.43° nothing.
    let n_expected = (-30..=30)
        .filter(|&a: &i32| (a as f64).to_radians().tan().abs() <= 1.0 / 3.0)
        .count();
    assert_eq!(s.len(), n_expected);
}

#[test]
fn ring_and_azimuth_counts_per_turn_match_the_presets() {
    // A closed sphere around the sensor: every ray of every preset hits.
    let scene = scene_of(&[(icosphere(20.0, 3), "plaster")], &[]);
    for (name, lasers, steps) in [
        ("hdl64", 64, 2083),
        ("hdl32", 32, 2083),
        ("vlp16", 16, 1800),
    ] {
        let spec = SensorSpec::load(name).unwrap();
        let sim = Simulator::new(&scene, spec, standing([0.0, 0.0, 0.0], 3)).unwrap();
        let s = sim.scan(0).unwrap();
        assert_eq!(s.len(), lasers * steps, "{name}");
        let mut per_ring = vec![0usize; lasers];
        for &r in &s.ring {
            per_ring[r as usize] += 1;
        }
        assert!(per_ring.iter().all(|&c| c == steps), "{name}: {per_ring:?}");
        let mut az: Vec<f32> = s.azimuth.clone();
        az.sort_by(f32::total_cmp);
        az.dedup();
        assert_eq!(az.len(), steps, "{name}: distinct azimuths");
        // Ring 0 is the lowest laser: its points have the smallest elevation.
        let el = |i: usize| {
            let p = s.clean[i];
            (p[2] as f64).atan2(((p[0] * p[0] + p[1] * p[1]) as f64).sqrt())
        };
        let (lo, hi) = (0..s.len()).fold((f64::MAX, f64::MIN), |(lo, hi), i| match s.ring[i] {
            0 => (lo.min(el(i)), hi),
            r if r as usize == lasers - 1 => (lo, hi.max(el(i))),
            _ => (lo, hi),
        });
        assert!(lo < hi);
        // Firing order: azimuth-major, laser-minor; time grows with the azimuth step.
        assert!(s.t.windows(2).all(|w| w[1] >= w[0]));
        assert_eq!(s.t[lasers], s.t[2 * lasers - 1]);
        let period = 1.0 / 10.0;
        assert!((*s.t.last().unwrap() as f64) < period);
    }
    let hok = SensorSpec::load("hokuyo").unwrap();
    let sim = Simulator::new(&scene, hok, standing([0.0; 3], 3)).unwrap();
    let s = sim.scan(0).unwrap();
    assert_eq!(s.len(), 1081);
    assert!((s.azimuth[0] as f64 + 135f64.to_radians()).abs() < 1e-6);
    assert!((s.azimuth[1080] as f64 - 135f64.to_radians()).abs() < 1e-6);
}

#[test]
fn tof_is_organised_and_backfolds() {
    // A wall x = 7 (a big box face), camera at the origin looking along +x.
    let wall = at(cuboid([0.5, 50.0, 50.0]), [7.5, 0.0, 0.0]);
    let scene = scene_of(&[(wall, "plaster")], &[]);
    for backfold in [false, true] {
        let sim = Simulator::new(
            &scene,
            tof(16, 12, 30.0, 10.0, backfold),
            standing([0.0; 3], 1),
        )
        .unwrap();
        let s = sim.scan(0).unwrap();
        assert_eq!((s.height, s.width, s.len()), (12, 16, 192));
        for i in 0..s.len() {
            let true_r = common::dist(s.clean[i], [0.0; 3]);
            let expect = if backfold { true_r - 5.0 } else { true_r };
            assert!(
                (s.range[i] as f64 - expect).abs() < 1e-4,
                "{} vs {expect}",
                s.range[i]
            );
            assert_eq!(s.ring[i] as usize, i / 16, "ring = image row");
        }
    }
    // Misses stay in the grid as NaN.
    let tiny = scene_of(
        &[(at(cuboid([0.1, 0.1, 0.1]), [3.0, 0.0, 0.0]), "plaster")],
        &[],
    );
    let sim = Simulator::new(&tiny, tof(16, 12, 30.0, 10.0, false), standing([0.0; 3], 1)).unwrap();
    let s = sim.scan(0).unwrap();
    assert_eq!(s.len(), 192);
    assert!(s.returns() > 0 && s.returns() < 192);
    assert!(s.noisy.iter().any(|p| p[0].is_nan()));
}
