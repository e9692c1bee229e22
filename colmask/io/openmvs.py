"""OpenMVS depth-map files (``depth%04u.dmap``), read and written field by field.

Layout (OpenMVS 2.3, ``HeaderDepthDataRaw``), little-endian:

- 28-byte header: uint16 name = ``b"DR"``, uint8 type bitmask (1 depth,
  2 normal, 4 confidence, 8 views), uint8 padding, uint32 imageWidth,
  imageHeight, depthWidth, depthHeight, float32 dMin, dMax;
- uint16 length + the image path (relative to the dmap's folder);
- uint32 nIDs + nIDs uint32 IDs (the reference image's own id first);
- float64 K[3x3], R[3x3], C[3], row-major, at *image* resolution;
- then, each present per the type bits: float32 depth[H][W] (camera z),
  float32 normal[H][W][3] (camera frame), float32 confidence[H][W],
  uint8 views[H][W][4].

Every size is checked against the file length before anything is allocated,
and every field colmask does not change (padding included) is written back
as it was read.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from colmask.errors import ColmaskError
from colmask.files import write_bytes

MAGIC = b"DR"
HAS_DEPTH, HAS_NORMAL, HAS_CONF, HAS_VIEWS = 1, 2, 4, 8
_HEADER = struct.Struct("<2sBBIIIIff")  # 28 bytes
_MAX_IDS = 256  # OpenMVS asserts nIDs < 256


@dataclass
class DepthData:
    """One ``.dmap``: the reference view's camera and its maps.

    image_size, depth_size: (width, height) px. K, R: [3 x 3] float64 (K at image
    resolution, R = cam_from_world rotation); C: [3] float64 camera centre (world).
    depth: [H x W] float32 z (m, 0 = invalid); normal: [H x W x 3] float32 camera
    frame or None; confidence: [H x W] float32 or None; views: [H x W x 4] uint8 or None.
    """

    image_path: str
    ids: list[int]
    image_size: tuple[int, int]
    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    depth: np.ndarray
    normal: np.ndarray | None = None
    confidence: np.ndarray | None = None
    views: np.ndarray | None = None
    depth_range: tuple[float, float] = (0.0, 0.0)
    padding: int = 0
    extra: bytes = field(default=b"", repr=False)  # bytes after the last map, kept as they were

    @property
    def depth_size(self) -> tuple[int, int]:
        return self.depth.shape[1], self.depth.shape[0]

    @property
    def type_bits(self) -> int:
        bits = HAS_DEPTH
        bits |= HAS_NORMAL if self.normal is not None else 0
        bits |= HAS_CONF if self.confidence is not None else 0
        bits |= HAS_VIEWS if self.views is not None else 0
        return bits

    def copy(self) -> DepthData:
        def c(a):
            return None if a is None else a.copy()

        return replace(
            self, ids=list(self.ids), K=self.K.copy(), R=self.R.copy(), C=self.C.copy(),
            depth=self.depth.copy(), normal=c(self.normal), confidence=c(self.confidence),
            views=c(self.views),
        )


class _Reader:
    """Bounds-checked cursor over the file's bytes: never reads or allocates past the end."""

    def __init__(self, data: bytes, path: Path) -> None:
        self.data, self.path, self.offset = data, path, 0

    def take(self, n: int, what: str) -> bytes:
        if n < 0 or self.offset + n > len(self.data):
            raise ColmaskError(
                f"corrupt OpenMVS depth map {self.path}: {what} needs {n} bytes at offset "
                f"{self.offset} but the file has {len(self.data)}"
            )
        chunk = self.data[self.offset : self.offset + n]
        self.offset += n
        return chunk

    def array(self, dtype: str, shape: tuple[int, ...], what: str) -> np.ndarray:
        count = int(np.prod(shape))
        raw = self.take(count * np.dtype(dtype).itemsize, what)
        return np.frombuffer(raw, dtype).reshape(shape).copy()


