//! Surface sampling of meshes: area-weighted random sampling and Poisson-disk (blue-noise)
//! sampling to an exact point count by weighted sample elimination (Yuksel 2015).
//!
//! Both are seeded and reproducible: random numbers come from [`Rng::stream`] per fixed-size
//! chunk of samples, so the output does not depend on the rayon thread count.

use crate::error::{Error, Result};
use crate::geometry::{KnnIndex, Point3, TriMesh, dist2};
use crate::util::Rng;
use crate::util::heap::IndexedMaxHeap;
use rayon::prelude::*;

/// Samples drawn from one RNG stream (fixed, so results do not depend on the thread count).
const CHUNK: usize = 4096;

/// Largest sample count accepted (2²⁸ points ≈ 4 GiB with face ids): larger requests are an
/// error instead of an allocation failure.
pub const MAX_SAMPLES: usize = 1 << 28;

/// Oversampling factor of the dense random sample that Poisson-disk elimination starts from.
pub const POISSON_OVERSAMPLING: usize = 5;

/// Weight exponent α = 8 of sample elimination (Yuksel's default), applied as three squarings.
#[inline]
fn pow8(x: f64) -> f64 {
    let x2 = x * x;
    let x4 = x2 * x2;
    x4 * x4
}
/// Weight-limiting constants β, γ (Yuksel's defaults): r_min = r_max·β·(1 − (N/M)^γ).
const BETA: f64 = 0.65;
const GAMMA: f64 = 1.5;

/// Checks that `mesh` can be sampled ([`TriMesh::check`] and a positive total area). Returns the cumulative face areas (f64).
fn cumulative_areas(mesh: &TriMesh) -> Result<Vec<f64>> {
    mesh.check("mesh")?;
    let mut cum = Vec::with_capacity(mesh.faces.len());
    let mut total = 0.0f64;
    for fi in 0..mesh.faces.len() {
        total += face_area64(mesh.triangle(fi));
        cum.push(total);
    }
    if total.is_nan() || total <= 0.0 || !total.is_finite() {
        return Err(Error::invalid(
            "mesh",
            format!("total surface area is {total} (every face is degenerate)"),
        ));
    }
    Ok(cum)
}

/// Triangle area in f64.
fn face_area64(t: [Point3; 3]) -> f64 {
    let a = t[0].map(f64::from);
    let b = t[1].map(f64::from);
    let c = t[2].map(f64::from);
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let n = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
}

/// Fills `pts`/`faces` (one chunk) from its RNG stream.
fn sample_chunk(mesh: &TriMesh, cum: &[f64], rng: &mut Rng, pts: &mut [Point3], faces: &mut [u32]) {
    let total = cum[cum.len() - 1];
    for (p, f) in pts.iter_mut().zip(faces.iter_mut()) {
        let u = rng.uniform() * total;
        // First face whose cumulative area exceeds u: zero-area faces are never chosen.
        let fi = cum.partition_point(|&c| c <= u).min(cum.len() - 1);
        let [a, b, c] = mesh.triangle(fi);
        // Uniform barycentrics: (1 − √r1, √r1(1 − r2), √r1·r2).
        let s = rng.uniform().sqrt();
        let r2 = rng.uniform();
        let (wa, wb, wc) = (1.0 - s, s * (1.0 - r2), s * r2);
        for k in 0..3 {
            p[k] = (wa * a[k] as f64 + wb * b[k] as f64 + wc * c[k] as f64) as f32;
        }
        *f = fi as u32;
    }
}

