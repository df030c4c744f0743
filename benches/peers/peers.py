#!/usr/bin/env python3
"""Runs the peers' point-cloud filters (Open3D, CGAL, PCL) on exactly the given inputs.

Each input INPUT.xyz (whitespace-separated x y z per line) is filtered by every selected
peer and written to OUT/<peer>/<INPUT's file name>, so a folder per peer mirrors the input
list and can be scored like any method's output folder (`score.py`, `gpcd eval`,
`gpcd bench-quality`). Seconds per cloud (filter only, no file I/O) go to
OUT/<peer>/timings.tsv.

Length parameters are set relative to each cloud's bounding radius R (bounding-box centre,
max norm — the metrics' normalisation), so the peers behave the same in any unit; the
values are the libraries' documented defaults for unit-size data, stated per peer below.

    benches/peers/.venv/bin/python benches/peers/peers.py --out OUT in1.xyz in2.xyz ...
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

PEERS = {}


def peer(name, about):
    def deco(f):
        PEERS[name] = (f, about)
        return f

    return deco


def bounding_radius(x):
    c = (x.max(0) + x.min(0)) / 2.0
    return float(np.linalg.norm(x - c, axis=1).max())


def o3d_cloud(x):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x))


@peer("o3d-bilateral", "Open3D PointCloud.smooth_bilateral, hybrid search r=0.05R max_nn=30, sigma_s=sigma_r=0.05R (Open3D defaults at R=1)")
def o3d_bilateral(x):
    import open3d as o3d

    r = 0.05 * bounding_radius(x)
    pc = o3d_cloud(x)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    out = pc.smooth_bilateral(o3d.geometry.KDTreeSearchParamHybrid(radius=r, max_nn=30), sigma_s=r, sigma_r=r)
    return np.asarray(out.points)


@peer("o3d-mls", "Open3D PointCloud.smooth_mls (weighted PCA plane projection), hybrid search r=0.05R max_nn=30")
def o3d_mls(x):
    import open3d as o3d

    r = 0.05 * bounding_radius(x)
    out = o3d_cloud(x).smooth_mls(o3d.geometry.KDTreeSearchParamHybrid(radius=r, max_nn=30))
    return np.asarray(out.points)


def cgal_point_set(x):
    from CGAL.CGAL_Kernel import Point_3
    from CGAL.CGAL_Point_set_3 import Point_set_3

    ps = Point_set_3()
    ps.reserve(len(x))
    for p in x:
        ps.insert(Point_3(float(p[0]), float(p[1]), float(p[2])))
    return ps


def cgal_array(ps):
    return np.array([[p.x(), p.y(), p.z()] for p in ps.points()], dtype=np.float64)


@peer("cgal-jet", "CGAL jet_smooth_point_set, k=24 (CGAL's default for real-life point sets), degree 2")
def cgal_jet(x):
    import CGAL.CGAL_Point_set_processing_3 as psp

    ps = cgal_point_set(x)
    psp.jet_smooth_point_set(ps, 24)
    return cgal_array(ps)


@peer("cgal-bilateral", "CGAL bilateral_smooth_point_set, jet normals k=24, k=24, sharpness_angle=25, 3 iterations")
def cgal_bilateral(x):
    import CGAL.CGAL_Point_set_processing_3 as psp

    ps = cgal_point_set(x)
    ps.add_normal_map()
    psp.jet_estimate_normals(ps, 24)
    for _ in range(3):
        psp.bilateral_smooth_point_set(ps, 24, sharpness_angle=25.0)
    return cgal_array(ps)


@peer("cgal-wlop", "CGAL wlop_simplify_and_regularize_point_set, select_percentage=100 (keeps the count), default radius and 35 iterations")
def cgal_wlop(x):
    from CGAL.CGAL_Point_set_3 import Point_set_3
    import CGAL.CGAL_Point_set_processing_3 as psp

    ps = cgal_point_set(x)
    out = Point_set_3()
    psp.wlop_simplify_and_regularize_point_set(ps, out, select_percentage=100.0)
    return cgal_array(out)


def write_pcd_ascii(path, x):
    with open(path, "w") as f:
        f.write("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n")
        f.write(f"WIDTH {len(x)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(x)}\nDATA ascii\n")
        np.savetxt(f, x, fmt="%.7f")


@peer("pcl-mls", "PCL pcl_mls_smoothing, radius 0.05R, sqr_gauss_param (0.05R)^2, polynomial order 2")
def pcl_mls(x):
    import open3d as o3d

    exe = shutil.which("pcl_mls_smoothing")
    if exe is None:
        raise RuntimeError("pcl_mls_smoothing not found (apt-get install pcl-tools)")
    r = 0.05 * bounding_radius(x)
    with tempfile.TemporaryDirectory() as d:
        src, dst = os.path.join(d, "in.pcd"), os.path.join(d, "out.pcd")
        write_pcd_ascii(src, x)
        t = time.perf_counter()
        subprocess.run(
            [exe, src, dst, "-radius", str(r), "-sqr_gauss_param", str(r * r), "-polynomial_order", "2"],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        # The tool's own time (process start and PCD I/O included: it cannot be separated).
        pcl_mls.last_seconds = time.perf_counter() - t
        out = np.asarray(o3d.io.read_point_cloud(dst).points)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="*", help="input .xyz files")
    ap.add_argument("--out", help="output folder (one sub-folder per peer)")
    ap.add_argument("--peers", default=",".join(PEERS), help="comma-separated subset (default: all)")
    ap.add_argument("--list", action="store_true", help="list the peers and exit")
    ap.add_argument("--force", action="store_true", help="recompute outputs that already exist (default: resume)")
    a = ap.parse_args()
    if a.list:
        for k, (_, about) in PEERS.items():
            print(f"{k:15} {about}")
        return 0
    if not a.out or not a.inputs:
        ap.error("need --out and at least one input")
    chosen = [p.strip() for p in a.peers.split(",") if p.strip()]
    unknown = [p for p in chosen if p not in PEERS]
    if unknown:
        print(f"error: unknown peer(s) {unknown}; known: {list(PEERS)}", file=sys.stderr)
        return 2
    names = [os.path.basename(p) for p in a.inputs]
    if len(set(names)) != len(names):
        print("error: input file names must be unique (outputs are named after them)", file=sys.stderr)
        return 2
    status = 0
    for name in chosen:
        f, _ = PEERS[name]
        od = os.path.join(a.out, name)
        os.makedirs(od, exist_ok=True)
        rows = []
        tpath = os.path.join(od, "timings.tsv")
        done = {}
        if os.path.exists(tpath) and not a.force:
            for line in open(tpath).read().splitlines()[1:]:
                r = line.split("\t")
                if len(r) >= 4 and r[1] != "nan" and os.path.exists(os.path.join(od, r[0])):
                    done[r[0]] = tuple(r[:4]) + ("",)
        for path in a.inputs:
            if os.path.basename(path) in done:
                rows.append(done[os.path.basename(path)])
                continue
            x = np.loadtxt(path, dtype=np.float64, ndmin=2)[:, :3]
            try:
                t = time.perf_counter()
                y = f(x)
                sec = getattr(f, "last_seconds", None) or (time.perf_counter() - t)
            except Exception as e:  # record and go on with the other inputs / peers
                print(f"{name} {path}: FAILED: {e}", file=sys.stderr)
                rows.append((os.path.basename(path), "nan", len(x), 0, f"failed: {e}"))
                status = 1
                continue
            np.savetxt(os.path.join(od, os.path.basename(path)), y, fmt="%.8f")
            rows.append((os.path.basename(path), f"{sec:.4f}", len(x), len(y), ""))
            print(f"{name:15} {os.path.basename(path):28} {len(x):7} -> {len(y):7} points  {sec:8.3f} s", flush=True)
        with open(tpath, "w") as t:
            t.write("file\tseconds\tn_in\tn_out\tnote\n")
            for r in rows:
                t.write("\t".join(map(str, r)) + "\n")
    return status


if __name__ == "__main__":
    sys.exit(main())
