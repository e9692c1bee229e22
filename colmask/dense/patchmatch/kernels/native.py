"""PatchMatch's matching cost as native CPU loops (``ncc.c``), built on first use, called by ctypes.

PatchMatch's cost in PyTorch writes every window sample's coordinates and grey
level to memory and reads them back several times; ``ncc.c`` keeps them in
registers, which makes `paper` about 4 times faster on the CPU (docs/dense.md,
"The native kernel"). It computes what ``PatchMatch._evaluate_batch`` computes with
``_view_costs_torch``, the geometric term and ``_aggregate``, and what
``_propagation_candidates`` and ``_window_stats_torch`` compute; those stay the reference
and the CUDA path.

The library is compiled with the system C compiler (``$CC``, else ``cc``) into
``$COLMASK_CACHE`` (default ``~/.cache/colmask``), once per source text, compiler,
flags and CPU, written to a temporary file and renamed into place, so job processes
that build it at once never load half a file. No Python or torch headers are needed.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from functools import cache
from pathlib import Path

import numpy as np
import torch

from colmask.errors import ColmaskError

SOURCE = Path(__file__).with_name("ncc.c")
FLAGS = ("-O3", "-shared", "-fPIC", "-fno-math-errno")
# this CPU's instruction set (AVX2 gathers on x86-64) first; the portable build where a
# compiler does not take -march=native
ARCH_FLAGS = (("-march=native",), ())
MIN_CHUNK = 4096  # pixels per thread below which splitting a call costs more than it gains


class NativeUnavailable(ColmaskError):
    """No C compiler, or the kernel did not build or load; the message says which."""


def cache_dir() -> Path:
    root = os.environ.get("COLMASK_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "colmask"


def _compiler() -> list[str]:
    cc = shlex.split(os.environ.get("CC", "cc"))
    if not cc or shutil.which(cc[0]) is None:
        raise NativeUnavailable(
            f"no C compiler: {cc[0] if cc else '$CC'} is not on PATH (set CC, or run "
            "colmask mvs --kernel torch)")
    return cc


def _cpu() -> bytes:
    """What -march=native depends on: a library built for one CPU may not run on another
    that shares the cache (a home folder on a network drive)."""
    try:
        with open("/proc/cpuinfo", "rb") as f:
            for line in f:
                if line.startswith((b"flags", b"Features", b"model name")):
                    return line
    except OSError:
        pass
    return (platform.processor() or platform.machine()).encode()


def build() -> Path:
    """The compiled library's path, building it if this source, compiler, flags and CPU have
    none; with ``-march=native`` where the compiler takes it."""
    cc = _compiler()
    text = SOURCE.read_bytes()
    errors = []
    for arch in ARCH_FLAGS:
        flags = [*FLAGS, *arch]
        key = hashlib.sha256(b"\0".join(
            [text, " ".join(cc + flags).encode(), platform.machine().encode(), _cpu()]
        )).hexdigest()[:16]
        lib = cache_dir() / f"colmask_ncc-{key}.so"
        if lib.is_file():
            return lib
        try:
            _compile(cc, flags, lib)
            return lib
        except NativeUnavailable as exc:
            errors.append(str(exc))
    raise NativeUnavailable(errors[-1])


def _compile(cc: list[str], flags: list[str], lib: Path) -> None:
    """``ncc.c`` compiled to a temporary file beside ``lib``, then renamed onto it."""
    try:
        lib.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{lib.name}.", suffix=".so", dir=lib.parent)
    except OSError as exc:
        raise NativeUnavailable(f"cannot write the native kernel to {lib.parent}: "
                                f"{exc.strerror or exc} (set COLMASK_CACHE)") from exc
    os.close(fd)
    try:
        proc = subprocess.run([*cc, *flags, "-o", tmp, str(SOURCE), "-lm"],
                              capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            raise NativeUnavailable(f"{' '.join(cc)} could not build {SOURCE.name}:\n"
                                    f"{proc.stderr.strip()[-2000:]}")
        os.replace(tmp, lib)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NativeUnavailable(f"{' '.join(cc)} could not build {SOURCE.name}: {exc}") from exc
    finally:
        Path(tmp).unlink(missing_ok=True)


@cache
def _load() -> ctypes.CDLL | NativeUnavailable:
    """The library, or why there is none: a failed build is not retried in this process."""
    try:
        path = build()
    except NativeUnavailable as exc:
        return exc
    except OSError as exc:  # ncc.c itself unreadable: a broken installation
        return NativeUnavailable(f"cannot read {SOURCE}: {exc}")
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        return NativeUnavailable(f"cannot load {path}: {exc}")
    p, i64, f32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float
    lib.colmask_cost.argtypes = [p, i64, p, p, p, f32, f32, p, i64, i64, p, p, i64, i64, p,
                                 i64, p, p, p, i64, p, p, i64, p, p, p, f32, ctypes.c_int32,
                                 f32, f32, f32, p, p, p]
    lib.colmask_cost.restype = ctypes.c_int
    lib.colmask_vectorised.argtypes, lib.colmask_vectorised.restype = [], ctypes.c_int
    lib.colmask_propagate.argtypes = [p, p, p, p, i64, i64, p, i64, p, p, i64, p, p]
    lib.colmask_propagate.restype = None
    lib.colmask_window_stats.argtypes = [p, i64, i64, p, i64, f32, f32, p, p, p]
    lib.colmask_window_stats.restype = ctypes.c_int
    lib.colmask_quad.argtypes, lib.colmask_quad.restype = [p, i64, i64, p], None
    return lib


def _library() -> ctypes.CDLL:
    lib = _load()
    if isinstance(lib, NativeUnavailable):
        raise NativeUnavailable(str(lib))
    return lib


def available() -> bool:
    """Whether the kernel builds and loads here (the reason: ``load()``'s error)."""
    try:
        _library()
    except NativeUnavailable:
        return False
    return True


def load() -> None:
    """Build and load the kernel now; NativeUnavailable says why it cannot."""
    _library()


def vectorised() -> bool:
    """Whether the loaded kernel has its AVX2 path: the plain C loops are no faster than
    PyTorch (32.7 against 32.6 s for a 640x360 ``paper`` image here)."""
    return bool(_library().colmask_vectorised())


def _c(t: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    if t.device.type != "cpu":
        raise ValueError("the native kernel runs on the CPU only")
    return t.detach().to(dtype).contiguous()


def quad_image(gray: torch.Tensor) -> np.ndarray:
    """[H x W] uint64: each pixel's 2 x 2 neighbourhood (the pixel, its right, lower and
    lower-right neighbours, border pixels repeated) as grey levels 0-255 times 256 in four
    uint16, low to high, as ``ncc.c`` samples a source (one 64-bit load per bilinear
    sample). Exact for colmask's images: integer grey levels and their INTER_AREA means over
    2 x 2 or 4 x 4 pixels are multiples of 1/16; other values are rounded to 1/256."""
    gray = _c(gray)
    h, w = gray.shape
    out = np.empty((h, w), np.uint64)
    _library().colmask_quad(gray.data_ptr(), h, w, out.ctypes.data)
    return out


class SourceView(ctypes.Structure):
    """ncc.c's SourceView: one source image as ``cost`` reads it."""

    _fields_ = [("quad", ctypes.c_void_p), ("valid", ctypes.c_void_p),
                ("depth", ctypes.c_void_p), ("h", ctypes.c_int64), ("w", ctypes.c_int64),
                ("A", ctypes.c_float * 9), ("b", ctypes.c_float * 3),
                ("K_inv", ctypes.c_float * 9), ("R", ctypes.c_float * 9),
                ("t", ctypes.c_float * 3)]


class SourceViews:
    """The sources of one reference as a ctypes array, with the tensors it points into."""

    MAX = 64  # ncc.c's bound on the views aggregated at once

    def __init__(self, views: list[dict]) -> None:
        if len(views) > self.MAX:
            raise ValueError(f"the native kernel aggregates at most {self.MAX} source views")
        self.keep: list = []
        self.array = (SourceView * len(views))()
        for out, v in zip(self.array, views, strict=True):
            quad, valid = quad_image(v["gray"]), _c(v["valid"], torch.uint8)
            depth = None if v["depth"] is None else _c(v["depth"])
            self.keep += [t for t in (quad, valid, depth) if t is not None]
            out.quad, out.valid = quad.ctypes.data, valid.data_ptr()
            out.depth = None if depth is None else depth.data_ptr()
            out.h, out.w = valid.shape
            for name in ("A", "b", "K_inv", "R", "t"):
                values = np.asarray(v[name], dtype=np.float32).ravel()
                getattr(out, name)[:] = values.tolist()

    def __len__(self) -> int:
        return len(self.array)


def cost(views: SourceViews, K_r, K_inv, rays, idx, row: int, depth, normal, window, stats,
         anchors=None, *, centre_weight: float, exact: bool, good: float,
         depth_range: tuple[float, float], geometric_weight: float,
         geometric_max_px: float) -> torch.Tensor:
    """Aggregated cost [N x K] of the hypotheses ``depth`` [N x K], ``normal`` [N x K x 3]
    at the reference pixels ``idx`` [N] (flat, ``row`` pixels a row; ``rays`` [HW x 3] every
    pixel's K_r^-1 p) over ``views``, +inf where no view counts (Eq. 17), the depth is out of range
    or the plane is seen from behind: what ``PatchMatch._evaluate_batch`` computes.
    ``stats``: the centre window's (w, wr [S x HW], var [HW]) of ``PatchMatch._window_stats``;
    ``anchors``: None, or (flat anchor pixels [N x A], -1 = none; the anchor window
    [Sa x 2]; its stats likewise). The rest as ``ncc.c`` takes them (its header comment).
    Calls on more than ``MIN_CHUNK`` pixels per thread are split over
    ``torch.get_num_threads()`` threads (ctypes releases the GIL)."""
    lib = _library()
    n, k = depth.shape
    w, wr, var = (_c(t) for t in stats)
    if normal.shape != (n, k, 3) or idx.shape != (n,) or w.shape[0] != len(window) or \
            rays.shape != (w.shape[1], 3):
        raise ValueError("native.cost: inconsistent shapes")
    window, idx = _c(window), _c(idx, torch.int64)
    K_r, K_inv, rays = _c(torch.as_tensor(K_r)), _c(torch.as_tensor(K_inv)), _c(rays)
    # ncc.c indexes with these unchecked: a bad index would read outside the arrays
    if n and not (int(idx.min()) >= 0 and int(idx.max()) < w.shape[1]):
        raise ValueError("native.cost: a reference pixel outside the image")
    depth, normal = _c(depth), _c(normal)
    na, a_idx, a_win, a_stats = 0, None, None, (None, None, None)
    if anchors is not None:
        a_idx, a_win, a_stats = anchors
        na, a_idx, a_win = a_idx.shape[1], _c(a_idx, torch.int64), _c(a_win)
        if a_idx.shape[0] != n:
            raise ValueError("native.cost: inconsistent shapes")
        if a_idx.numel() and not (int(a_idx.min()) >= -1 and int(a_idx.max()) < w.shape[1]):
            raise ValueError("native.cost: an anchor outside the image")
        a_stats = tuple(_c(t) for t in a_stats)
    out = torch.empty(n, k)
    threads = max(1, min(torch.get_num_threads(), n // MIN_CHUNK))
    bounds = [n * i // threads for i in range(threads + 1)]
    lo, hi = depth_range

    def ptr(t):
        return None if t is None else t.data_ptr()

    def part(i: int) -> None:  # rows a to b: contiguous slices of every [N x ...] input
        a, b = bounds[i], bounds[i + 1]
        scratch = torch.empty(len(views), k, b - a)
        scratch_ok = torch.empty(len(views) + 1, k, b - a, dtype=torch.uint8)
        status = lib.colmask_cost(
            ctypes.addressof(views.array), len(views), K_r.data_ptr(), K_inv.data_ptr(),
            rays.data_ptr(), geometric_weight, geometric_max_px, ptr(idx[a:b]), row,
            w.shape[1], ptr(depth[a:b]), ptr(normal[a:b]), k, b - a, window.data_ptr(),
            len(window), ptr(w), ptr(wr), ptr(var), na,
            None if a_idx is None else ptr(a_idx[a:b]), ptr(a_win),
            0 if a_win is None else len(a_win), *(ptr(t) for t in a_stats), centre_weight,
            int(exact), good, lo, hi, scratch.data_ptr(), scratch_ok.data_ptr(),
            ptr(out[a:b]))
        if status != 0:
            raise MemoryError("the native kernel could not allocate its block buffers")

    if threads == 1:
        part(0)
    else:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(part, range(threads)))
    return out


class Regions:
    """ACMM's candidate regions (lists of (dx, dy) offsets) as ``propagate`` takes them."""

    def __init__(self, regions: list[torch.Tensor]) -> None:
        self.offsets = torch.cat([r.reshape(-1, 2) for r in regions]).to(torch.int32).contiguous()
        sizes = torch.tensor([0] + [len(r) for r in regions])
        self.start = sizes.cumsum(0).to(torch.int64).contiguous()

    def __len__(self) -> int:
        return len(self.start) - 1


def propagate(regions: Regions, cost, depth, normal, rays, shape: tuple[int, int], idx):
    """``PatchMatch._propagate``'s candidates at the pixels ``idx`` [N] (flat in an image of
    ``shape``): per region its lowest-cost neighbour's plane met along the pixel's ray,
    depth [N x R] and normal [N x R x 3]. ``cost``, ``depth`` [HW], ``normal``, ``rays``
    [HW x 3]: the current hypotheses."""
    lib = _library()
    h, w = shape
    cost, depth, normal, rays = _c(cost), _c(depth), _c(normal), _c(rays)
    idx = _c(idx, torch.int64)
    if cost.shape != (h * w,) or depth.shape != (h * w,) or normal.shape != (h * w, 3) or \
            rays.shape != (h * w, 3):
        raise ValueError("native.propagate: inconsistent shapes")
    if len(idx) and not (int(idx.min()) >= 0 and int(idx.max()) < h * w):
        raise ValueError("native.propagate: a pixel outside the image")
    z = torch.empty(len(idx), len(regions))
    n = torch.empty(len(idx), len(regions), 3)
    lib.colmask_propagate(cost.data_ptr(), depth.data_ptr(), normal.data_ptr(), rays.data_ptr(),
                          h, w, idx.data_ptr(), len(idx), regions.offsets.data_ptr(),
                          regions.start.data_ptr(), len(regions), z.data_ptr(), n.data_ptr())
    return z, n


def window_stats(gray, offsets, sigma_spatial: float, sigma_color: float):
    """``PatchMatch._window_stats`` for every pixel of ``gray`` [H x W]: the bilateral
    weights w [S x HW] of the window ``offsets`` [S x 2] (integer px, clamped at the border),
    w times the samples minus their weighted mean [S x HW], and the weighted variance [HW]."""
    lib = _library()
    gray, offsets = _c(gray), _c(offsets, torch.int32)
    h, w = gray.shape
    if offsets.ndim != 2 or offsets.shape[1] != 2:
        raise ValueError("native.window_stats: offsets must be [S x 2]")
    weights = torch.empty(len(offsets), h * w)
    centred, var = torch.empty_like(weights), torch.empty(h * w)
    status = lib.colmask_window_stats(gray.data_ptr(), h, w, offsets.data_ptr(), len(offsets),
                                      sigma_spatial, sigma_color, weights.data_ptr(),
                                      centred.data_ptr(), var.data_ptr())
    if status != 0:
        raise MemoryError("the native kernel could not allocate its window buffer")
    return weights, centred, var
