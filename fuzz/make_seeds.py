#!/usr/bin/env python3
"""Writes a small seed corpus per fuzz target into fuzz/corpus/<target>/ (README.md).

Usage: python3 fuzz/make_seeds.py [path/to/gpcd]
With the gpcd binary, the LAS/LAZ seeds are 40-point street scans from
`gpcd bench-las --generate-only` (point formats 1, 6, 7); without it, LAS gets none.
"""
import os
import struct
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PTS = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.5), (0.0, 1.0, -0.5), (1.5, 2.5, 3.5)]


def put(target, name, data):
    d = os.path.join(HERE, "corpus", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


def f32s(rows):
    return b"".join(struct.pack("<3f", *p) for p in rows)


def lzf_literals(b):
    # LZF literal runs only: a control byte n < 32 copies the next n + 1 bytes.
    out = b""
    for i in range(0, len(b), 32):
        chunk = b[i : i + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return out


def text_formats():
    put("xyz", "plain.xyz", "".join(f"{x} {y} {z}\n" for x, y, z in PTS))
    put("xyz", "attrs.xyz", "# c\n1 2 3 7\n4 5 6 8\n")
    put("off", "tri.off", "OFF\n4 2 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in PTS) + "3 0 1 2\n4 0 1 2 3\n")
    put("obj", "tri.obj", "".join(f"v {x} {y} {z}\n" for x, y, z in PTS) + "f 1 2 3\nf 1/1 3/3 4/4\n")
    head = "ply\nformat {}\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty uchar i\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    body = "".join(f"{x} {y} {z} 7\n" for x, y, z in PTS) + "3 0 1 2\n"
    put("ply", "ascii.ply", head.format("ascii 1.0") + body)
    binv = b"".join(struct.pack("<3fB", *p, 7) for p in PTS) + struct.pack("<B3i", 3, 0, 1, 2)
    put("ply", "binary.ply", head.format("binary_little_endian 1.0").encode() + binv)
    pcd = "VERSION .7\nFIELDS x y z intensity\nSIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 4\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA {}\n"
    put("pcd", "ascii.pcd", pcd.format("ascii") + "".join(f"{x} {y} {z} 9\n" for x, y, z in PTS))
    recs = b"".join(struct.pack("<3fH", *p, 9) for p in PTS)
    put("pcd", "binary.pcd", pcd.format("binary").encode() + recs)
    soa = b"".join(struct.pack("<4f", *[p[a] for p in PTS]) for a in range(3)) + struct.pack("<4H", 9, 9, 9, 9)
    comp = lzf_literals(soa)
    put("pcd", "compressed.pcd", pcd.format("binary_compressed").encode() + struct.pack("<II", len(comp), len(soa)) + comp)


def npy():
    for order, data in [("False", f32s(PTS)), ("True", b"".join(struct.pack("<4f", *[p[a] for p in PTS]) for a in range(3)))]:
        d = "{'descr': '<f4', 'fortran_order': %s, 'shape': (4, 3), }" % order
        pad = (64 - (10 + len(d) + 1) % 64) % 64
        hdr = d + " " * pad + "\n"
        put("npy", f"fortran-{order}.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hdr)) + hdr.encode() + data)


def fields(rows):
    # (name, offset, ROS datatype code, count); 7 = FLOAT32, 4 = UINT16.
    return [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("ring", 12, 4, 1)]


def frames():
    step = 16
    data = b"".join(struct.pack("<3fH2x", *p, i) for i, p in enumerate(PTS))
    out = b"GPCF" + struct.pack("<HHQq", 1, 1, 7, 123456789) + struct.pack("<4I", 1, 4, step, 4 * step)
    fid = b"lidar"
    out += struct.pack("<H", len(fid)) + fid + struct.pack("<H", 4)
    for name, off, dt, cnt in fields(PTS):
        out += bytes([len(name)]) + name.encode() + struct.pack("<IBI", off, dt, cnt)
    put("native_frame", "four.gpcf", out + struct.pack("<Q", len(data)) + data)
    # PointCloud2 in CDR little-endian: header (stamp, frame_id), height, width, fields,
    # is_bigendian, point_step, row_step, data, is_dense; 4-byte alignment from byte 4.
    b = bytearray(b"\x00\x01\x00\x00")

    def align(n):
        while (len(b) - 4) % n:
            b.append(0)

    def u32(v):
        align(4)
        b.extend(struct.pack("<I", v))

    def string(s):
        u32(len(s) + 1)
        b.extend(s.encode() + b"\x00")

    u32(12)
    u32(345)
    string("lidar")
    u32(1)
    u32(4)
    u32(4)
    for name, off, dt, cnt in fields(PTS):
        string(name)
        u32(off)
        b.append(dt)
        u32(cnt)
    b.append(0)
    u32(step)
    u32(4 * step)
    u32(len(data))
    b.extend(data)
    b.append(1)
    put("ros2_cdr", "four.cdr", bytes(b))
    # rmw_zenoh's attachment: sequence number, timestamp, GID length 16 and the GID.
    put("ros2_cdr", "attachment.bin", struct.pack("<qqB", 3, 99, 16) + bytes(range(16)))


def safetensors():
    h = b'{"w":{"dtype":"F32","shape":[2,2],"data_offsets":[0,16]},"__metadata__":{"k":"v"}}'
    put("safetensors", "tiny.safetensors", struct.pack("<Q", len(h)) + h + f32s([(1, 2, 3)])[:12] + b"\0\0\0\0")
    with open(os.path.join(ROOT, "models", "gpcd-scan.safetensors"), "rb") as f:
        put("safetensors", "gpcd-scan.safetensors", f.read())


def daemon_config():
    with open(os.path.join(ROOT, "config", "daemon.toml"), "rb") as f:
        put("daemon_config", "daemon.toml", f.read())
    put("daemon_config", "min.toml", '[[stream]]\nname = "f"\ninput = "a/raw"\noutput = "a/out"\nmethod = "laplacian"\n')


def las(gpcd):
    with tempfile.TemporaryDirectory() as d:
        for pf in (1, 6, 7):
            out = os.path.join(d, f"pf{pf}")
            subprocess.run([gpcd, "bench-las", "--points", "40", "--dir", out, "--generate-only", "--point-format", str(pf)], check=True, capture_output=True)
            for n in sorted(os.listdir(out)):
                if n.endswith((".las", ".laz")):
                    with open(os.path.join(out, n), "rb") as f:
                        put("las", n, f.read())


if __name__ == "__main__":
    text_formats()
    npy()
    frames()
    safetensors()
    daemon_config()
    if len(sys.argv) > 1:
        las(sys.argv[1])
    print("seeds in", os.path.join(HERE, "corpus"))
