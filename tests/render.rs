//! The software renderer against closed forms: a dense sphere's silhouette is the analytic
//! perspective disc, z-buffering keeps the nearest splat, output bytes are deterministic.

use gpcd::geometry::{Point3, PointCloud};
use gpcd::render::{self, ColorBy, Frame, Image, RenderOptions, UpAxis, View};
use gpcd::util::Rng;

/// N points on the unit sphere on a Fibonacci spiral (near-uniform, no clumps or holes).
fn fibonacci_sphere(n: usize, center: [f32; 3], radius: f32) -> Vec<Point3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - y * y).sqrt();
            let t = i as f64 * golden;
            [
                center[0] + radius * (r * t.cos()) as f32,
                center[1] + radius * y as f32,
                center[2] + radius * (r * t.sin()) as f32,
            ]
        })
        .collect()
}

fn ink_pixels(im: &Image, bg: [u8; 3]) -> (usize, f64, f64) {
    let (mut n, mut sx, mut sy) = (0usize, 0.0, 0.0);
    for y in 0..im.height as i64 {
        for x in 0..im.width as i64 {
            if im.get(x, y) != Some(bg) {
                n += 1;
                sx += x as f64 + 0.5;
                sy += y as f64 + 0.5;
            }
        }
    }
    (n, sx / n as f64, sy / n as f64)
}

#[test]
fn dense_sphere_silhouette_matches_the_perspective_disc() {
    let (w, h) = (400u32, 400u32);
    let point_size = 4.0f32;
    for (view, center) in [
        (View::FRONT, [0.0f32, 0.0, 0.0]),
        (View::ISO, [10.0, -5.0, 3.0]),
        ("30,-20,6".parse::<View>().unwrap(), [0.0, 0.0, 0.0]),
    ] {
        let cloud = PointCloud::new(fibonacci_sphere(200_000, center, 2.0));
        let opt = RenderOptions {
            width: w,
            height: h,
            view,
            point_size,
            ..RenderOptions::default()
        };
        let (im, rep) = render::render_with_report(&cloud, &opt).unwrap();
        assert_eq!(rep.drawn, cloud.len());
        // Analytic silhouette: the eye at distance d (bounding radii) sees the sphere under
        // the half-angle asin(1/d); the image plane maps angle a to f·tan(a) pixels.
        let frame = Frame::of(&cloud.xyz).unwrap();
        let half_fov = (opt.fov_deg.to_radians() / 2.0).min(1.5);
        let d = view.distance.unwrap_or(1.05 / half_fov.sin());
        let f = (h as f64 / 2.0) / half_fov.tan();
        let r_px = f * (1.0 / d).asin().tan();
        assert!((frame.radius - 2.0).abs() < 1e-3);
        // Splats overhang the rim by their radius.
        let expected = std::f64::consts::PI * (r_px + point_size as f64 / 2.0).powi(2);
        let (n, cx, cy) = ink_pixels(&im, opt.background);
        eprintln!("{view:?}: {n} ink pixels, expected {expected:.0}, centroid ({cx:.2}, {cy:.2})");
        assert!(
            (n as f64 - expected).abs() < 0.01 * expected,
            "{n} vs {expected}"
        );
        assert!((cx - w as f64 / 2.0).abs() < 1.0 && (cy - h as f64 / 2.0).abs() < 1.0);
    }
}

#[test]
fn bytes_are_deterministic_for_a_fixed_seed_and_any_thread_count() {
    let mut r = Rng::new(42);
    let pts: Vec<Point3> = (0..30_000)
        .map(|_| {
            let u = r.unit_vector();
            let s = 1.0 + 0.02 * r.normal();
            [(u[0] * s) as f32, (u[1] * s) as f32, (u[2] * s) as f32]
        })
        .collect();
    let cloud = PointCloud::new(pts.clone());
    let gt = fibonacci_sphere(20_000, [0.0; 3], 1.0);
    let opt = RenderOptions {
        width: 320,
        height: 240,
        color_by: ColorBy::ErrorTo(gt),
        title: Some("noisy sphere".into()),
        ..RenderOptions::default()
    };
    let in_pool = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| render::render(&cloud, &opt).unwrap().encode_png().unwrap())
    };
    let a = in_pool(1);
    let b = in_pool(4);
    assert_eq!(a, b);
    assert_eq!(
        a,
        render::render(&cloud, &opt).unwrap().encode_png().unwrap()
    );
    // A different seed gives different bytes (the test would pass vacuously otherwise).
    let mut r = Rng::new(43);
    let other: Vec<Point3> = pts
        .iter()
        .map(|p| p.map(|c| c + 0.01 * r.normal() as f32))
        .collect();
    let c = render::render(&PointCloud::new(other), &opt)
        .unwrap()
        .encode_png()
        .unwrap();
    assert_ne!(a, c);
    assert_eq!(&a[1..4], b"PNG");
}

