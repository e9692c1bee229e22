"""The matching cost as a native CPU loop (``ncc.c``), built on first use and called through ctypes.

PatchMatch's cost in PyTorch writes every window sample's coordinates and grey
level to memory and reads them back several times; ``ncc.c`` keeps them in
registers and is several times faster on the CPU (docs/dense.md, "The native
kernel"). It computes the same cost as ``patchmatch.affine_grid`` (or the exact
warp), ``_sample`` and ``ncc_cost``, which stay the reference and the CUDA path.

The library is compiled with the system C compiler (``$CC``, else ``cc``) into
``$COLMASK_CACHE`` (default ``~/.cache/colmask``), once per source text, compiler
and flags, written to a temporary file and renamed into place, so job processes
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

import torch

from colmask.errors import ColmaskError

SOURCE = Path(__file__).with_name("ncc.c")
FLAGS = ("-O3", "-march=native", "-shared", "-fPIC", "-fno-math-errno")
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


def build() -> Path:
    """The compiled library's path, building it if this source, compiler and flags have none."""
    cc = _compiler()
    text = SOURCE.read_bytes()
    key = hashlib.sha256(
        b"\0".join([text, " ".join(cc + list(FLAGS)).encode(), platform.machine().encode()])
    ).hexdigest()[:16]
    lib = cache_dir() / f"colmask_ncc-{key}.so"
    if lib.is_file():
        return lib
    try:
        lib.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{lib.name}.", suffix=".so", dir=lib.parent)
    except OSError as exc:
        raise NativeUnavailable(f"cannot write the native kernel to {lib.parent}: "
                                f"{exc.strerror or exc} (set COLMASK_CACHE)") from exc
    os.close(fd)
    try:
        proc = subprocess.run([*cc, *FLAGS, "-o", tmp, str(SOURCE), "-lm"],
                              capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            raise NativeUnavailable(f"{' '.join(cc)} could not build {SOURCE.name}:\n"
                                    f"{proc.stderr.strip()[-2000:]}")
        os.replace(tmp, lib)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NativeUnavailable(f"{' '.join(cc)} could not build {SOURCE.name}: {exc}") from exc
    finally:
        Path(tmp).unlink(missing_ok=True)
    return lib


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
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.colmask_view_cost.argtypes = [p, p, i64, i64, p, p, p, p, p, p, i64, i64, p, i64, p, p,
                                      p, i64, p, p, p, i64, p, p, p, ctypes.c_float,
                                      ctypes.c_int32, p, p, p]
    lib.colmask_view_cost.restype = None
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


def _c(t: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    if t.device.type != "cpu":
        raise ValueError("the native kernel runs on the CPU only")
    return t.detach().to(dtype).contiguous()


def pair_image(gray: torch.Tensor) -> torch.Tensor:
    """[H x W x 2] float32: each pixel's grey level beside its right neighbour's (its own in
    the last column), the source image as ``view_cost`` samples it: one 64-bit load fetches
    both pixels of a bilinear row."""
    gray = _c(gray)
    return torch.stack([gray, torch.cat([gray[:, 1:], gray[:, -1:]], 1)], -1).contiguous()


def view_cost(pairs, valid, A, b, px, py, depth, mk, window, w, wr, var_r, anchors=None, *,
              centre_weight: float = 0.25, exact: bool = False):
    """One source view's cost [K x N], Eq. 17 validity [K x N] (bool) and nearest source pixel
    [K x N] (flat index, clamped) for the hypotheses ``depth`` [K x N], ``mk`` [K x N x 3] at
    the pixels ``px``, ``py`` [N]; the arguments as ``ncc.c`` takes them (its header comment).
    ``anchors``: None, or (ax, ay [A x N] anchor pixels, -1 = none; their window [Sa x 2];
    awt, awr [Sa x A x N]; avar [A x N]). Calls on more than ``MIN_CHUNK`` pixels per thread
    are split over ``torch.get_num_threads()`` threads (ctypes releases the GIL)."""
    lib = _library()
    k, n = depth.shape
    h, wdt, _ = pairs.shape
    if mk.shape != (k, n, 3) or px.shape != (n,) or w.shape != (len(window), n) \
            or valid.shape != pairs.shape[:2]:
        raise ValueError("native.view_cost: inconsistent shapes")
    pairs, valid, window = _c(pairs), _c(valid, torch.uint8), _c(window)
    A, b = _c(A), _c(b)
    cost, ok = torch.empty(k, n), torch.empty(k, n, dtype=torch.uint8)
    flat = torch.empty(k, n, dtype=torch.int64)
    na = 0 if anchors is None else anchors[0].shape[0]
    threads = max(1, min(torch.get_num_threads(), n // MIN_CHUNK))
    bounds = [n * i // threads for i in range(threads + 1)]

    def part(i: int) -> None:
        lo, hi = bounds[i], bounds[i + 1]
        cut = [_c(t[..., lo:hi]) for t in (px, py, depth, w, wr, var_r)]
        cut.insert(3, _c(mk[:, lo:hi]))
        if anchors is None:
            a_cut, a_win = [None] * 5, None
        else:
            ax, ay, a_win, awt, awr, avar = anchors
            a_cut, a_win = [_c(t[..., lo:hi]) for t in (ax, ay, awt, awr, avar)], _c(a_win)
        out = [cost, ok, flat] if threads == 1 else [
            torch.empty(k, hi - lo, dtype=t.dtype) for t in (cost, ok, flat)]

        def ptr(t):
            return None if t is None else t.data_ptr()

        lib.colmask_view_cost(
            pairs.data_ptr(), valid.data_ptr(), h, wdt, A.data_ptr(), b.data_ptr(),
            *(ptr(t) for t in cut[:4]), k, hi - lo, window.data_ptr(), len(window),
            *(ptr(t) for t in cut[4:]), na, ptr(a_cut[0]), ptr(a_cut[1]), ptr(a_win),
            0 if a_win is None else len(a_win), *(ptr(t) for t in a_cut[2:]),
            centre_weight, int(exact), *(ptr(t) for t in out))
        if threads > 1:
            for dst, src in zip((cost, ok, flat), out, strict=True):
                dst[:, lo:hi] = src

    if threads == 1:
        part(0)
    else:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(part, range(threads)))
    return cost, ok.bool(), flat
