//! A bounding-volume hierarchy over triangles: exact closest-point queries (point-to-mesh
//! metrics) and ray casting (the sensor simulator) share one tree.
//!
//! Built top-down with a binned surface-area heuristic (12 bins, leaves of ≤ 4 triangles).
//! Triangles are copied into leaf order so a leaf's corners are contiguous in memory.

use crate::geometry::triangle::{closest_point_on_triangle, ray_triangle};
use crate::geometry::{Point3, TriMesh};
use rayon::prelude::*;

const LEAF_SIZE: usize = 4;
const BINS: usize = 12;

#[derive(Clone, Copy, Debug)]
struct Node {
    lo: Point3,
    hi: Point3,
    /// Leaf: first triangle in `tris`; inner: index of the left child (right = left + 1).
    first: u32,
    /// Triangles in the leaf; 0 for inner nodes.
    count: u32,
}

/// Closest point on the mesh to a query point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClosestHit {
    /// Face index in the source mesh.
    pub face: u32,
    /// Squared Euclidean distance (computed in f64).
    pub dist2: f64,
    /// The closest point on that face.
    pub point: Point3,
}

/// First intersection of a ray with the mesh.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayHit {
    /// Face index in the source mesh.
    pub face: u32,
    /// Ray parameter: the hit is at `origin + t·dir` (a distance when `dir` is unit length).
    pub t: f32,
    /// Barycentric coordinates of the hit on the face: weights (1 − u − v, u, v).
    pub u: f32,
    pub v: f32,
}

/// A BVH over the triangles of a mesh. Immutable once built; queries are `&self` and thread-safe.
pub struct Bvh {
    nodes: Vec<Node>,
    tris: Vec<[Point3; 3]>,
    face_ids: Vec<u32>,
}

#[derive(Clone, Copy)]
struct Aabb {
    lo: Point3,
    hi: Point3,
}

impl Aabb {
    const EMPTY: Aabb = Aabb {
        lo: [f32::INFINITY; 3],
        hi: [f32::NEG_INFINITY; 3],
    };
    fn grow(&mut self, p: Point3) {
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(p[a]);
            self.hi[a] = self.hi[a].max(p[a]);
        }
    }
    fn merge(&mut self, o: &Aabb) {
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(o.lo[a]);
            self.hi[a] = self.hi[a].max(o.hi[a]);
        }
    }
    fn half_area(&self) -> f32 {
        let e = [
            (self.hi[0] - self.lo[0]).max(0.0),
            (self.hi[1] - self.lo[1]).max(0.0),
            (self.hi[2] - self.lo[2]).max(0.0),
        ];
        e[0] * e[1] + e[1] * e[2] + e[2] * e[0]
    }
}

#[inline]
fn box_dist2(p: Point3, lo: Point3, hi: Point3) -> f32 {
    let mut d = 0.0;
    for a in 0..3 {
        let v = (lo[a] - p[a]).max(0.0).max(p[a] - hi[a]);
        d += v * v;
    }
    d
}

#[inline]
fn ray_box(origin: Point3, inv: Point3, lo: Point3, hi: Point3, t_max: f32) -> Option<f32> {
    let mut t0 = 0.0f32;
    let mut t1 = t_max;
    for a in 0..3 {
        let ta = (lo[a] - origin[a]) * inv[a];
        let tb = (hi[a] - origin[a]) * inv[a];
        let (near, far) = if ta <= tb { (ta, tb) } else { (tb, ta) };
        // NaN (0·∞ on a slab boundary) keeps the current interval: max/min ignore NaN.
        // (`intersect` never passes an infinite inverse, see there.)
        t0 = t0.max(near);
        t1 = t1.min(far);
        if t0 > t1 {
            return None;
        }
    }
    Some(t0)
}

struct Build<'a> {
    tris: &'a [[Point3; 3]],
    centroids: Vec<Point3>,
    bounds: Vec<Aabb>,
    order: Vec<u32>,
    nodes: Vec<Node>,
}

