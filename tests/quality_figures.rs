//! `gpcd bench-quality --figures`: the strip and histogram writers on a tiny synthetic
//! score-denoise layout (a torus: mesh, Poisson-disk GT, Gaussian-noisy input).

use gpcd::bench::quality::{self, FigureOptions, QualityConfig};
use gpcd::denoise::MethodSpec;
use gpcd::geometry::{PointCloud, primitives, sampling};
use gpcd::render::Image;
use gpcd::render::figure::colorbar_panel;
use std::path::{Path, PathBuf};

const N: usize = 2000;
const PANEL: u32 = 96;

/// Writes the layout under `root`; returns the root.
fn layout(root: &Path) -> PathBuf {
    let mesh = primitives::torus(0.7, 0.3, 48, 24);
    let gt = sampling::poisson_disk(&mesh, N, 1).unwrap();
    let mut noisy = gt.clone();
    gpcd::noise::add_noise(&mut noisy, gpcd::noise::NoiseKind::Gaussian, 0.02, 2);
    let dirs = [
        root.join("PUNet/meshes/test"),
        root.join(format!("PUNet/pointclouds/test/{N}_poisson")),
        root.join(format!("examples/PUNet_{N}_poisson_0.02")),
    ];
    for d in &dirs {
        std::fs::create_dir_all(d).unwrap();
    }
    gpcd::io::write_mesh(&dirs[0].join("torus.off"), &mesh).unwrap();
    gpcd::io::write_cloud(&dirs[1].join("torus.xyz"), &PointCloud::new(gt)).unwrap();
    gpcd::io::write_cloud(&dirs[2].join("torus.xyz"), &PointCloud::new(noisy)).unwrap();
    root.to_path_buf()
}

fn config(data: PathBuf, fig: PathBuf) -> QualityConfig {
    QualityConfig {
        resolutions: vec![N as u32],
        noises: vec!["0.02".into()],
        figures: Some(FigureOptions {
            dir: fig,
            panel: PANEL,
        }),
        ..QualityConfig::new(
            data,
            MethodSpec::parse_list("laplacian:k=8,bilateral").unwrap(),
        )
    }
}

/// Decoded PNG: width, height, RGB bytes.
fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut r = png::Decoder::new(std::io::BufReader::new(f))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

#[test]
fn figures_have_the_layout_size_ink_in_every_panel_and_stable_bytes() {
    let root = std::env::temp_dir().join(format!("gpcd-qfig-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let data = layout(&root.join("data"));
    let results = quality::run(&config(data.clone(), root.join("fig-a")), |_| {}).unwrap();
    assert_eq!(results.len(), 2);

    let strip = root.join(format!("fig-a/torus_{N}_0.02.png"));
    let (w, h, rgb) = decode(&strip);
    // noisy, GT, laplacian, bilateral, colour bar; 4-pixel gaps; caption row above.
    let bar_w = colorbar_panel(PANEL, 0.0, 1.0).unwrap().width;
    let caption_h = Image::text_height(1) + 8;
    assert_eq!((w, h), (4 * PANEL + bar_w + 4 * 4, PANEL + caption_h));
    // Every point panel shows the torus: many non-white pixels inside its square.
    for p in 0..4u32 {
        let x0 = p * (PANEL + 4);
        let ink = (caption_h..h)
            .flat_map(|y| (x0..x0 + PANEL).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let i = 3 * (y * w + x) as usize;
                rgb[i..i + 3] != [255, 255, 255]
            })
            .count();
        assert!(
            ink > (PANEL * PANEL / 10) as usize,
            "panel {p}: {ink} ink pixels"
        );
    }
    assert!(std::fs::metadata(&strip).unwrap().len() < 300_000);

    let (hw, hh, _) = decode(&root.join("fig-a/seconds-per-cloud.png"));
    assert_eq!((hw, hh), (480, 2 * 200 + 6));

    // Same inputs, second run: identical strip bytes (timings differ, pictures must not).
    quality::run(&config(data, root.join("fig-b")), |_| {}).unwrap();
    let a = std::fs::read(&strip).unwrap();
    let b = std::fs::read(root.join(format!("fig-b/torus_{N}_0.02.png"))).unwrap();
    assert!(a == b, "strip bytes differ between identical runs");

    // The writer alone refuses an empty GT with an error, not a panic.
    let opt = FigureOptions {
        dir: root.join("fig-c"),
        panel: PANEL,
    };
    assert!(quality::write_strip(&opt, "x", "x", &[[0.0; 3]], &[], &[]).is_err());
    assert!(quality::write_seconds_histogram(&opt, &[]).is_err());
    let _ = std::fs::remove_dir_all(&root);
}