def read_dmap(path: str | Path) -> DepthData:
    """Read one ``.dmap``; a truncated or malformed file raises :class:`ColmaskError`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ColmaskError(f"cannot read OpenMVS depth map {path}: {exc.strerror or exc}") from exc
    r = _Reader(data, path)
    name, bits, padding, iw, ih, dw, dh, dmin, dmax = _HEADER.unpack(r.take(_HEADER.size, "header"))
    if name != MAGIC:
        raise ColmaskError(f"not an OpenMVS depth map {path}: magic {name!r}, expected {MAGIC!r}")
    if not bits & HAS_DEPTH or bits & ~0xF:
        raise ColmaskError(f"corrupt OpenMVS depth map {path}: content type bits {bits:#x}")
    if not (0 < dw <= iw and 0 < dh <= ih):
        raise ColmaskError(
            f"corrupt OpenMVS depth map {path}: depth {dw}x{dh} px, image {iw}x{ih} px "
            "(depth must be non-empty and no larger than the image)"
        )
    # check the map payload against the file length before reading the variable part
    per_pixel = 4 + 12 * bool(bits & HAS_NORMAL) + 4 * bool(bits & HAS_CONF)
    per_pixel += 4 * bool(bits & HAS_VIEWS)
    if dw * dh * per_pixel > len(data):
        raise ColmaskError(
            f"corrupt OpenMVS depth map {path}: header says {dw}x{dh} px maps "
            f"({dw * dh * per_pixel} bytes) but the file has {len(data)} bytes"
        )
    (name_len,) = struct.unpack("<H", r.take(2, "image path length"))
    image_path = r.take(name_len, "image path").decode("utf-8", errors="surrogateescape")
    (n_ids,) = struct.unpack("<I", r.take(4, "view ID count"))
    if not 0 < n_ids < _MAX_IDS:
        raise ColmaskError(f"corrupt OpenMVS depth map {path}: {n_ids} view IDs (1..255 allowed)")
    ids = [int(i) for i in r.array("<u4", (n_ids,), "view IDs")]
    K = r.array("<f8", (3, 3), "K")
    R = r.array("<f8", (3, 3), "R")
    C = r.array("<f8", (3,), "C")
    # geometry is refused when not finite; the maps below are data and read as they are
    if not (np.isfinite(K).all() and np.isfinite(R).all() and np.isfinite(C).all()):
        raise ColmaskError(f"corrupt OpenMVS depth map {path}: non-finite K, R or C")
    depth = r.array("<f4", (dh, dw), "depth map")
    normal = r.array("<f4", (dh, dw, 3), "normal map") if bits & HAS_NORMAL else None
    conf = r.array("<f4", (dh, dw), "confidence map") if bits & HAS_CONF else None
    views = r.array("u1", (dh, dw, 4), "views map") if bits & HAS_VIEWS else None
    return DepthData(
        image_path=image_path, ids=ids, image_size=(iw, ih), K=K, R=R, C=C,
        depth=depth, normal=normal, confidence=conf, views=views,
        depth_range=(float(dmin), float(dmax)), padding=padding, extra=data[r.offset :],
    )


def encode_dmap(d: DepthData) -> bytes:
    """The bytes of ``d`` in the ``.dmap`` layout; shapes are checked first."""
    dw, dh = d.depth_size
    iw, ih = d.image_size
    if d.depth.ndim != 2:
        raise ValueError(f"depth must be [H x W], got {d.depth.shape}")
    if not (0 < dw <= iw and 0 < dh <= ih):
        raise ValueError(f"depth {dw}x{dh} px must be non-empty and fit image {iw}x{ih} px")
    for arr, tail, what in ((d.normal, (3,), "normal"), (d.confidence, (), "confidence"),
                            (d.views, (4,), "views")):
        if arr is not None and arr.shape != (dh, dw, *tail):
            raise ValueError(f"{what} map must be {(dh, dw, *tail)}, got {arr.shape}")
    if not 0 < len(d.ids) < _MAX_IDS:
        raise ValueError(f"a dmap holds 1..255 view IDs, got {len(d.ids)}")
    name = d.image_path.encode("utf-8", errors="surrogateescape")
    parts = [
        _HEADER.pack(MAGIC, d.type_bits, d.padding, iw, ih, dw, dh, *d.depth_range),
        struct.pack("<H", len(name)), name,
        struct.pack("<I", len(d.ids)), np.asarray(d.ids, "<u4").tobytes(),
        np.asarray(d.K, "<f8").reshape(3, 3).tobytes(),
        np.asarray(d.R, "<f8").reshape(3, 3).tobytes(),
        np.asarray(d.C, "<f8").reshape(3).tobytes(),
        np.ascontiguousarray(d.depth, "<f4").tobytes(),
    ]
    if d.normal is not None:
        parts.append(np.ascontiguousarray(d.normal, "<f4").tobytes())
    if d.confidence is not None:
        parts.append(np.ascontiguousarray(d.confidence, "<f4").tobytes())
    if d.views is not None:
        parts.append(np.ascontiguousarray(d.views, "u1").tobytes())
    parts.append(d.extra)
    return b"".join(parts)


def write_dmap(path: str | Path, d: DepthData) -> Path:
    """Write ``d`` as a ``.dmap``, atomically."""
    return write_bytes(path, encode_dmap(d))


def list_dmaps(folder: str | Path) -> list[Path]:
    """The ``depth*.dmap`` files of an OpenMVS working folder, sorted by name."""
    return sorted(Path(folder).glob("depth*.dmap"))
