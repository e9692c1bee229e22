"""STAND-IN for OpenMVS's ``InterfaceCOLMAP`` and ``DensifyPointCloud``, for tests only.

Invoked under either name (see fakes.stand_in). It is not OpenMVS and estimates
nothing: DensifyPointCloud "reconstructs" the world plane z = 0. The files that
colmask reads or writes are in their real formats, written from
../shared/notes/colmap-openmvs.md without importing colmask:

- As the real ones (checked against OpenMVS v2.3.0), both read relative ``-i``,
  ``-o``, ``--image-folder`` and scene paths from their ``-w`` folder (``--mask-path``
  from the current folder) and print their errors as ``error: ...`` on stdout.
- InterfaceCOLMAP reads the COLMAP *text* model ``-i DIR/sparse/{cameras,images}.txt``
  (PINHOLE only, as the real one). Its output ``-o scene.mvs`` is NOT the real
  boost-serialised scene: it is JSON that only this stand-in reads.
- DensifyPointCloud reads ``--mask-path DIR/<basename>.mask.png`` (a missing mask
  is fatal), resizes masks nearest-neighbour to depth size, gives pixels equal to
  ``--ignore-mask-label`` depth/normal/confidence 0, writes ``depth%04u.dmap`` in
  the OpenMVS 2.3 layout as v2.3.0 fills it (camera-frame normals; the *depth map's*
  size as image size, K at that size with pixel centres at integer coordinates; the
  image path relative to the dmap's folder) and ``<scene>_dense.ply``, and removes
  the dmaps unless ``--remove-dmaps 0`` (stricter than v2.3.0, whose default is 0,
  so that colmask must ask to keep them).
"""

from __future__ import annotations

import json
import os
import struct
import sys
from pathlib import Path

import cv2
import numpy as np


def parse(args: list[str]) -> tuple[list[str], dict[str, str]]:
    positional, options = [], {}
    i = 0
    while i < len(args):
        if args[i].startswith("-"):
            options[args[i].lstrip("-")] = args[i + 1]
            i += 2
        else:
            positional.append(args[i])
            i += 1
    return positional, options


def qvec_to_R(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * y * y - 2 * z * z, 2 * x * y - 2 * w * z, 2 * x * z + 2 * w * y],
        [2 * x * y + 2 * w * z, 1 - 2 * x * x - 2 * z * z, 2 * y * z - 2 * w * x],
        [2 * x * z - 2 * w * y, 2 * y * z + 2 * w * x, 1 - 2 * x * x - 2 * y * y],
    ])


def at(opt: dict[str, str], path: str) -> Path:
    """``path`` as OpenMVS reads it: a relative one is inside the ``-w`` folder."""
    return Path(opt.get("w", ".")) / path