impl Build<'_> {
    fn node_bounds(&self, first: usize, count: usize) -> (Aabb, Aabb) {
        let mut b = Aabb::EMPTY;
        let mut cb = Aabb::EMPTY;
        for &t in &self.order[first..first + count] {
            b.merge(&self.bounds[t as usize]);
            cb.grow(self.centroids[t as usize]);
        }
        (b, cb)
    }

    /// Fills node `ni` for `order[first..first + count]`, recursing into its children.
    fn subdivide(&mut self, ni: usize, first: usize, count: usize, depth: usize) {
        let (b, cb) = self.node_bounds(first, count);
        self.nodes[ni] = Node {
            lo: b.lo,
            hi: b.hi,
            first: first as u32,
            count: count as u32,
        };
        if count <= LEAF_SIZE || depth >= 60 {
            return;
        }
        // Binned SAH over the axis of largest centroid extent.
        let ext = [
            cb.hi[0] - cb.lo[0],
            cb.hi[1] - cb.lo[1],
            cb.hi[2] - cb.lo[2],
        ];
        let axis = if ext[0] >= ext[1] && ext[0] >= ext[2] {
            0
        } else if ext[1] >= ext[2] {
            1
        } else {
            2
        };
        let split_mid;
        if ext[axis] <= 0.0 {
            // All centroids coincide: split the range in half.
            split_mid = first + count / 2;
        } else {
            let scale = BINS as f32 / ext[axis];
            let bin_of = |c: Point3| (((c[axis] - cb.lo[axis]) * scale) as usize).min(BINS - 1);
            let mut bin_box = [Aabb::EMPTY; BINS];
            let mut bin_n = [0usize; BINS];
            for &t in &self.order[first..first + count] {
                let bi = bin_of(self.centroids[t as usize]);
                bin_box[bi].merge(&self.bounds[t as usize]);
                bin_n[bi] += 1;
            }
            let mut best = (f32::INFINITY, BINS / 2);
            let mut left_area = [0.0f32; BINS];
            let mut left_n = [0usize; BINS];
            let mut acc = Aabb::EMPTY;
            let mut n = 0;
            for i in 0..BINS - 1 {
                acc.merge(&bin_box[i]);
                n += bin_n[i];
                left_area[i] = acc.half_area();
                left_n[i] = n;
            }
            let mut acc = Aabb::EMPTY;
            let mut n = 0;
            for i in (1..BINS).rev() {
                acc.merge(&bin_box[i]);
                n += bin_n[i];
                let (ln, rn) = (left_n[i - 1], n);
                if ln == 0 || rn == 0 {
                    continue;
                }
                let cost = left_area[i - 1] * ln as f32 + acc.half_area() * rn as f32;
                if cost < best.0 {
                    best = (cost, i);
                }
            }
            let leaf_cost = b.half_area() * count as f32;
            if best.0 >= leaf_cost && count <= 16 {
                return;
            }
            let split_bin = best.1;
            let slice = &mut self.order[first..first + count];
            let mut i = 0;
            let mut j = slice.len();
            while i < j {
                if bin_of(self.centroids[slice[i] as usize]) < split_bin {
                    i += 1;
                } else {
                    j -= 1;
                    slice.swap(i, j);
                }
            }
            split_mid = if i == 0 || i == count {
                first + count / 2
            } else {
                first + i
            };
        }
        let left = self.nodes.len();
        self.nodes.push(self.nodes[ni]);
        self.nodes.push(self.nodes[ni]);
        self.nodes[ni].first = left as u32;
        self.nodes[ni].count = 0;
        self.subdivide(left, first, split_mid - first, depth + 1);
        self.subdivide(left + 1, split_mid, first + count - split_mid, depth + 1);
    }
}

impl Bvh {
    /// Builds the tree over every face of `mesh`.
    pub fn new(mesh: &TriMesh) -> Self {
        let tris: Vec<[Point3; 3]> = (0..mesh.faces.len()).map(|f| mesh.triangle(f)).collect();
        Self::from_triangles(tris)
    }

    /// Builds the tree over explicit triangles (face ids are their positions).
    pub fn from_triangles(tris: Vec<[Point3; 3]>) -> Self {
        let _span = tracing::debug_span!("bvh_build", triangles = tris.len()).entered();
        let n = tris.len();
        let centroids = tris
            .iter()
            .map(|t| {
                [
                    (t[0][0] + t[1][0] + t[2][0]) / 3.0,
                    (t[0][1] + t[1][1] + t[2][1]) / 3.0,
                    (t[0][2] + t[1][2] + t[2][2]) / 3.0,
                ]
            })
            .collect();
        let bounds = tris
            .iter()
            .map(|t| {
                let mut b = Aabb::EMPTY;
                t.iter().for_each(|&p| b.grow(p));
                b
            })
            .collect();
        let mut build = Build {
            tris: &tris,
            centroids,
            bounds,
            order: (0..n as u32).collect(),
            nodes: Vec::with_capacity(2 * n / LEAF_SIZE + 1),
        };
        build.nodes.push(Node {
            lo: [0.0; 3],
            hi: [0.0; 3],
            first: 0,
            count: 0,
        });
        if n > 0 {
            build.subdivide(0, 0, n, 0);
        }
        let sorted: Vec<[Point3; 3]> = build
            .order
            .iter()
            .map(|&i| build.tris[i as usize])
            .collect();
        // Grow every box by a hair so rays grazing a shared edge (which ray_triangle accepts
        // within RAY_EDGE_EPS) are not culled by f32 rounding of the slab test.
        let mut nodes = build.nodes;
        for nd in &mut nodes {
            for a in 0..3 {
                let pad = 1e-6 * (1.0 + nd.lo[a].abs().max(nd.hi[a].abs()));
                nd.lo[a] -= pad;
                nd.hi[a] += pad;
            }
        }
        Bvh {
            nodes,
            tris: sorted,
            face_ids: build.order,
        }
    }

