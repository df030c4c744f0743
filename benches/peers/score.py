#!/usr/bin/env python3
"""Scores method output folders with the Chamfer distance per shared/spec/metrics.md.

CD: squared NN distances both ways, means summed, after normalising prediction and GT with
the GT's transform (bounding-box centre, max norm). Prints raw values and the papers' x1e4
scaling, plus the mean seconds per cloud from the folder's timings.tsv.

With `--gpcd BIN` every file is scored by `BIN eval --json` instead (the project's metrics:
CD, P2M with `--mesh-dir`, uniformity), and the Python CD is printed beside it as a
cross-check of the two implementations.

    python score.py --gt-dir GT_XYZ [--gpcd target/release/gpcd --mesh-dir MESHES] METHOD=DIR ...
"""
import argparse
import json
import os
import subprocess
import sys

import numpy as np


def norm_of(v):
    c = (v.max(0) + v.min(0)) / 2
    s = np.linalg.norm(v - c, axis=1).max()
    return c, s


def nn_sq(a, b):
    import open3d as o3d

    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    return np.asarray(pa.compute_point_cloud_distance(pb)) ** 2


def chamfer(pred, gt):
    c, s = norm_of(gt)
    p, g = (pred - c) / s, (gt - c) / s
    return nn_sq(p, g).mean() + nn_sq(g, p).mean()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gt-dir", required=True)
    ap.add_argument("--gpcd", default=None, help="gpcd binary: score with `gpcd eval --json`")
    ap.add_argument("--mesh-dir", default=None, help="GT meshes NAME.off for P2M (with --gpcd)")
    ap.add_argument("methods", nargs="+", help="NAME=DIR")
    a = ap.parse_args()
    if a.gpcd:
        print("method\tshapes\tCDx1e4\tP2Mx1e4\tUnix1e3\tCDx1e4(python)\tseconds/cloud")
    else:
        print("method\tshapes\tCD\tCDx1e4\tseconds/cloud")
    for spec in a.methods:
        name, _, d = spec.partition("=")
        files = sorted(f for f in os.listdir(d) if f.endswith(".xyz"))
        cds, ev = [], []
        for f in files:
            gt = os.path.join(a.gt_dir, f)
            if not os.path.exists(gt):
                continue
            pred = np.loadtxt(os.path.join(d, f), ndmin=2)[:, :3]
            cds.append(chamfer(pred, np.loadtxt(gt, ndmin=2)[:, :3]))
            if a.gpcd:
                cmd = [a.gpcd, "eval", "--json", "--pred", os.path.join(d, f), "--gt", gt]
                mesh = os.path.join(a.mesh_dir, f[:-4] + ".off") if a.mesh_dir else None
                if mesh and os.path.exists(mesh):
                    cmd += ["--mesh", mesh]
                ev.append(json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout))
        secs = ""
        tp = os.path.join(d, "timings.tsv")
        if os.path.exists(tp):
            rows = [l.split("\t") for l in open(tp).read().splitlines()[1:]]
            v = [float(r[1]) for r in rows if r[1] != "nan"]
            secs = f"{np.mean(v):.3f}" if v else ""
        cd = float(np.mean(cds)) if cds else float("nan")
        if a.gpcd:
            m = lambda k: float(np.mean([e[k] for e in ev if e.get(k) is not None])) if ev else float("nan")
            print(f"{name}\t{len(ev)}\t{m('cd') * 1e4:.3f}\t{m('p2m') * 1e4:.3f}\t{m('uni') * 1e3:.3f}\t{cd * 1e4:.3f}\t{secs}")
        else:
            print(f"{name}\t{len(cds)}\t{cd:.4e}\t{cd * 1e4:.3f}\t{secs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