def interface_colmap(args: list[str]) -> int:
    _, opt = parse(args)
    sparse = at(opt, opt["i"]) / "sparse"
    if not (sparse / "cameras.txt").is_file():
        print(f"error: unable to open file '{sparse / 'cameras.txt'}'")
        return 1
    cameras = {}
    for line in (sparse / "cameras.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        cam_id, model, w, h, *params = line.split()
        if model != "PINHOLE":
            print("error: no valid cameras (make sure they are in PINHOLE model)")
            return 1
        fx, fy, cx, cy = map(float, params)
        cameras[cam_id] = {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "size": [int(w), int(h)]}
    lines = [ln for ln in (sparse / "images.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    images = []
    for line in lines[0::2]:  # every image line is followed by its points2D line
        image_id, qw, qx, qy, qz, tx, ty, tz, cam_id, name = line.split()[:10]
        R = qvec_to_R([float(qw), float(qx), float(qy), float(qz)])
        t = np.array([float(tx), float(ty), float(tz)])
        images.append({"id": int(image_id), "name": name, "R": R.tolist(),
                       "C": (-R.T @ t).tolist(), **cameras[cam_id],
                       "path": str(at(opt, opt["image-folder"]) / name)})
    images.sort(key=lambda im: im["id"])
    at(opt, opt["o"]).write_text(json.dumps({"FAKE": "stand-in, not the real .mvs format",
                                          "images": images}))
    return 0


def pack_dmap(path: Path, image_path: str, ids, image_size, K, R, C, depth, normal, conf, views):
    dh, dw = depth.shape
    out = b"DR" + struct.pack("<BB", 1 | 2 | 4 | 8, 0)
    out += struct.pack("<IIII", *image_size, dw, dh)
    valid = depth[depth > 0]
    out += struct.pack("<ff", float(valid.min()) if valid.size else 0.0,
                       float(valid.max()) if valid.size else 0.0)
    name = image_path.encode()
    out += struct.pack("<H", len(name)) + name + struct.pack("<I", len(ids))
    out += struct.pack(f"<{len(ids)}I", *ids)
    out += np.asarray(K, "<f8").tobytes() + np.asarray(R, "<f8").tobytes()
    out += np.asarray(C, "<f8").tobytes()
    for arr, dtype in ((depth, "<f4"), (normal, "<f4"), (conf, "<f4"), (views, "u1")):
        out += np.ascontiguousarray(arr, dtype).tobytes()
    path.write_bytes(out)


def densify(args: list[str]) -> int:
    positional, opt = parse(args)
    work = Path(opt.get("w", "."))
    scene_path = at(opt, positional[0])
    if not scene_path.is_file():
        print(f"error: unable to open file '{scene_path}'")
        return 1
    scene = json.loads(scene_path.read_text())
    level = int(opt.get("resolution-level", "1"))
    label = int(opt.get("ignore-mask-label", "-1"))
    mask_dir = opt.get("mask-path")
    points = []
    dmaps = []
    for index, im in enumerate(scene["images"]):
        w, h = im["size"]
        dw, dh = w >> level, h >> level
        K = np.array(im["K"])
        Kd = K.copy()
        Kd[:2] *= np.array([[dw / w], [dh / h]])
        R, C = np.array(im["R"]), np.array(im["C"])
        xs, ys = np.meshgrid(np.arange(dw, dtype=float), np.arange(dh, dtype=float))
        rays_cam = np.linalg.inv(Kd) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
        rays_world = R.T @ rays_cam
        s = -C[2] / rays_world[2]
        depth = s.reshape(dh, dw).astype("<f4")
        normal = np.broadcast_to((R @ [0, 0, 1.0]).astype("<f4"), (dh, dw, 3)).copy()
        conf = np.ones((dh, dw), "<f4")
        if mask_dir is not None and label >= 0:
            mask_path = Path(mask_dir) / (Path(im["name"]).stem + ".mask.png")  # from the cwd
            mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                print(f"error: Mask image {mask_path} not found")
                return 1
            mask = cv2.resize(mask, (dw, dh), interpolation=cv2.INTER_NEAREST)
            ignore = mask == label
            depth[ignore] = 0
            normal[ignore] = 0
            conf[ignore] = 0
        ids = [index] + [j for j in range(len(scene["images"])) if j != index][:4]
        dmap = work / f"depth{index:04d}.dmap"
        K_openmvs = Kd.copy()
        K_openmvs[:2, 2] -= 0.5  # OpenMVS puts pixel centres at integer coordinates
        rel = os.path.relpath(Path(im["path"]).absolute(), work.absolute())
        pack_dmap(dmap, rel, ids, (dw, dh), K_openmvs, R, C, depth, normal, conf,
                  np.zeros((dh, dw, 4), np.uint8))
        dmaps.append(dmap)
        good = depth.ravel() > 0
        points.append((C[:, None] + rays_world * s).T[good])
    xyz = np.concatenate(points).astype("<f4")
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    (work / (scene_path.stem + "_dense.ply")).write_bytes(header.encode() + xyz.tobytes())
    if opt.get("remove-dmaps", "1") != "0":
        for dmap in dmaps:
            dmap.unlink()
    return 0


def main(argv: list[str]) -> int:
    tool = Path(argv[0]).name
    if tool == "InterfaceCOLMAP":
        return interface_colmap(argv[1:])
    if tool == "DensifyPointCloud":
        return densify(argv[1:])
    print(f"fake_openmvs: unknown tool {tool}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))  # argv[0] = the name it was invoked as (see fakes.stand_in)