    /// Number of triangles.
    pub fn len(&self) -> usize {
        self.tris.len()
    }

    /// True when the tree holds no triangles.
    pub fn is_empty(&self) -> bool {
        self.tris.is_empty()
    }

    /// The closest point of the mesh to `p`, or `None` for an empty mesh.
    pub fn closest(&self, p: Point3) -> Option<ClosestHit> {
        self.closest_within(p, f64::INFINITY)
    }

    /// The closest point of the mesh to `p` if its squared distance is below `max_dist2`.
    pub fn closest_within(&self, p: Point3, max_dist2: f64) -> Option<ClosestHit> {
        if self.tris.is_empty() {
            return None;
        }
        let mut best: Option<ClosestHit> = None;
        let mut best_d = max_dist2;
        let mut stack = [0u32; 64];
        let mut sp = 1;
        while sp > 0 {
            sp -= 1;
            let node = &self.nodes[stack[sp] as usize];
            if (box_dist2(p, node.lo, node.hi) as f64) >= best_d {
                continue;
            }
            if node.count > 0 {
                let first = node.first as usize;
                for i in first..first + node.count as usize {
                    let [a, b, c] = self.tris[i];
                    let (q, d) = closest_point_on_triangle(p, a, b, c);
                    if d < best_d {
                        best_d = d;
                        best = Some(ClosestHit {
                            face: self.face_ids[i],
                            dist2: d,
                            point: q,
                        });
                    }
                }
            } else {
                let l = node.first as usize;
                let dl = box_dist2(p, self.nodes[l].lo, self.nodes[l].hi);
                let dr = box_dist2(p, self.nodes[l + 1].lo, self.nodes[l + 1].hi);
                // Push the farther child first so the nearer one is visited next.
                let (near, far) = if dl <= dr { (l, l + 1) } else { (l + 1, l) };
                stack[sp] = far as u32;
                stack[sp + 1] = near as u32;
                sp += 2;
            }
        }
        best
    }

    /// [`Bvh::closest`] for many points, in parallel.
    pub fn closest_batch(&self, points: &[Point3]) -> Vec<Option<ClosestHit>> {
        points.par_iter().map(|&p| self.closest(p)).collect()
    }

