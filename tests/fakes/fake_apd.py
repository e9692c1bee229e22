"""STAND-IN for the APD-MVS binary (``APD dense_folder [gpu_index]``), for tests only.

It is not APD-MVS and estimates nothing: it "reconstructs" the world plane
z = $FAKE_APD_PLANE_Z (default 0) from each view's camera. What it shares with
the real binary is everything colmask depends on, written from
../shared/notes/apd-mvs.md without importing colmask:

- reads ``pair.txt`` (drops sources with score <= 0), ``cams/%08d_cam.txt``
  (token ``extrinsic``, 4x4, token ``intrinsic``, 3x3, min interval num max),
  ``images/%08d.jpg`` (all the same size, else "Images may error" and exit 1);
- runs 1 + halvings-until-<=1000 rounds of 4 passes, each rewriting
  ``APD/%08d/depths.dmb`` (float32 z), ``normals.dmb`` (float32 x3, WORLD
  frame), ``weak.bin`` (uint8), ``selected_views.bin`` (int32) in place, and
  printing ``Processing image: %08d done!`` after each, flushed;
- writes ``APD/APD.ply`` (binary, float xyz + uchar diffuse_blue/green/red),
  skipping reference pixels < 128 in ``blocks/mask_<id>.jpg`` if ``blocks/`` exists;
- then deletes the four map files of every view, as the real ``main()`` does.

``FAKE_APD_EXIT=N``: print an error on stderr and exit N before doing anything.
"""

from __future__ import annotations

import os
import struct
import sys
from pathlib import Path

import cv2
import numpy as np


def write_mat(path: Path, array: np.ndarray, cv_type: int) -> None:
    with open(path, "wb") as f:  # truncates the same file, as std::ofstream does
        f.write(struct.pack("<iiii", 1, array.shape[0], array.shape[1], cv_type))
        f.write(np.ascontiguousarray(array).tobytes())


def read_camera(path: Path):
    tokens = path.read_text().split()
    i = tokens.index("extrinsic")
    extrinsic = np.array(tokens[i + 1 : i + 17], float).reshape(4, 4)
    j = tokens.index("intrinsic")
    K = np.array(tokens[j + 1 : j + 10], float).reshape(3, 3)
    depth_min, _, _, depth_max = (float(t) for t in tokens[j + 10 : j + 14])
    return extrinsic[:3], K, depth_min, depth_max


def read_pairs(path: Path) -> list[tuple[int, list[int]]]:
    lines = path.read_text().splitlines()
    n = int(lines[0])
    problems = []
    for k in range(n):
        ref = int(lines[1 + 2 * k])
        tokens = lines[2 + 2 * k].split()
        m = int(tokens[0])
        sources = [int(tokens[1 + 2 * i]) for i in range(m) if float(tokens[2 + 2 * i]) > 0]
        problems.append((ref, sources))
    return problems


def plane(extrinsic: np.ndarray, K: np.ndarray, size: tuple[int, int], z0: float):
    w, h = size
    R, t = extrinsic[:, :3], extrinsic[:, 3]
    center = -R.T @ t
    xs, ys = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = R.T @ (np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]))
    s = (z0 - center[2]) / rays[2]
    depth = s.reshape(h, w).astype("<f4")  # ray z_cam = 1, so the ray parameter is z-depth
    normal = np.broadcast_to(np.array([0, 0, 1.0 if center[2] > z0 else -1.0], "<f4"),
                             (h, w, 3)).copy()
    points = (center[:, None] + rays * s).T
    return depth, normal, points


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print("USAGE: APD dense_folder", file=sys.stderr)
        return 1
    if os.environ.get("FAKE_APD_EXIT"):
        print("CUDA error: no kernel image is available for execution on the device",
              file=sys.stderr)
        return int(os.environ["FAKE_APD_EXIT"])
    dense = Path(argv[1])
    out = dense / "APD"
    out.mkdir(exist_ok=True)
    problems = read_pairs(dense / "pair.txt")
    sizes = set()
    for ref, _ in problems:
        image = cv2.imread(str(dense / "images" / f"{ref:08d}.jpg"))
        sizes.add(None if image is None else image.shape[:2])
    if len(sizes) != 1 or None in sizes:
        print("Images may error, check it!", file=sys.stderr)
        return 1
    h, w = sizes.pop()
    print(f"There are {len(problems)} problems needed to be processed!", flush=True)
    rounds, longest = 1, max(w, h)
    while longest > 1000:
        longest //= 2
        rounds += 1
    z0 = float(os.environ.get("FAKE_APD_PLANE_Z", "0"))
    cams = {ref: read_camera(dense / "cams" / f"{ref:08d}_cam.txt") for ref, _ in problems}
    clouds = []
    for _round in range(rounds):
        for _pass in range(4):
            for ref, sources in problems:
                extrinsic, K, dmin, dmax = cams[ref]
                depth, normal, points = plane(extrinsic, K, (w, h), z0)
                outside = (depth < 0.6 * dmin) | (depth > 1.2 * dmax)
                depth[outside] = 0
                folder = out / f"{ref:08d}"
                folder.mkdir(exist_ok=True)
                print(f"Processing image: {ref:08d}...", flush=True)
                write_mat(folder / "depths.dmb", depth, 5)
                write_mat(folder / "normals.dmb", normal.astype("<f4"), 21)
                write_mat(folder / "weak.bin", np.ones((h, w), np.uint8), 0)
                bits = sum(1 << i for i in range(len(sources)))
                write_mat(folder / "selected_views.bin", np.full((h, w), bits, "<i4"), 4)
                print(f"Processing image: {ref:08d} done!", flush=True)
                if _round == rounds - 1 and _pass == 3:
                    keep = ~outside.ravel()
                    if (dense / "blocks").is_dir():
                        block = cv2.imread(str(dense / "blocks" / f"mask_{ref}.jpg"), 0)
                        keep &= block.ravel() >= 128
                    clouds.append(points[keep])
        print(f"Round: {_round} done")
    # "fusion": read every final map back, then write the cloud
    for ref, _ in problems:
        assert (out / f"{ref:08d}" / "depths.dmb").stat().st_size == 16 + 4 * w * h
    points = np.concatenate(clouds).astype("<f4")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar diffuse_blue\nproperty uchar diffuse_green\nproperty uchar diffuse_red\n"
        "end_header\n"
    )
    rows = np.zeros(len(points), [("xyz", "<f4", 3), ("bgr", "u1", 3)])
    rows["xyz"] = points
    (out / "APD.ply").write_bytes(header.encode() + rows.tobytes())
    for ref, _ in problems:
        for name in ("weak.bin", "depths.dmb", "normals.dmb", "selected_views.bin"):
            (out / f"{ref:08d}" / name).unlink()
    print("All done")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))  # argv[0] = the name it was invoked as (see fakes.stand_in)
