#!/usr/bin/env python3
"""Surface-reconstruction check: ball pivoting and screened Poisson (Open3D) on the outputs
of denoising methods, scored against the ground-truth meshes.

For each method folder and each shape NAME.xyz with a mesh NAME.off in --mesh-dir:
  1. normalise the points with the GT mesh vertices' transform (bounding-box centre, max
     norm — the P2M convention of shared/spec/metrics.md), so all numbers are in the unit
     frame;
  2. estimate normals (k = 30 PCA) and orient them consistently (tangent-plane MST, k = 15);
  3. reconstruct: screened Poisson (depth 8, vertices below the 5 % density quantile
     trimmed) and ball pivoting (radii 1, 2, 4 × the mean NN distance);
  4. sample 50 000 points uniformly on the reconstruction R and on the GT mesh G (seeded)
     and report
       mesh P2M  = mean d(R→G)² + mean d(G→R)²   (exact point–triangle distances; ×1e4 in
                   the tables, like the papers' P2M),
       hole area = fraction of G's area farther than 0.03 (3 % of the radius) from R — the
                   surface the reconstruction missed (ball pivoting leaves holes where the
                   points are sparse or noisy; Poisson closes them, badly, far from data),
       faces     = triangle count of R.
Writes OUT.tsv (one row per method, shape, reconstructor) and prints means per method.

    python reconstruct.py --mesh-dir MESHES --out OUT.tsv [--shapes a,b] NAME=DIR [...]
"""
import argparse
import os
import sys

import numpy as np


def norm_of(v):
    c = (v.max(0) + v.min(0)) / 2
    s = np.linalg.norm(v - c, axis=1).max()
    return c, s


def distance_to(mesh, pts):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy().astype(np.float64)


def sample(mesh, n, seed):
    import open3d as o3d

    o3d.utility.random.seed(seed)
    return np.asarray(mesh.sample_points_uniformly(number_of_points=n).points)


def reconstructions(x):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    pc.orient_normals_consistent_tangent_plane(15)
    out = {}
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=8)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, 0.05))
    out["poisson"] = mesh
    nn = np.asarray(pc.compute_nearest_neighbor_distance()).mean()
    radii = o3d.utility.DoubleVector([nn, 2 * nn, 4 * nn])
    out["bpa"] = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pc, radii)
    return out


def main():
    import open3d as o3d

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh-dir", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--shapes", default="")
    ap.add_argument("--samples", type=int, default=50_000)
    ap.add_argument("--hole-threshold", type=float, default=0.03)
    ap.add_argument("methods", nargs="+", help="NAME=DIR")
    a = ap.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    want = {s for s in a.shapes.split(",") if s}
    rows = []
    for spec in a.methods:
        name, _, d = spec.partition("=")
        for f in sorted(os.listdir(d)):
            shape = f[:-4]
            if not f.endswith(".xyz") or (want and shape not in want):
                continue
            mp = os.path.join(a.mesh_dir, shape + ".off")
            if not os.path.exists(mp):
                continue
            gt = o3d.io.read_triangle_mesh(mp)
            v = np.asarray(gt.vertices)
            c, s = norm_of(v)
            gt.vertices = o3d.utility.Vector3dVector((v - c) / s)
            g = sample(gt, a.samples, 1)
            x = (np.loadtxt(os.path.join(d, f), ndmin=2)[:, :3] - c) / s
            for rec, m in reconstructions(x).items():
                if len(m.triangles) == 0:
                    rows.append((name, shape, rec, float("nan"), 1.0, 0))
                    continue
                r = sample(m, a.samples, 2)
                d_rg = distance_to(gt, r)
                d_gr = distance_to(m, g)
                p2m = (d_rg**2).mean() + (d_gr**2).mean()
                hole = float((d_gr > a.hole_threshold).mean())
                rows.append((name, shape, rec, p2m, hole, len(m.triangles)))
                print(f"{name:14} {shape:14} {rec:8} P2Mx1e4 {p2m * 1e4:8.3f}  hole {hole * 100:6.2f} %  faces {len(m.triangles)}", flush=True)
    with open(a.out, "w") as t:
        t.write("method\tshape\treconstruction\tmesh_p2m\thole_fraction\tfaces\n")
        for r in rows:
            t.write("\t".join(str(v) for v in r) + "\n")
    print("\nmethod\treconstruction\tshapes\tmesh P2M x1e4\thole area %")
    for name in dict.fromkeys(r[0] for r in rows):
        for rec in ("poisson", "bpa"):
            sel = [r for r in rows if r[0] == name and r[2] == rec]
            p = np.nanmean([r[3] for r in sel]) * 1e4
            h = np.mean([r[4] for r in sel]) * 100
            print(f"{name}\t{rec}\t{len(sel)}\t{p:.3f}\t{h:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