#[test]
fn nearest_splat_wins_whatever_the_input_order() {
    // Two points on the view axis (front view looks along +y): the one at smaller y is
    // nearer. Colour them by scalars 0 and 1 and check the centre pixel in both orders.
    let frame = Frame {
        center: [0.0; 3],
        radius: 1.0,
    };
    for (pts, vals) in [
        (
            vec![[0.0f32, -0.5, 0.0], [0.0, 0.5, 0.0]],
            vec![0.0f32, 1.0],
        ),
        (
            vec![[0.0f32, 0.5, 0.0], [0.0, -0.5, 0.0]],
            vec![1.0f32, 0.0],
        ),
    ] {
        let opt = RenderOptions {
            width: 101,
            height: 101,
            view: View::FRONT,
            frame: Some(frame),
            point_size: 9.0,
            color_by: ColorBy::Scalars {
                values: vals,
                label: "v".into(),
            },
            range: Some((0.0, 1.0)),
            colorbar: false,
            ..RenderOptions::default()
        };
        let im = render::render(&PointCloud::new(pts), &opt).unwrap();
        let c = im.get(50, 50).unwrap();
        // Value 0 is dark purple (blue > green), value 1 yellow (green > blue).
        assert!(c[2] > c[1], "nearest point must win: {c:?}");
    }
}

#[test]
fn up_axis_and_views_place_points_where_expected() {
    let frame = Frame {
        center: [0.0; 3],
        radius: 1.0,
    };
    let base = RenderOptions {
        width: 200,
        height: 200,
        frame: Some(frame),
        point_size: 5.0,
        colorbar: false,
        ..RenderOptions::default()
    };
    let dark_at = |pts: Vec<Point3>, view: View, up: UpAxis| {
        let opt = RenderOptions {
            view,
            up,
            ..base.clone()
        };
        let im = render::render(&PointCloud::new(pts), &opt).unwrap();
        let (n, cx, cy) = ink_pixels(&im, opt.background);
        assert!(n > 0);
        (cx, cy)
    };
    // z up, front view: +z is up on screen, +x to the right.
    let (_, y) = dark_at(vec![[0.0, 0.0, 0.5]], View::FRONT, UpAxis::Z);
    assert!(y < 90.0, "{y}");
    let (x, _) = dark_at(vec![[0.5, 0.0, 0.0]], View::FRONT, UpAxis::Z);
    assert!(x > 110.0, "{x}");
    // y up: +y is up on screen.
    let (_, y) = dark_at(vec![[0.0, 0.5, 0.0]], View::FRONT, UpAxis::Y);
    assert!(y < 90.0, "{y}");
    // Top view with z up: +y (away from the front camera) is up on screen.
    let (_, y) = dark_at(vec![[0.0, 0.5, 0.0]], View::TOP, UpAxis::Z);
    assert!(y < 90.0, "{y}");
}

#[test]
fn colour_bar_labels_and_bad_inputs() {
    let cloud = PointCloud::new(fibonacci_sphere(5000, [0.0; 3], 1.0));
    let opt = RenderOptions {
        width: 400,
        height: 300,
        color_by: ColorBy::Height,
        ..RenderOptions::default()
    };
    let (im, rep) = render::render_with_report(&cloud, &opt).unwrap();
    let (lo, hi) = rep.range.unwrap();
    assert!(
        (lo + 1.0).abs() < 0.01 && (hi - 1.0).abs() < 0.01,
        "{lo} {hi}"
    );
    // The bar's top is the ramp's bright end, its bottom the dark end.
    let bar: Vec<[u8; 3]> = (0..300)
        .filter_map(|y| im.get(400 - 80, y))
        .filter(|c| *c != [255; 3] && *c != [0; 3])
        .collect();
    assert!(bar.len() > 100, "{}", bar.len());
    assert!(bar[2][1] > 200 && bar[bar.len() - 3][0] < 90);
    // Errors, one line each.
    assert!(render::render(&PointCloud::default(), &opt).is_err());
    let nan = PointCloud::new(vec![[f32::NAN, 0.0, 0.0]]);
    assert!(render::render(&nan, &opt).is_err());
    let bad = |o: RenderOptions| render::render(&cloud, &o).unwrap_err().to_string();
    assert!(
        bad(RenderOptions {
            point_size: 0.0,
            ..opt.clone()
        })
        .contains("point size")
    );
    assert!(
        bad(RenderOptions {
            width: 0,
            ..opt.clone()
        })
        .contains("image size")
    );
    assert!(
        bad(RenderOptions {
            color_by: ColorBy::Attribute("intensity".into()),
            ..opt.clone()
        })
        .contains("intensity")
    );
    assert!(
        bad(RenderOptions {
            color_by: ColorBy::Scalars {
                values: vec![1.0],
                label: "x".into()
            },
            ..opt.clone()
        })
        .contains("colour values")
    );
    // Non-finite points among finite ones are skipped and counted.
    let mut pts = cloud.xyz.clone();
    pts[3] = [f32::INFINITY, 0.0, 0.0];
    let (_, rep) = render::render_with_report(&PointCloud::new(pts), &opt).unwrap();
    assert_eq!(rep.skipped, 1);
    for bad_view in ["side", "1", "1,2,3,4", "0,0,0.5", "nan,0"] {
        assert!(bad_view.parse::<View>().is_err(), "{bad_view}");
    }
    assert_eq!("top".parse::<View>().unwrap(), View::TOP);
}