/// `n` points uniformly distributed over the surface (area-weighted face choice, uniform
/// barycentrics), with the face index of each sample.
///
/// Points are in the mesh's own frame. Reproducible from `seed` and independent of the
/// thread count. Fails for a mesh with no faces, invalid indices, non-finite vertices or zero
/// total area; `n = 0` gives empty vectors.
pub fn sample_area_weighted(
    mesh: &TriMesh,
    n: usize,
    seed: u64,
) -> Result<(Vec<Point3>, Vec<u32>)> {
    let _span = tracing::debug_span!("sample_area_weighted", faces = mesh.faces.len(), n).entered();
    if n > MAX_SAMPLES {
        return Err(Error::invalid(
            "points",
            format!("{n} is more than the {MAX_SAMPLES} a sample may hold"),
        ));
    }
    let cum = cumulative_areas(mesh)?;
    let mut pts = vec![[0.0f32; 3]; n];
    let mut faces = vec![0u32; n];
    pts.par_chunks_mut(CHUNK)
        .zip(faces.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(ci, (p, f))| {
            let mut rng = Rng::stream(seed, ci as u64);
            sample_chunk(mesh, &cum, &mut rng, p, f);
        });
    Ok((pts, faces))
}

/// The Poisson-disk radius r_max for `n` points on a surface of area `area`: the spacing of
/// the densest packing (hexagonal), r_max = √(A / (2√3·n)).
pub fn poisson_radius(area: f64, n: usize) -> f64 {
    (area / (2.0 * 3f64.sqrt() * n.max(1) as f64)).sqrt()
}

/// Exactly `n` points with Poisson-disk (blue-noise) spacing over the surface, by weighted
/// sample elimination from a denser area-weighted sample.
///
/// A random sample of `POISSON_OVERSAMPLING · n` points is thinned by repeatedly removing the
/// sample with the largest weight w_i = Σ_j (1 − d̂_ij / 2r_max)^8 over neighbours closer than
/// 2r_max (d̂ = max(d, r_min), weight limiting), updating its neighbours' weights in an
/// indexed max-heap. Output is in the mesh's own frame, in the order of the dense sample.
/// Reproducible from `seed`, independent of the thread count.
pub fn poisson_disk(mesh: &TriMesh, n: usize, seed: u64) -> Result<Vec<Point3>> {
    let _span = tracing::debug_span!("poisson_disk", faces = mesh.faces.len(), n).entered();
    let cum = cumulative_areas(mesh)?;
    if n == 0 {
        return Ok(Vec::new());
    }
    let m = n
        .checked_mul(POISSON_OVERSAMPLING)
        .filter(|&m| m <= MAX_SAMPLES)
        .ok_or_else(|| {
            Error::invalid(
                "points",
                format!(
                    "{n} is too many: Poisson-disk sampling draws {POISSON_OVERSAMPLING}× that, at most {MAX_SAMPLES}"
                ),
            )
        })?;
    let (dense, _) = sample_area_weighted(mesh, m, seed)?;
    let area = cum[cum.len() - 1];
    Ok(eliminate(&dense, n, area))
}

