"""APD-MVS's file formats: ``.dmb``/``.bin`` matrices, ``cams/%08d_cam.txt``, ``pair.txt``.

- Matrix files (``APD/%08d/depths.dmb``, ``normals.dmb``, ``weak.bin``,
  ``selected_views.bin``): int32 version = 1, int32 rows, int32 cols, int32
  OpenCV type (5 = CV_32FC1, 21 = CV_32FC3, 0 = CV_8UC1, 4 = CV_32SC1), then
  raw row-major data, channels interleaved, little-endian. Not ACMM's header.
- Cameras: ``extrinsic`` + 4x4 world->camera [R|t], ``intrinsic`` + 3x3 K,
  then ``depth_min depth_interval depth_num depth_max`` (APD uses min, max).
- ``pair.txt``: N, then per reference ``ref_id`` and ``M id0 score0 ...``;
  APD drops sources with score <= 0.

The workspace -> APD conversion follows the usual MVSNet converter: depth range
from the 1st/99th percentile of the image's sparse point depths (x0.75 / x1.25),
view score = shared 3D points, 0 when the 75th-percentile triangulation angle is
below 1 deg, the top min(20, N-1) sources per reference.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmask.errors import ColmaskError
from colmask.files import write_bytes, write_text
from colmask.io.binary import read_text

#: OpenCV type code -> (numpy dtype, channels)
CV_TYPES = {5: ("<f4", 1), 21: ("<f4", 3), 0: ("u1", 1), 4: ("<i4", 1)}
_MAT_HEADER = struct.Struct("<iiii")
MAX_VIEWS = 32  # APD: reference + sources


def read_mat(path: str | Path) -> np.ndarray:
    """Read an APD matrix file: [H x W] for one channel, else [H x W x C]."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ColmaskError(f"cannot read APD-MVS map {path}: {exc.strerror or exc}") from exc
    if len(data) < _MAT_HEADER.size:
        raise ColmaskError(f"corrupt APD-MVS map {path}: {len(data)} bytes, shorter than a header")
    version, rows, cols, cv_type = _MAT_HEADER.unpack_from(data)
    if version != 1:
        raise ColmaskError(f"corrupt APD-MVS map {path}: version {version}, expected 1")
    if cv_type not in CV_TYPES:
        raise ColmaskError(f"corrupt APD-MVS map {path}: unsupported OpenCV type {cv_type}")
    dtype, channels = CV_TYPES[cv_type]
    if rows <= 0 or cols <= 0:
        raise ColmaskError(f"corrupt APD-MVS map {path}: size {cols}x{rows}")
    expected = rows * cols * channels * np.dtype(dtype).itemsize
    if len(data) - _MAT_HEADER.size != expected:
        raise ColmaskError(
            f"corrupt APD-MVS map {path}: header says {cols}x{rows}x{channels} "
            f"({expected} bytes) but {len(data) - _MAT_HEADER.size} bytes follow"
        )
    arr = np.frombuffer(data, dtype, count=rows * cols * channels, offset=_MAT_HEADER.size)
    return arr.reshape((rows, cols) if channels == 1 else (rows, cols, channels)).copy()


def encode_mat(array: np.ndarray) -> bytes:
    array = np.asarray(array)
    channels = 1 if array.ndim == 2 else array.shape[2]
    for code, (dtype, ch) in CV_TYPES.items():
        if np.dtype(dtype) == array.dtype.newbyteorder("<") and ch == channels:
            header = _MAT_HEADER.pack(1, array.shape[0], array.shape[1], code)
            return header + np.ascontiguousarray(array, dtype).tobytes()
    raise ValueError(f"no APD matrix type for dtype {array.dtype} with {channels} channel(s)")


def write_mat(path: str | Path, array: np.ndarray) -> Path:
    """Write float32 [H x W] / [H x W x 3], uint8 or int32 [H x W] as an APD matrix file."""
    return write_bytes(path, encode_mat(array))


# --- cameras ---------------------------------------------------------------------------------


@dataclass
class ApdCamera:
    """One ``%08d_cam.txt``: cam_from_world [4 x 4], K [3 x 3] px, depth range (m)."""

    cam_from_world: np.ndarray
    K: np.ndarray
    depth_min: float
    depth_max: float
    depth_interval: float = 0.0
    depth_num: float = 192.0


def format_camera(cam: ApdCamera) -> str:
    rows = ["extrinsic"]
    rows += [" ".join(f"{v:.10g}" for v in row) for row in np.asarray(cam.cam_from_world)]
    rows += ["", "intrinsic"]
    rows += [" ".join(f"{v:.10g}" for v in row) for row in np.asarray(cam.K)]
    rows += ["", f"{cam.depth_min:.10g} {cam.depth_interval:.10g} "
             f"{cam.depth_num:.10g} {cam.depth_max:.10g}"]
    return "\n".join(rows) + "\n"


