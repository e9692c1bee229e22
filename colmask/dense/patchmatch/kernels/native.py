"""PatchMatch's matching cost as native CPU loops (``ncc.c``), built on first use, called by ctypes.

PatchMatch's cost in PyTorch writes every window sample's coordinates and grey
level to memory and reads them back several times; ``ncc.c`` keeps them in
registers, which makes `paper` about 4 times faster on the CPU (docs/dense.md,
"The native kernel"). :class:`NativeKernel` is the
:class:`~colmask.dense.patchmatch.kernels.base.CostKernel` on it: ``cost``,
``propagate`` and ``window_stats`` compute what ``TorchKernel``'s methods of those names
compute (kernels/torch.py), which stay the reference and the CUDA path.

Each C entry point takes one argument struct, mirrored here as a ``ctypes.Structure``
(:class:`CostArgs`, :class:`PropagateArgs`, :class:`WindowStatsArgs`); a loaded library
whose struct sizes differ from these is refused.

The library is compiled with the system C compiler (``$CC``, else ``cc``) into
``$COLMASK_CACHE`` (default ``~/.cache/colmask``), once per source text (``SOURCES``),
compiler, flags, CPU and ``ABI``, written to a temporary file and renamed into place, so
job processes that build it at once never load half a file. No Python or torch headers are needed.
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

from colmask.dense.patchmatch.frames import Reference
from colmask.dense.patchmatch.kernels.base import CostKernel, WindowStats
from colmask.errors import ColmaskError

SOURCE = Path(__file__).with_name("ncc.c")  # compiled; it includes the rest of SOURCES
SOURCES = (SOURCE, SOURCE.with_name("ncc_window.c"))
FLAGS = ("-O3", "-shared", "-fPIC", "-fno-math-errno")
# this CPU's instruction set (AVX2 gathers on x86-64) first; the portable build where a
# compiler does not take -march=native
ARCH_FLAGS = (("-march=native",), ())
MIN_CHUNK = 4096  # pixels per thread below which splitting a call costs more than it gains
NATIVE_BATCH = 1 << 16  # pixels per native call: ~25 MB of hypotheses and scratch at K = 12
#: the calling convention of ncc.c's entry points, hashed into the library's cache key:
#: 2 = one argument struct per call (1 was positional arguments)
ABI = 2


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
    text = b"\0".join(path.read_bytes() for path in SOURCES)
    errors = []
    for arch in ARCH_FLAGS:
        flags = [*FLAGS, *arch]
        key = hashlib.sha256(b"\0".join(
            [text, " ".join(cc + flags).encode(), platform.machine().encode(), _cpu(),
             f"abi{ABI}".encode()]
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


_P, _I, _F = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float


def _fields(spec: str, kind) -> list[tuple[str, type]]:
    return [(name, kind) for name in spec.split()]


class CostArgs(ctypes.Structure):
    """ncc.c's CostArgs: colmask_cost's arguments (ncc.c's header comment), in its order."""

    _fields_ = [("views", _P), ("V", _I), *_fields("K_r K_inv rays", _P),
                *_fields("gw gmax", _F), ("idx", _P), *_fields("row HW", _I),
                *_fields("depth normal", _P), *_fields("K N", _I), ("off", _P), ("S", _I),
                *_fields("wt_all wr_all var_all", _P), ("na", _I), *_fields("anchors aoff", _P),
                ("Sa", _I), *_fields("awt_all awr_all avar_all", _P), ("lam", _F),
                ("exact", ctypes.c_int32), *_fields("good lo hi", _F),
                *_fields("scratch scratch_ok out", _P)]


class PropagateArgs(ctypes.Structure):
    """ncc.c's PropagateArgs: colmask_propagate's arguments, in its order."""

    _fields_ = [*_fields("cost depth normal rays", _P), *_fields("H W", _I), ("idx", _P),
                ("N", _I), *_fields("off start", _P), ("R", _I), *_fields("z_out n_out", _P)]


class WindowStatsArgs(ctypes.Structure):
    """ncc.c's WindowStatsArgs: colmask_window_stats's arguments, in its order."""

    _fields_ = [("gray", _P), *_fields("H W", _I), ("off", _P), ("S", _I),
                *_fields("sigma_s sigma_c", _F), *_fields("w wr var", _P)]


ARGS = (CostArgs, PropagateArgs, WindowStatsArgs)  # colmask_args_size's order


@cache
def _load() -> ctypes.CDLL | NativeUnavailable:
    """The library, or why there is none: a failed build is not retried in this process."""
    try:
        path = build()
    except NativeUnavailable as exc:
        return exc
    except OSError as exc:  # a source file unreadable: a broken installation
        return NativeUnavailable(f"cannot read {exc.filename or SOURCE}: {exc}")
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        return NativeUnavailable(f"cannot load {path}: {exc}")
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    try:
        lib.colmask_args_size.argtypes, lib.colmask_args_size.restype = [ctypes.c_int32], i64
        sizes = [lib.colmask_args_size(i) for i in range(len(ARGS))]
    except AttributeError:  # a library of another calling convention
        sizes = []
    if sizes != [ctypes.sizeof(a) for a in ARGS]:
        return NativeUnavailable(f"{path} does not match {SOURCE.name}'s argument structs "
                                 "(a stale build: delete it)")
    for name, args in (("colmask_cost", CostArgs), ("colmask_propagate", PropagateArgs),
                       ("colmask_window_stats", WindowStatsArgs)):
        getattr(lib, name).argtypes = [ctypes.POINTER(args)]
    lib.colmask_cost.restype = ctypes.c_int
    lib.colmask_propagate.restype = None
    lib.colmask_window_stats.restype = ctypes.c_int
    lib.colmask_vectorised.argtypes, lib.colmask_vectorised.restype = [], ctypes.c_int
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
    or the plane is seen from behind: what ``TorchKernel.cost`` computes.
    ``stats``: the centre window's (w, wr [S x HW], var [HW]) of ``CostKernel.stats``;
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
        a_wt, a_wr, a_var = (ptr(t) for t in a_stats)
        args = CostArgs(
            views=ctypes.addressof(views.array), V=len(views), K_r=K_r.data_ptr(),
            K_inv=K_inv.data_ptr(), rays=rays.data_ptr(), gw=geometric_weight,
            gmax=geometric_max_px, idx=ptr(idx[a:b]), row=row, HW=w.shape[1],
            depth=ptr(depth[a:b]), normal=ptr(normal[a:b]), K=k, N=b - a,
            off=window.data_ptr(), S=len(window), wt_all=ptr(w), wr_all=ptr(wr),
            var_all=ptr(var), na=na, anchors=None if a_idx is None else ptr(a_idx[a:b]),
            aoff=ptr(a_win), Sa=0 if a_win is None else len(a_win), awt_all=a_wt,
            awr_all=a_wr, avar_all=a_var, lam=centre_weight, exact=int(exact), good=good,
            lo=lo, hi=hi, scratch=scratch.data_ptr(), scratch_ok=scratch_ok.data_ptr(),
            out=ptr(out[a:b]))
        status = lib.colmask_cost(ctypes.byref(args))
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
    """``CostKernel.propagate``'s candidates at the pixels ``idx`` [N] (flat in an image of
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
    lib.colmask_propagate(ctypes.byref(PropagateArgs(
        cost=cost.data_ptr(), depth=depth.data_ptr(), normal=normal.data_ptr(),
        rays=rays.data_ptr(), H=h, W=w, idx=idx.data_ptr(), N=len(idx),
        off=regions.offsets.data_ptr(), start=regions.start.data_ptr(), R=len(regions),
        z_out=z.data_ptr(), n_out=n.data_ptr())))
    return z, n


def window_stats(gray, offsets, sigma_spatial: float, sigma_color: float):
    """``CostKernel.window_stats`` for every pixel of ``gray`` [H x W]: the bilateral
    weights w [S x HW] of the window ``offsets`` [S x 2] (integer px, clamped at the border),
    w times the samples minus their weighted mean [S x HW], and the weighted variance [HW]."""
    lib = _library()
    gray, offsets = _c(gray), _c(offsets, torch.int32)
    h, w = gray.shape
    if offsets.ndim != 2 or offsets.shape[1] != 2:
        raise ValueError("native.window_stats: offsets must be [S x 2]")
    weights = torch.empty(len(offsets), h * w)
    centred, var = torch.empty_like(weights), torch.empty(h * w)
    status = lib.colmask_window_stats(ctypes.byref(WindowStatsArgs(
        gray=gray.data_ptr(), H=h, W=w, off=offsets.data_ptr(), S=len(offsets),
        sigma_s=sigma_spatial, sigma_c=sigma_color, w=weights.data_ptr(),
        wr=centred.data_ptr(), var=var.data_ptr())))
    if status != 0:
        raise MemoryError("the native kernel could not allocate its window buffer")
    return weights, centred, var


class NativeKernel(CostKernel):
    """The matching cost in ``ncc.c`` on the CPU (the library built and loaded by
    ``load()`` first: ``estimator.resolve_kernel``)."""

    name = "native"

    def __init__(self, options, device: torch.device) -> None:
        super().__init__(options, device)
        if self.device.type != "cpu":
            raise NativeUnavailable(f"the native kernel runs on the CPU, not {self.device}")
        self.window_f, self.anchor_window_f = self.window.float(), self.anchor_window.float()
        self.native_regions = Regions(self.regions)

    def prepare(self, ref: Reference) -> SourceViews:
        """Each source as ncc.c reads it: its 2 x 2 neighbourhood image, mask, depth map and
        geometry."""
        return SourceViews([
            {"gray": s.gray, "valid": s.valid, "depth": d, "A": A,
             "b": b, "K_inv": np.linalg.inv(s.K), "R": R, "t": t}
            for s, d, A, b, (R, t) in zip(ref.srcs, ref.src_depth, ref.A, ref.b, ref.rel,
                                          strict=True)
        ])

    def batch_pixels(self, k: int, samples: int) -> int:
        """ncc.c keeps no samples in memory: its batches only bound the per-call overhead."""
        return NATIVE_BATCH

    def window_stats(self, ref: Reference, offsets: torch.Tensor) -> WindowStats:
        """ncc.c's window statistics, without [N x S] sample tensors."""
        return window_stats(ref.gray.reshape(ref.H, ref.W), offsets, self.o.sigma_spatial,
                            self.o.sigma_color)

    def cost(self, ref: Reference, idx: torch.Tensor, depth: torch.Tensor,
             normal: torch.Tensor, anchors: torch.Tensor | None, good: float) -> torch.Tensor:
        """The planes, the per-view costs, the geometric term and the aggregation in one
        call of ``colmask_cost`` per thread."""
        anchor_args = None
        if anchors is not None:
            anchor_args = (anchors, self.anchor_window_f, self.stats(ref, "anchor"))
        o = self.o
        return cost(
            ref.prepared, ref.frame.K, ref.K_inv, ref.rays, idx, ref.W, depth, normal,
            self.window_f, self.stats(ref, "centre"), anchor_args,
            centre_weight=o.centre_weight, exact=not o.affine_window, good=good,
            depth_range=(ref.lo, ref.hi),
            geometric_weight=o.geometric_weight if ref.geometric else 0.0,
            geometric_max_px=o.geometric_max_px,
        )

    def propagate(self, ref: Reference, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ncc.c's candidates, without [N x M] index tensors."""
        return propagate(self.native_regions, ref.cost, ref.depth, ref.normal, ref.rays,
                         (ref.H, ref.W), idx)