/// Weighted sample elimination of `samples` (on a surface of area `area`) down to `n` points.
fn eliminate(samples: &[Point3], n: usize, area: f64) -> Vec<Point3> {
    let m = samples.len();
    if n >= m {
        return samples.to_vec();
    }
    let r_max = poisson_radius(area, n);
    let d_max = 2.0 * r_max;
    let r_min = r_max * BETA * (1.0 - (n as f64 / m as f64).powf(GAMMA));
    let weight = |d2: f32| -> f64 {
        let d = (d2 as f64).sqrt().max(r_min);
        pow8((1.0 - d / d_max).max(0.0))
    };

    // Neighbour lists (CSR) within 2·r_max, built per chunk in parallel.
    let index = KnnIndex::new(samples);
    let query_r2 = (d_max * d_max) as f32;
    let parts: Vec<(Vec<u32>, Vec<u32>)> = samples
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(ci, chunk)| {
            let mut counts = Vec::with_capacity(chunk.len());
            let mut idx = Vec::with_capacity(chunk.len() * 24);
            for (j, p) in chunk.iter().enumerate() {
                let i = (ci * CHUNK + j) as u32;
                let before = idx.len();
                idx.extend(
                    index
                        .within(p, query_r2)
                        .into_iter()
                        .filter(|&(k, d2)| k != i && (d2 as f64) < d_max * d_max)
                        .map(|(k, _)| k),
                );
                counts.push((idx.len() - before) as u32);
            }
            (counts, idx)
        })
        .collect();
    let mut offsets = Vec::with_capacity(m + 1);
    offsets.push(0usize);
    let mut nbr = Vec::with_capacity(parts.iter().map(|p| p.1.len()).sum());
    for (counts, idx) in parts {
        for c in counts {
            offsets.push(offsets[offsets.len() - 1] + c as usize);
        }
        nbr.extend(idx);
    }

    let w: Vec<f64> = (0..m)
        .into_par_iter()
        .map(|i| {
            nbr[offsets[i]..offsets[i + 1]]
                .iter()
                .map(|&k| weight(dist2(samples[i], samples[k as usize])))
                .sum()
        })
        .collect();
    let mut heap = IndexedMaxHeap::new(w);
    let mut alive = vec![true; m];
    let mut remaining = m;
    while remaining > n {
        let Some(i) = heap.pop() else { break };
        alive[i] = false;
        remaining -= 1;
        for &k in &nbr[offsets[i]..offsets[i + 1]] {
            let k = k as usize;
            if alive[k] {
                let dw = weight(dist2(samples[i], samples[k]));
                heap.lower(k, heap.key(k) - dw);
            }
        }
    }
    samples
        .iter()
        .zip(&alive)
        .filter_map(|(p, &a)| a.then_some(*p))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::primitives::{cuboid, icosphere, torus};
    use crate::geometry::{Bvh, knn};

    fn nn_dists(p: &[Point3]) -> Vec<f64> {
        let nb = knn::knn_self(p, 1, false);
        nb.dist2.iter().map(|&d| (d as f64).sqrt()).collect()
    }

    #[test]
    fn area_weighted_hits_faces_in_proportion_to_area() {
        // Box with faces of areas 4·(hx·hy), 4·(hy·hz), 4·(hx·hz) for the three axis pairs.
        let mesh = cuboid([1.0, 0.5, 0.25]);
        let n = 200_000;
        let (pts, faces) = sample_area_weighted(&mesh, n, 3).unwrap();
        assert_eq!(pts.len(), n);
        let total = mesh.area();
        let mut count = vec![0usize; mesh.faces.len()];
        for &f in &faces {
            count[f as usize] += 1;
        }
        for fi in 0..mesh.faces.len() {
            let p = mesh.face_area(fi) as f64 / total;
            let sd = (p * (1.0 - p) / n as f64).sqrt();
            let got = count[fi] as f64 / n as f64;
            assert!((got - p).abs() < 5.0 * sd, "face {fi}: {got} vs {p}");
        }
        // Every sample lies on its face.
        for (p, &f) in pts.iter().zip(&faces).step_by(101) {
            let [a, b, c] = mesh.triangle(f as usize);
            let d = crate::geometry::triangle::point_triangle_dist2(*p, a, b, c);
            assert!(d < 1e-12, "{d}");
        }
    }

    #[test]
    fn area_weighted_barycentrics_are_uniform() {
        // One right triangle (0,0)-(1,0)-(0,1): mean = centroid (1/3, 1/3), E[x²] = 1/6,
        // and a quarter of the mass lies in the corner triangle x + y < 1/2.
        let mesh = TriMesh::new(
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            vec![[0, 1, 2]],
        )
        .unwrap();
        let n = 200_000;
        let (pts, _) = sample_area_weighted(&mesh, n, 11).unwrap();
        let mx = pts.iter().map(|p| p[0] as f64).sum::<f64>() / n as f64;
        let my = pts.iter().map(|p| p[1] as f64).sum::<f64>() / n as f64;
        let mxx = pts.iter().map(|p| (p[0] as f64).powi(2)).sum::<f64>() / n as f64;
        let corner = pts.iter().filter(|p| p[0] + p[1] < 0.5).count() as f64 / n as f64;
        assert!((mx - 1.0 / 3.0).abs() < 0.003, "{mx}");
        assert!((my - 1.0 / 3.0).abs() < 0.003, "{my}");
        assert!((mxx - 1.0 / 6.0).abs() < 0.002, "{mxx}");
        assert!((corner - 0.25).abs() < 0.005, "{corner}");
    }

    #[test]
    fn sampling_is_reproducible_and_thread_count_independent() {
        let mesh = torus(1.0, 0.3, 40, 20);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let a = sample_area_weighted(&mesh, 20_000, 9).unwrap();
        let b = one.install(|| sample_area_weighted(&mesh, 20_000, 9).unwrap());
        assert_eq!(a, b);
        let c = sample_area_weighted(&mesh, 20_000, 10).unwrap();
        assert_ne!(a.0, c.0);
        let pa = poisson_disk(&mesh, 3000, 5).unwrap();
        let pb = one.install(|| poisson_disk(&mesh, 3000, 5).unwrap());
        assert_eq!(pa, pb);
        assert_ne!(pa, poisson_disk(&mesh, 3000, 6).unwrap());
    }

    #[test]
    fn poisson_disk_has_exact_count_and_spacing() {
        let mesh = icosphere(1.0, 4);
        let n = 10_000;
        let pd = poisson_disk(&mesh, n, 1).unwrap();
        assert_eq!(pd.len(), n);
        let (rnd, _) = sample_area_weighted(&mesh, n, 1).unwrap();
        let r_max = poisson_radius(mesh.area(), n);
        let dp = nn_dists(&pd);
        let dr = nn_dists(&rnd);
        let min_p = dp.iter().copied().fold(f64::INFINITY, f64::min);
        let min_r = dr.iter().copied().fold(f64::INFINITY, f64::min);
        let mean_p = dp.iter().sum::<f64>() / n as f64;
        let mean_r = dr.iter().sum::<f64>() / n as f64;
        // Blue noise: no close pairs (random sampling has many), and a larger spacing. The
        // hexagonal packing spacing is 2·r_max; elimination reaches ≈ 0.6 of it (measured 1.26 r_max).
        assert!(min_p > r_max, "min {min_p} vs r_max {r_max}");
        assert!(min_p > 10.0 * min_r, "{min_p} vs random {min_r}");
        assert!(mean_p > 1.4 * mean_r, "{mean_p} vs {mean_r}");
        // Every point is on the surface.
        let bvh = Bvh::new(&mesh);
        for p in pd.iter().step_by(37) {
            assert!(bvh.closest(*p).unwrap().dist2 < 1e-12);
        }
    }

    #[test]
    fn bad_meshes_are_errors() {
        assert!(matches!(
            sample_area_weighted(&TriMesh::default(), 10, 0),
            Err(Error::Empty { .. })
        ));
        let flat = TriMesh {
            vertices: vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
            faces: vec![[0, 1, 2]],
        };
        assert!(matches!(
            poisson_disk(&flat, 10, 0),
            Err(Error::InvalidArgument { .. })
        ));
        let bad = TriMesh {
            vertices: vec![[0.0; 3], [1.0, 0.0, 0.0]],
            faces: vec![[0, 1, 2]],
        };
        assert!(matches!(
            sample_area_weighted(&bad, 10, 0),
            Err(Error::Mismatch(_))
        ));
        let nan = TriMesh {
            vertices: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, f32::NAN, 0.0]],
            faces: vec![[0, 1, 2]],
        };
        assert!(matches!(
            poisson_disk(&nan, 10, 0),
            Err(Error::NonFinite { .. })
        ));
        assert!(poisson_disk(&icosphere(1.0, 1), 0, 0).unwrap().is_empty());
        assert!(poisson_disk(&icosphere(1.0, 1), usize::MAX / 2, 0).is_err());
        assert!(poisson_disk(&icosphere(1.0, 1), MAX_SAMPLES, 0).is_err());
        assert!(matches!(
            sample_area_weighted(&icosphere(1.0, 1), usize::MAX, 0),
            Err(Error::InvalidArgument { .. })
        ));
    }
}