def read_camera(path: str | Path) -> ApdCamera:
    path = Path(path)
    tokens = read_text(path, "APD-MVS camera file").split()
    try:
        i = tokens.index("extrinsic")
        extr = np.array(tokens[i + 1 : i + 17], float).reshape(4, 4)
        j = tokens.index("intrinsic")
        K = np.array(tokens[j + 1 : j + 10], float).reshape(3, 3)
        dmin, dint, dnum, dmax = (float(t) for t in tokens[j + 10 : j + 14])
    except (ValueError, IndexError) as exc:
        raise ColmaskError(f"malformed APD-MVS camera file {path}: {exc}") from exc
    if not (np.isfinite(extr).all() and np.isfinite(K).all()
            and np.isfinite([dmin, dint, dnum, dmax]).all()):
        raise ColmaskError(f"malformed APD-MVS camera file {path}: non-finite values")
    return ApdCamera(extr, K, dmin, dmax, dint, dnum)


# --- pair.txt --------------------------------------------------------------------------------


def format_pairs(pairs: list[list[tuple[int, float]]]) -> str:
    """``pairs[ref]`` = [(source id, score), ...], best first."""
    lines = [str(len(pairs))]
    for ref, sources in enumerate(pairs):
        lines.append(str(ref))
        lines.append(" ".join([str(len(sources))] + [f"{j} {s:g}" for j, s in sources]))
    return "\n".join(lines) + "\n"


def read_pairs(path: str | Path) -> dict[int, list[tuple[int, float]]]:
    """``{ref id: [(source id, score), ...]}`` as written, zero scores included."""
    path = Path(path)
    lines = [ln for ln in read_text(path, "APD-MVS pair file").splitlines() if ln.strip()]
    try:
        n = int(lines[0])
        out: dict[int, list[tuple[int, float]]] = {}
        for k in range(n):
            ref = int(lines[1 + 2 * k])
            tokens = lines[2 + 2 * k].split()
            m = int(tokens[0])
            if len(tokens) != 1 + 2 * m:
                raise ValueError(f"reference {ref}: {m} sources but {len(tokens) - 1} tokens")
            out[ref] = [(int(tokens[1 + 2 * i]), float(tokens[2 + 2 * i])) for i in range(m)]
            if not all(np.isfinite(score) for _, score in out[ref]):
                raise ValueError(f"reference {ref}: non-finite score")
    except (ValueError, IndexError) as exc:
        raise ColmaskError(f"malformed APD-MVS pair file {path}: {exc}") from exc
    return out


# --- workspace -> APD input ------------------------------------------------------------------


def view_scores(
    centers: np.ndarray, point_ids: list[np.ndarray], xyz: dict[int, np.ndarray],
    min_angle_deg: float = 1.0,
) -> np.ndarray:
    """[N x N] shared-point counts, 0 where the 75th-percentile triangulation angle < 1 deg.

    centers: [N x 3] camera centres (world); point_ids[i]: the 3D point ids image i observes.
    """
    n = len(point_ids)
    sets = [set(int(p) for p in ids) for ids in point_ids]
    scores = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            shared = sets[i] & sets[j]
            if not shared:
                continue
            pts = np.array([xyz[p] for p in shared])
            a = centers[i] - pts
            b = centers[j] - pts
            cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
            angles = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            angle75 = np.sort(angles)[int(len(angles) * 0.75)]
            scores[i, j] = scores[j, i] = 0.0 if angle75 < min_angle_deg else len(shared)
    return scores


def select_sources(scores: np.ndarray, max_sources: int = 20) -> list[list[tuple[int, float]]]:
    """Per reference the top min(max_sources, N-1) sources by score, best first (ties: lower id)."""
    n = len(scores)
    k = min(max_sources, n - 1, MAX_VIEWS - 1)
    out = []
    for i in range(n):
        order = [j for j in np.argsort(-scores[i], kind="stable") if j != i][:k]
        out.append([(int(j), float(scores[i, j])) for j in order])
    return out


def depth_range(depths: np.ndarray) -> tuple[float, float]:
    """(min, max) m from an image's sparse point depths: 1st/99th percentile x0.75 / x1.25."""
    z = np.sort(depths[depths > 0])
    if len(z) == 0:
        return 0.0, 0.0
    return float(z[int(len(z) * 0.01)] * 0.75), float(z[int(len(z) * 0.99)] * 1.25)


def write_cameras(folder: str | Path, cameras: list[ApdCamera]) -> None:
    for i, cam in enumerate(cameras):
        write_text(Path(folder) / f"{i:08d}_cam.txt", format_camera(cam))
