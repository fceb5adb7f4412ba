#!/usr/bin/env python3
"""Truth files for `lts eval` from the real samples of ../shared/data/real (used by
generalise.sh): per recording, OUT/<name>.truth.ply with x, y, z and `dynamic` (uchar) and
OUT/<name>.source holding the recording's path.

- SemanticKITTI frames: `dynamic` = 1 for the movable classes (learning ids 1-8: car, bicycle,
  motorcycle, truck, other-vehicle, person, bicyclist, motorcyclist), 0 for the other labelled
  classes; unlabelled points (id 0) are left out, so predictions there go unmatched.
- The Argoverse 2 sweep 0: `dynamic` from sweep0_labels.csv (1 = moving), in file order.

Needs numpy only.
"""
import os
import sys

import numpy as np

TYPES = {"float": "f4", "double": "f8", "uchar": "u1", "uint": "u4", "ushort": "u2", "int": "i4"}


def read_ply(path):
    with open(path, "rb") as f:
        props, n = [], 0
        while True:
            line = f.readline().decode("ascii").strip()
            if line.startswith("format") and "binary_little_endian" not in line:
                sys.exit(f"{path}: only binary little-endian PLY is read here")
            if line.startswith("element vertex"):
                n = int(line.split()[2])
            if line.startswith("property"):
                _, kind, name = line.split()[:3]
                props.append((name, "<" + TYPES[kind]))
            if line == "end_header":
                break
        dt = np.dtype(props)
        return np.frombuffer(f.read(n * dt.itemsize), dtype=dt, count=n)


def write_truth(path, pts, dynamic):
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("dynamic", "u1")])
    a = np.zeros(len(pts), dt)
    for k in "xyz":
        a[k] = pts[k]
    a["dynamic"] = dynamic
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(a)}\n"
        "property float x\nproperty float y\nproperty float z\nproperty uchar dynamic\n"
        "end_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(a.tobytes())


def main():
    real, out = sys.argv[1], sys.argv[2]
    os.makedirs(out, exist_ok=True)
    frames = os.path.join(real, "semantickitti_frames")
    for name in sorted(os.listdir(frames)):
        if not name.endswith(".ply"):
            continue
        src = os.path.join(frames, name)
        pts = read_ply(src)
        cls = pts["class"].astype(int)
        keep = cls > 0
        stem = "kitti_" + name[:-4]
        write_truth(os.path.join(out, stem + ".truth.ply"), pts[keep], ((cls >= 1) & (cls <= 8))[keep])
        with open(os.path.join(out, stem + ".source"), "w") as f:
            f.write(os.path.abspath(src))
    av2 = os.path.join(real, "av2_sweep_pair")
    src = os.path.join(av2, "sweep0.ply")
    pts = read_ply(src)
    labels = np.loadtxt(os.path.join(av2, "sweep0_labels.csv"), delimiter=",", skiprows=1, dtype=int)
    if len(labels) != len(pts):
        sys.exit(f"{av2}: {len(labels)} labels for {len(pts)} points")
    write_truth(os.path.join(out, "av2_sweep0.truth.ply"), pts, labels[:, 0])
    with open(os.path.join(out, "av2_sweep0.source"), "w") as f:
        f.write(os.path.abspath(src))


if __name__ == "__main__":
    main()