    /// The first hit of the ray `origin + t·dir`, `0 < t < t_max`.
    pub fn intersect(&self, origin: Point3, dir: Point3, t_max: f32) -> Option<RayHit> {
        if self.tris.is_empty() {
            return None;
        }
        // A zero direction component would give 0·∞ = NaN on a slab boundary; a tiny
        // stand-in keeps the slab test exact (a finite, huge inverse).
        let nz = |d: f32| if d == 0.0 { 1e-30 } else { d };
        let inv = [1.0 / nz(dir[0]), 1.0 / nz(dir[1]), 1.0 / nz(dir[2])];
        let mut best: Option<RayHit> = None;
        let mut t_best = t_max;
        let root = &self.nodes[0];
        let t_root = ray_box(origin, inv, root.lo, root.hi, t_best)?;
        // Each entry carries the ray's entry distance into its box, tested once when pushed:
        // a popped node is skipped if a closer hit was found meanwhile.
        let mut stack = [(0u32, 0.0f32); 64];
        stack[0] = (0, t_root);
        let mut sp = 1;
        while sp > 0 {
            sp -= 1;
            let (ni, t_entry) = stack[sp];
            if t_entry > t_best {
                continue;
            }
            let node = &self.nodes[ni as usize];
            if node.count > 0 {
                let first = node.first as usize;
                for i in first..first + node.count as usize {
                    let [a, b, c] = self.tris[i];
                    if let Some((t, u, v)) = ray_triangle(origin, dir, a, b, c, 1e-6, t_best) {
                        t_best = t;
                        best = Some(RayHit {
                            face: self.face_ids[i],
                            t,
                            u,
                            v,
                        });
                    }
                }
            } else {
                let l = node.first as usize;
                let tl = ray_box(origin, inv, self.nodes[l].lo, self.nodes[l].hi, t_best);
                let tr = ray_box(
                    origin,
                    inv,
                    self.nodes[l + 1].lo,
                    self.nodes[l + 1].hi,
                    t_best,
                );
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b {
                            ((l, a), (l + 1, b))
                        } else {
                            ((l + 1, b), (l, a))
                        };
                        stack[sp] = (far.0 as u32, far.1);
                        stack[sp + 1] = (near.0 as u32, near.1);
                        sp += 2;
                    }
                    (Some(a), None) => {
                        stack[sp] = (l as u32, a);
                        sp += 1;
                    }
                    (None, Some(b)) => {
                        stack[sp] = ((l + 1) as u32, b);
                        sp += 1;
                    }
                    (None, None) => {}
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::triangle::point_triangle_dist2;
    use crate::util::Rng;

    fn random_mesh(nf: usize, seed: u64) -> TriMesh {
        let mut r = Rng::new(seed);
        let mut v = Vec::new();
        let mut f = Vec::new();
        for i in 0..nf {
            let c = [r.range(-1.0, 1.0), r.range(-1.0, 1.0), r.range(-1.0, 1.0)];
            for _ in 0..3 {
                v.push([
                    (c[0] + r.range(-0.1, 0.1)) as f32,
                    (c[1] + r.range(-0.1, 0.1)) as f32,
                    (c[2] + r.range(-0.1, 0.1)) as f32,
                ]);
            }
            f.push([3 * i as u32, 3 * i as u32 + 1, 3 * i as u32 + 2]);
        }
        TriMesh::new(v, f).unwrap()
    }

    #[test]
    fn closest_equals_brute_force() {
        let mesh = random_mesh(3000, 11);
        let bvh = Bvh::new(&mesh);
        let mut r = Rng::new(12);
        for _ in 0..300 {
            let p = [
                r.range(-1.5, 1.5) as f32,
                r.range(-1.5, 1.5) as f32,
                r.range(-1.5, 1.5) as f32,
            ];
            let brute = (0..mesh.faces.len())
                .map(|fi| {
                    let [a, b, c] = mesh.triangle(fi);
                    point_triangle_dist2(p, a, b, c)
                })
                .fold(f64::INFINITY, f64::min);
            let hit = bvh.closest(p).unwrap();
            assert!(
                (hit.dist2 - brute).abs() <= 1e-12 * brute.max(1.0),
                "{} vs {}",
                hit.dist2,
                brute
            );
            let [a, b, c] = mesh.triangle(hit.face as usize);
            assert!((point_triangle_dist2(p, a, b, c) - brute).abs() < 1e-12);
        }
    }

    #[test]
    fn ray_equals_brute_force() {
        let mesh = random_mesh(2000, 21);
        let bvh = Bvh::new(&mesh);
        let mut r = Rng::new(22);
        let mut hits = 0;
        for _ in 0..500 {
            let o = [0.0f32, 0.0, 0.0];
            let d = r.unit_vector();
            let d = [d[0] as f32, d[1] as f32, d[2] as f32];
            let brute = (0..mesh.faces.len())
                .filter_map(|fi| {
                    let [a, b, c] = mesh.triangle(fi);
                    ray_triangle(o, d, a, b, c, 1e-6, 100.0).map(|h| h.0)
                })
                .fold(f32::INFINITY, f32::min);
            match bvh.intersect(o, d, 100.0) {
                Some(h) => {
                    hits += 1;
                    assert!((h.t - brute).abs() < 1e-6);
                }
                None => assert!(brute.is_infinite()),
            }
        }
        assert!(hits > 50);
    }

    #[test]
    fn rays_along_shared_edges_and_axes_are_not_lost() {
        // A tessellated plane z = 0: rays from above along the grid lines (direction
        // components exactly zero, hits exactly on shared edges and vertices) must all hit.
        let mesh = crate::geometry::primitives::plane(400.0, 4);
        let bvh = Bvh::new(&mesh);
        for k in 0..360 {
            for el in [-10.0f64, -20.0, -35.0] {
                let (az, e) = ((k as f64).to_radians(), el.to_radians());
                let d = [
                    (e.cos() * az.cos()) as f32,
                    (e.cos() * az.sin()) as f32,
                    e.sin() as f32,
                ];
                let h = bvh.intersect([0.0, 0.0, 2.0], d, 120.0);
                let expect = 2.0 / (-e).sin();
                assert!(
                    h.is_some_and(|h| (h.t as f64 - expect).abs() < 1e-4),
                    "az {k} el {el}: {h:?}"
                );
            }
        }
    }

    #[test]
    fn empty_mesh_answers_nothing() {
        let bvh = Bvh::new(&TriMesh::default());
        assert!(bvh.closest([0.0; 3]).is_none());
        assert!(bvh.intersect([0.0; 3], [1.0, 0.0, 0.0], 10.0).is_none());
    }
}
