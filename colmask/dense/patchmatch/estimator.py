"""Mask-constrained PatchMatch stereo in the APD-MVS family (paper section 3.4), in PyTorch.

One code path for CPU and CUDA, vectorised over pixels: a checkerboard half
of the reference image is one batch of hypotheses. Per pixel the hypothesis
is a plane in the reference camera, ``n . X + d = 0`` with X = z * K^-1 p;
a source view sees the pixel's support window through the plane-induced
homography ``H = K_s (R - t n^T / d) K_r^-1`` (``grid_sample``).

The validity map constrains everything (Eqs. 16-19): a mask-invalid
reference pixel is never estimated, a source view whose projected centre is
mask-invalid (or outside the image) drops out of the aggregation for that
hypothesis, a hypothesis with no valid source left costs +inf, and the
anchors of a weak pixel's deformable support must be mask-valid (none left:
only the centre term).

Shapes: N pixels in a batch, K hypotheses per pixel, V source views, S
samples per support window. Intensities are grey levels 0-255 (the unit of
Table A1's sigma_color).
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from colmask.dense.patchmatch.kernels import native
from colmask.dense.validity import DenseMasks
from colmask.dense.workspace import View, Workspace


@dataclass(frozen=True, kw_only=True)
class PatchMatchOptions:
    num_sources: int = 4  # sources matched per reference (Table A1: top 4 ...)
    max_candidates: int = 32  # ... of at most 32 ranked candidates (Table A1)
    scales: tuple[int, ...] = (2, 1)  # downsampling per round, coarse to fine (Table A1: 2, 1)
    iterations: tuple[int, ...] = (
        3,
        3,
    )  # checkerboard passes per round (Table A1: max_iterations 3)
    geometric_iterations: int = 1  # passes with the geometric term, once all photometric maps exist
    window_radius: int = 5  # px, strong support radius (Table A1: 5)
    window_step: int = 2  # px, strong support increment (Table A1: 2) -> offsets +-1, +-3, +-5
    sparse_window: bool = False  # keep every other window sample (checkerboard): half the cost
    affine_window: bool = True  # first-order warp per window; False: exact (docs/dense.md)
    compile: bool = False  # torch.compile the NCC and the affine grid (needs a C++ compiler)
    # the matching cost's implementation: "native" = ncc.c on the CPU (built on first use),
    # "torch" = PyTorch (the CUDA path), "auto" = native on a CPU where it builds with AVX2
    kernel: str = "auto"
    anchor_radius: int = 5  # px, weak-pixel anchor window radius (Table A1: 5)
    anchor_step: int = 5  # px, anchor window increment (Table A1: 5) -> 3 x 3 samples
    sigma_spatial: float = 5.0  # px, bilateral NCC weight (Table A1: 5)
    sigma_color: float = 3.0  # grey levels, bilateral NCC weight (Table A1: 3)
    depth_range_scale: tuple[float, float] = (0.6, 1.2)  # x sparse dmin / dmax (Table A1)
    far_lines: tuple[int, ...] = tuple(range(3, 24, 2))  # px, ACMM far-line candidate distances
    refine_candidates: int = 4  # random / perturbed hypotheses per refinement step (ACMM: 6)
    depth_perturbation: float = 0.02  # relative depth, first refinement (APD: +-2 %)
    normal_perturbation_deg: float = 10.0  # deg, first refinement; both halve every pass
    deformable: bool = True  # deformable support for weak pixels, from the second round (APD)
    centre_weight: float = 0.25  # lambda of Eq. 19 (APD-MVS code)
    anchor_directions: int = 8  # anchor search directions (APD: 8)
    anchor_radii: tuple[int, ...] = (2, 4, 8, 16, 32)  # px at full scale (APD)
    weak_cost: float = 0.5  # cost above which a pixel is unreliable (APD: 0.5)
    weak_std: float = 2.0  # grey levels: weighted window std below this is weak texture
    good_cost: float = (
        0.8  # view selection: 'good' cost threshold at pass 0 (ACMM: 0.8 exp(-i^2/90))
    )
    geometric_weight: float = 0.2  # weight of the forward-backward reprojection error (APD: 0.2)
    geometric_max_px: float = 3.0  # px, the reprojection error is capped here (APD: 3)
    max_cost: float = 0.6  # final cost at or above this: no depth (unreliable)
    # px at the matching scale: each written normal is the mean over its (2r+1)^2 neighbours
    # whose depth is within normal_smoothing_depth of its own (docs/dense.md, "Smoothed
    # normals"); 0 = the planes' own normals
    normal_smoothing: int = 4
    normal_smoothing_depth: float = 0.01  # relative depth (the fusion's tau_d, Table A1)
    batch_elements: int = 1 << 20  # N * K * S per batch: bounds memory, fits CPU caches
    source_cache: int = 12  # source images kept decoded (bounded cache)
    seed: int = 0  # random initialisation and refinement


PRESETS = {
    "paper": PatchMatchOptions(),
    # half-resolution matching, upsampled along the planes: a quarter of the pixels
    "fast": PatchMatchOptions(
        scales=(4, 2),
        iterations=(3, 2),
        sparse_window=True,
        refine_candidates=2,
        far_lines=(3, 7, 11, 15, 19, 23),
        anchor_directions=4,
    ),
}


@dataclass
class Frame:
    """One image at one scale on the device.

    gray: [H x W] float32 0-255; valid: [H x W] bool (True = valid);
    K: [3 x 3] float64 scaled intrinsics; R, t: cam_from_world.
    """

    gray: torch.Tensor
    valid: torch.Tensor
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.gray.shape)


@dataclass
class DepthResult:
    """depth: [H x W] z (m, 0 = none); normal: [H x W x 3] camera frame; cost: [H x W]
    (2 = none); weak: [H x W] bool unreliable pixels; sources: view indices used."""

    depth: np.ndarray
    normal: np.ndarray
    cost: np.ndarray
    weak: np.ndarray


def scaled_intrinsics(
    K: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]
) -> np.ndarray:
    """K for an image resized from (w, h) to (w', h'), pixel centres at integers."""
    sx, sy = new_size[0] / size[0], new_size[1] / size[1]
    K = K.copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


class FrameCache:
    """Decoded images per (view, scale), least recently used dropped past ``size``."""

    def __init__(self, ws: Workspace, masks: DenseMasks | None, device: torch.device,
                 size: int) -> None:
        self.ws, self.masks, self.device, self.size = ws, masks, device, size
        self._frames: OrderedDict[tuple[int, int], Frame] = OrderedDict()
        self._full: OrderedDict[int, tuple[np.ndarray, np.ndarray | None]] = OrderedDict()

    def _decoded(self, view: View) -> tuple[np.ndarray, np.ndarray | None]:
        if view.index in self._full:
            self._full.move_to_end(view.index)
            return self._full[view.index]
        rgb = self.ws.read_rgb(view)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        valid = self.masks.valid(view) if self.masks is not None else None
        self._full[view.index] = (gray, valid)
        while len(self._full) > 2:
            self._full.popitem(last=False)
        return gray, valid

    def get(self, view: View, scale: int) -> Frame:
        key = (view.index, scale)
        if key in self._frames:
            self._frames.move_to_end(key)
            return self._frames[key]
        gray, valid = self._decoded(view)
        size = (view.width, view.height)
        new_size = (max(1, round(view.width / scale)), max(1, round(view.height / scale)))
        if valid is None:
            valid = np.ones((view.height, view.width), bool)
        if scale != 1:
            gray = cv2.resize(gray, new_size, interpolation=cv2.INTER_AREA)
            # a coarse pixel is valid only if every full-resolution pixel under it is
            valid = (
                cv2.resize(valid.astype(np.float32), new_size, interpolation=cv2.INTER_AREA) > 0.999
            )
        frame = Frame(
            gray=torch.from_numpy(np.ascontiguousarray(gray)).to(self.device),
            valid=torch.from_numpy(np.ascontiguousarray(valid)).to(self.device),
            K=scaled_intrinsics(view.K, size, new_size),
            R=view.R,
            t=view.t,
        )
        self._frames[key] = frame
        while len(self._frames) > self.size:
            self._frames.popitem(last=False)
        return frame


def window_offsets(radius: int, step: int, sparse: bool = False) -> np.ndarray:
    """[S x 2] int (dx, dy) support samples: +-1, +-3, ... for an even step, 0, +-step, ... else."""
    if step % 2 == 0:
        axis = np.arange(-radius, radius + 1, step)  # e.g. -5, -3, -1, 1, 3, 5
        axis = axis if 0 not in axis else np.arange(-radius + step // 2, radius + 1, step)
    else:
        axis = np.arange(-(radius // step) * step, radius + 1, step)  # e.g. -5, 0, 5
    dx, dy = np.meshgrid(axis, axis)
    offsets = np.stack([dx.ravel(), dy.ravel()], 1)
    if sparse:
        ix, iy = np.meshgrid(np.arange(len(axis)), np.arange(len(axis)))
        offsets = offsets[((ix + iy) % 2 == 0).ravel()]
    return offsets.astype(np.int64)


def _resize_nearest(t: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """[H x W] or [H x W x C] map resampled to ``shape`` (nearest; a no-op at that size)."""
    if tuple(t.shape[:2]) == tuple(shape):
        return t
    x = t[None, None] if t.ndim == 2 else t.permute(2, 0, 1)[None]
    x = F.interpolate(x.float(), size=tuple(shape), mode="nearest")[0]
    return x[0] if t.ndim == 2 else x.permute(1, 2, 0)


def _propagation_regions(far_lines: tuple[int, ...]) -> list[np.ndarray]:
    """ACMM's eight candidate regions: four near V shapes and four far lines, as (dx, dy) px.

    Every offset has odd |dx| + |dy|, so a pixel of one checkerboard colour
    only draws from pixels of the other colour, which the previous half-pass updated.
    """
    v_up = np.array([(0, -1), (-1, -2), (1, -2), (-2, -3), (2, -3), (-3, -4), (3, -4)])
    line_up = np.array([(0, -k) for k in far_lines])
    regions = []
    for base in (v_up, line_up):
        off = base
        for _ in range(4):
            regions.append(off.copy())
            off = np.stack([-off[:, 1], off[:, 0]], 1)  # rotate by 90 deg
    return regions


class _Reference:
    """Per-reference state at one scale: hypotheses as flat [H*W] maps."""

    def __init__(self, frame: Frame, depth_range: tuple[float, float], device) -> None:
        self.frame = frame
        self.H, self.W = frame.shape
        self.lo, self.hi = depth_range
        ys, xs = torch.meshgrid(
            torch.arange(self.H, device=device), torch.arange(self.W, device=device), indexing="ij"
        )
        self.x, self.y = xs.reshape(-1), ys.reshape(-1)
        pix = torch.stack(
            [self.x.float(), self.y.float(), torch.ones_like(self.x, dtype=torch.float32)], 1
        )
        K_inv = torch.as_tensor(np.linalg.inv(frame.K), dtype=torch.float32, device=device)
        self.rays = pix @ K_inv.T  # [HW x 3] K^-1 p
        self.K_inv = K_inv
        self.valid = frame.valid.reshape(-1)
        self.gray = frame.gray.reshape(-1)
        n = self.H * self.W
        self.depth = torch.zeros(n, device=device)
        self.normal = torch.zeros(n, 3, device=device)
        self.normal[:, 2] = -1
        self.cost = torch.full((n,), math.inf, device=device)
        self.weak = torch.zeros(n, dtype=torch.bool, device=device)
        self.anchors: torch.Tensor | None = None  # [HW x A] flat anchor index, -1 = none
        self.windows: dict[str, tuple] = {}  # PatchMatch._window_stats, per window kind


def ncc_cost(w: torch.Tensor, wr: torch.Tensor, var_r: torch.Tensor, s: torch.Tensor):
    """Bilateral-weighted NCC cost [K x N] in [0, 2] (2 = undefined).

    w: [S x N] reference weights summing to 1 over S; wr: [S x N] w times the reference
    samples minus their weighted mean; var_r: [N] their weighted variance; s: [S x K x N]
    source samples. Any leading batch dimensions of N broadcast alike (the anchor windows:
    w [S x A x 1 x N], s [S x A x K x N]). Sample-major and pixel-minor, so that the
    weighted sums accumulate one sample at a time over contiguous planes with the weights
    running along them (twice as fast as pixel-major planes, whose weights broadcast over
    short rows of K). The samples are taken relative to the first one: variance and
    covariance do not change, but the one-pass variance no longer cancels grey levels of
    ~255^2 in float32 (a flat window's variance would be noise otherwise).
    """
    mean_s = torch.zeros(s.shape[1:], device=s.device)
    cov, sq, x = torch.zeros_like(mean_s), torch.zeros_like(mean_s), torch.empty_like(mean_s)
    for s_j, w_j, wr_j in zip(s.unbind(0), w.unbind(0), wr.unbind(0), strict=True):
        torch.sub(s_j, s[0], out=x)
        mean_s.addcmul_(x, w_j)
        cov.addcmul_(x, wr_j)
        sq.addcmul_(x.mul_(x), w_j)
    var_s = sq - mean_s**2
    ok = (var_s > 1e-5) & (var_r > 1e-5)
    ncc = cov / torch.sqrt((var_r * var_s).clamp_min(1e-12))
    return torch.where(ok, (1 - ncc).clamp(0, 2), torch.full_like(ncc, 2.0))


def affine_grid(col0, col1, num, basis) -> torch.Tensor:
    """grid_sample coordinates [1 x S x C*K*N x 2] of windows around C centres q per pixel,
    through the homography H expanded to first order about each centre:
    ``g + dx J_x + dy J_y``, exact at the centre, for the offsets in ``basis`` [S x 3] (rows
    1, dx, dy). One matrix product instead of a perspective division per sample
    (``affine_window``, docs/dense.md). col0, col1: H's first two columns [K x N x 3];
    num: H q [C x K x N x 3], normalised source coordinates; hypothesis-major and
    pixel-minor throughout, as ``ncc_cost`` takes the samples."""
    c, k, n, _ = num.shape
    inv_z = num[..., 2:].clamp_min(1e-8).reciprocal()
    terms = torch.empty(3, c, k, n, 2, device=num.device)  # g, J_x, J_y
    g = torch.mul(num[..., :2], inv_z, out=terms[0])
    for col, out in zip((col0, col1), terms[1:], strict=True):
        torch.mul(torch.addcmul(col[..., :2], g, col[..., 2:], value=-1), inv_z, out=out)
    grid = torch.mm(basis, terms.reshape(3, -1))  # [S x C*K*N*2]
    return grid.reshape(1, len(basis), c * k * n, 2)


def _sample(gray: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples [1 x 1 x A x B] of ``gray`` [H x W] at ``grid`` [1 x A x B x 2]
    (normalised coordinates, -1 and 1 at the border pixel centres; clamped to the border)."""
    return F.grid_sample(gray[None, None], grid, mode="bilinear", padding_mode="border",
                         align_corners=True)


def smooth_normals(depth: torch.Tensor, normal: torch.Tensor, radius: int,
                   max_rel_depth: float) -> torch.Tensor:
    """Normals [H x W x 3], each the normalised mean over the (2 radius + 1)^2 pixels around it
    whose depth [H x W] is within ``max_rel_depth`` of its own (its own included); pixels
    without depth (0) keep theirs. The photometric cost barely sees a plane's tilt over an
    11-pixel window at small baselines, so single normals scatter by several degrees while
    the depths agree (docs/dense.md, "Smoothed normals"); depth-similar neighbours lie on
    the same surface, and their mean keeps edges and thin occluders apart from the ground."""
    H, W = depth.shape
    r = int(radius)
    d = F.pad(depth, (r, r, r, r))
    n = F.pad(normal.permute(2, 0, 1), (r, r, r, r))  # [3 x H+2r x W+2r]
    total = torch.zeros(3, H, W, dtype=normal.dtype, device=normal.device)
    tol = max_rel_depth * depth
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            # within tol of a positive depth: a neighbour without depth (0) never counts
            near = (d[dy : dy + H, dx : dx + W] - depth).abs() <= tol
            total.addcmul_(n[:, dy : dy + H, dx : dx + W], near.to(normal.dtype))
    smoothed = F.normalize(total, dim=0).permute(1, 2, 0)
    return torch.where((depth > 0)[..., None], smoothed, normal)


KERNELS = ("auto", "native", "torch")  # PatchMatchOptions.kernel, colmask mvs --kernel
NATIVE_BATCH = 1 << 16  # pixels per native call: ~25 MB of hypotheses and scratch at K = 12


def resolve_kernel(kernel: str, device: torch.device) -> str:
    """"native" or "torch" for ``PatchMatchOptions.kernel`` on ``device``. "auto": native on the
    CPU where it builds with its AVX2 path (without it, the plain C loops are no faster than
    PyTorch); a failed build falls back to "torch" with a warning. "native" raises instead."""
    if kernel not in KERNELS:
        raise ValueError(f"unknown PatchMatch kernel {kernel!r}; valid: {', '.join(KERNELS)}")
    if kernel == "torch" or (kernel == "auto" and device.type != "cpu"):
        return "torch"
    if device.type != "cpu":
        raise native.NativeUnavailable(f"the native kernel runs on the CPU, not {device}")
    try:
        native.load()
    except native.NativeUnavailable as exc:
        if kernel == "native":
            raise
        warnings.warn(f"{exc}; PatchMatch's cost runs in PyTorch, about 4 times slower",
                      stacklevel=3)
        return "torch"
    return "native" if kernel == "native" or native.vectorised() else "torch"


def _compiled(fn):
    """``fn`` through torch.compile (dynamic shapes); eager ``fn`` from the first call on
    where compiling fails (no C++ compiler, an unsupported platform), with a warning."""
    compiled = torch.compile(fn, dynamic=True)
    current = [compiled]

    def call(*args):
        if current[0] is compiled:
            try:
                return compiled(*args)
            except Exception as exc:  # noqa: BLE001 - any compiler failure: run eagerly
                warnings.warn(f"torch.compile failed ({type(exc).__name__}: {exc}); PatchMatch "
                              "runs without it", stacklevel=2)
                current[0] = fn
        return fn(*args)

    return call


class PatchMatch:
    """Estimates one reference view's depth and normal map from its source views."""

    def __init__(self, options: PatchMatchOptions, device: str | torch.device = "cpu") -> None:
        self.o = options
        self.device = torch.device(device)
        # torch.compile works on the PyTorch cost: asking for it chooses that kernel
        kernel = "torch" if options.compile and options.kernel == "auto" else options.kernel
        self.native = resolve_kernel(kernel, self.device) == "native"
        self.window = torch.as_tensor(
            window_offsets(options.window_radius, options.window_step, options.sparse_window),
            device=self.device,
        )
        # torch.compile fuses the elementwise work; grid_sample stays eager (inductor's
        # decomposition of it is slower than ATen's kernel on the CPU)
        self._ncc, self._affine_grid = (
            (_compiled(ncc_cost), _compiled(affine_grid)) if options.compile
            else (ncc_cost, affine_grid)
        )
        self.anchor_window = torch.as_tensor(
            window_offsets(options.anchor_radius, options.anchor_step), device=self.device
        )
        self.window_f, self.anchor_window_f = self.window.float(), self.anchor_window.float()
        # [S x 3] rows (1, dx, dy) of each window, for the affine warp
        self.window_basis, self.anchor_basis = (
            torch.cat([torch.ones(len(w), 1, device=self.device), w.float()], 1)
            for w in (self.window, self.anchor_window)
        )
        self.regions = [
            torch.as_tensor(r, device=self.device) for r in _propagation_regions(options.far_lines)
        ]
        self.pad = int(max(max(abs(r).max() for r in _propagation_regions(options.far_lines)), 1))
        self.native_regions = native.Regions(self.regions) if self.native else None

    # --- public -------------------------------------------------------------------------

    def estimate(
        self,
        ref: list[Frame],
        sources: list[list[Frame]],
        depth_range: tuple[float, float],
        *,
        seed: int = 0,
        init: DepthResult | None = None,
        source_depths: list[np.ndarray | None] | None = None,
        full: Frame | None = None,
    ) -> DepthResult:
        """Depth of ``ref`` (one Frame per scale in ``options.scales``) from ``sources``.

        sources: per source view, its Frames at the same scales. Without ``init``
        this runs the photometric rounds (random init, coarse to fine); with it
        (full-scale maps) the geometric-consistency passes against
        ``source_depths`` ([H_s x W_s] float32 z-depth per source, 0 = none).
        Maps of another size than the last scale's are resampled (nearest). ``full``:
        the full-resolution reference Frame; when the last scale is coarser, the result
        is upsampled to it along each pixel's plane.
        """
        if len(ref) != len(self.o.scales) or any(len(s) != len(ref) for s in sources):
            raise ValueError("ref and every source need one Frame per scale")
        gen = torch.Generator(device=self.device).manual_seed(self.o.seed * 1_000_003 + seed)
        self.gen = gen
        if init is None:
            state = None
            for r, scale in enumerate(self.o.scales):
                srcs = [s[r] for s in sources]
                new = _Reference(ref[r], depth_range, self.device)
                self._setup_sources(new, srcs, None)
                if state is None:
                    self._random_init(new)
                else:
                    self._upsample(state, new)
                    if self.o.deformable:
                        self._find_anchors(new, scale)
                active = new.valid.nonzero().squeeze(1)
                self._evaluate_current(new, active)
                for it in range(self.o.iterations[r]):
                    self._iteration(new, it)
                if self.o.deformable:
                    self._mark_weak(new)
                state = new
        else:
            state = _Reference(ref[-1], depth_range, self.device)
            self._setup_sources(state, [s[-1] for s in sources], source_depths)
            self._load(state, init)
            if self.o.deformable:
                self._find_anchors(state, self.o.scales[-1])
            self._evaluate_current(state, state.valid.nonzero().squeeze(1))
            for it in range(self.o.geometric_iterations):
                self._iteration(state, it + self.o.iterations[-1])
        return self._result(state, full)

    # --- set-up -------------------------------------------------------------------------

    def _setup_sources(self, st: _Reference, srcs: list[Frame], depths) -> None:
        """Per source: A = N K_s R K_r^-1 and b = N K_s t (N: pixel -> grid_sample coords)."""
        self.srcs = srcs
        self.A, self.b, self.src_depth, self.rel = [], [], [], []
        K_r_inv = np.linalg.inv(st.frame.K)
        for i, s in enumerate(srcs):
            h, w = s.shape
            norm = np.array([[2 / max(w - 1, 1), 0, -1], [0, 2 / max(h - 1, 1), -1], [0, 0, 1]])
            R = s.R @ st.frame.R.T  # src_from_ref
            t = s.t - R @ st.frame.t
            self.A.append(
                torch.as_tensor(norm @ s.K @ R @ K_r_inv, dtype=torch.float32, device=self.device)
            )
            self.b.append(torch.as_tensor(norm @ s.K @ t, dtype=torch.float32, device=self.device))
            self.rel.append((R, t))
            d = (
                None
                if depths is None or depths[i] is None
                else torch.as_tensor(depths[i], device=self.device)
            )
            if d is not None and tuple(d.shape) != s.shape:
                d = _resize_nearest(d, s.shape)
            self.src_depth.append(d)
        self.geometric = depths is not None
        self.native_views = None
        if self.native:  # each source as ncc.c reads it
            self.native_views = native.SourceViews([
                {"gray": s.gray, "valid": s.valid, "depth": d, "A": A,
                 "b": b, "K_inv": np.linalg.inv(s.K), "R": R, "t": t}
                for s, d, A, b, (R, t) in zip(srcs, self.src_depth, self.A, self.b, self.rel,
                                              strict=True)
            ])

    def _random_hypotheses(
        self, st: _Reference, idx: torch.Tensor, k: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """[N x k] depths uniform in range and [N x k x 3] unit normals facing the camera."""
        n = len(idx)
        u = torch.rand(n, k, generator=self.gen, device=self.device)
        depth = st.lo + u * (st.hi - st.lo)
        normal = torch.randn(n, k, 3, generator=self.gen, device=self.device)
        normal = F.normalize(normal, dim=-1)
        facing = (normal * st.rays[idx, None, :]).sum(-1, keepdim=True)
        return depth, torch.where(facing > 0, -normal, normal)

    def _random_init(self, st: _Reference) -> None:
        idx = st.valid.nonzero().squeeze(1)
        depth, normal = self._random_hypotheses(st, idx, 1)
        st.depth[idx], st.normal[idx] = depth[:, 0], normal[:, 0]

    def _upsample(self, coarse: _Reference, fine: _Reference) -> None:
        """Nearest-neighbour upsampling of the hypotheses and weak flags (APD)."""

        def up(t: torch.Tensor, c: int) -> torch.Tensor:
            t = t.reshape(coarse.H, coarse.W, c).permute(2, 0, 1)[None].float()
            return (
                F.interpolate(t, size=(fine.H, fine.W), mode="nearest")[0]
                .permute(1, 2, 0)
                .reshape(-1, c)
            )

        fine.depth = up(coarse.depth, 1)[:, 0]
        fine.normal = F.normalize(up(coarse.normal, 3), dim=-1)
        fine.weak = up(coarse.weak, 1)[:, 0] > 0.5
        # pixels the coarse mask excluded but the fine one keeps start from a random guess
        fresh = fine.valid & ((fine.depth <= 0) | ~torch.isfinite(fine.depth))
        if fresh.any():
            idx = fresh.nonzero().squeeze(1)
            d, n = self._random_hypotheses(fine, idx, 1)
            fine.depth[idx], fine.normal[idx] = d[:, 0], n[:, 0]

    def _load(self, st: _Reference, init: DepthResult) -> None:
        dev, shape = self.device, (st.H, st.W)
        depth = _resize_nearest(torch.as_tensor(init.depth, device=dev).float(), shape)
        normal = _resize_nearest(torch.as_tensor(init.normal, device=dev).float(), shape)
        weak = _resize_nearest(torch.as_tensor(init.weak, device=dev).float(), shape)
        st.depth = depth.reshape(-1).clone()
        st.normal = F.normalize(normal.reshape(-1, 3), dim=-1)
        st.weak = weak.reshape(-1) > 0.5
        missing = st.valid & (st.depth <= 0)
        if missing.any():  # rejected photometric pixels get a fresh start
            idx = missing.nonzero().squeeze(1)
            d, n = self._random_hypotheses(st, idx, 1)
            st.depth[idx], st.normal[idx] = d[:, 0], n[:, 0]

    def _mark_weak(self, st: _Reference) -> None:
        """Unreliable pixels: high cost or a flat window (APD scans a cost curve: docs/dense.md)."""
        std = self._window_std(st)
        st.weak = st.valid & ((st.cost > self.o.weak_cost) | (std < self.o.weak_std))

    def _window_std(self, st: _Reference) -> torch.Tensor:
        return self._window_stats(st, "centre")[2].sqrt()

    def _window_stats(self, st: _Reference, which: str):
        """Reference side of the cost for every pixel, computed once per scale: bilateral
        weights w [S x HW] (summing to 1 over S), w times the samples minus their weighted
        mean [S x HW] and the weighted variance [HW] of the ``centre`` or an ``anchor``
        window; sample-major as ``ncc_cost`` takes them."""
        if which not in st.windows:
            offsets = self.window if which == "centre" else self.anchor_window
            if self.native:  # ncc.c: the same, without [N x S] sample tensors
                st.windows[which] = native.window_stats(st.gray.reshape(st.H, st.W), offsets,
                                                        self.o.sigma_spatial, self.o.sigma_color)
            else:
                st.windows[which] = self._window_stats_torch(st, offsets)
        return st.windows[which]

    def _window_stats_torch(self, st: _Reference, offsets: torch.Tensor):
        n = st.H * st.W
        w = torch.empty(len(offsets), n, device=self.device)
        wr, var = torch.empty_like(w), torch.empty(n, device=self.device)
        step = max(1, self.o.batch_elements // len(offsets))
        for start in range(0, n, step):
            idx = torch.arange(start, min(start + step, n), device=self.device)
            r, wb = self._ref_samples(st, idx, offsets, None)
            rc = r - (wb * r).sum(-1, keepdim=True)
            w[:, idx], wr[:, idx] = wb.T, (wb * rc).T
            var[idx] = (wb * rc * rc).sum(-1).clamp_min(0)
        return w, wr, var

    def _find_anchors(self, st: _Reference, scale: int) -> None:
        """Per weak pixel up to ``anchor_directions`` anchors: the nearest strong, mask-valid
        pixel along each direction at ``anchor_radii`` (scaled to this scale): Eq. 19's set."""
        weak = st.weak & st.valid
        st.anchors = None
        if not self.o.deformable or not weak.any():
            return
        strong = st.valid & ~st.weak
        idx = weak.nonzero().squeeze(1)
        angles = torch.arange(self.o.anchor_directions, device=self.device) * (
            2 * math.pi / self.o.anchor_directions
        )
        # one random rotation per image: the pattern is not axis-locked (APD's rotation trials)
        angles = angles + torch.rand(1, generator=self.gen, device=self.device) * (
            2 * math.pi / self.o.anchor_directions
        )
        radii = torch.as_tensor(self.o.anchor_radii, device=self.device).float() / scale
        dx = (torch.cos(angles)[:, None] * radii[None]).round().long()  # [A x R]
        dy = (torch.sin(angles)[:, None] * radii[None]).round().long()
        ax = st.x[idx, None, None] + dx[None]
        ay = st.y[idx, None, None] + dy[None]
        inside = (ax >= 0) & (ax < st.W) & (ay >= 0) & (ay < st.H)
        flat = ay.clamp(0, st.H - 1) * st.W + ax.clamp(0, st.W - 1)
        hit = inside & strong[flat]  # [N x A x R]
        first = hit.float().argmax(-1)  # nearest radius that hits
        found = hit.any(-1)
        chosen = flat.gather(-1, first[..., None])[..., 0]
        anchors = torch.full(
            (st.H * st.W, self.o.anchor_directions), -1, dtype=torch.long, device=self.device
        )
        anchors[idx] = torch.where(found, chosen, torch.full_like(chosen, -1))
        st.anchors = anchors

    # --- the matching cost --------------------------------------------------------------

    def _ref_samples(
        self, st: _Reference, idx, offsets, centres
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference samples [N x S] and normalised bilateral weights [N x S] around ``centres``
        ([N] flat index, default ``idx``), clamped at the border."""
        c = idx if centres is None else centres
        cx, cy = st.x[c], st.y[c]
        sx = (cx[:, None] + offsets[None, :, 0]).clamp(0, st.W - 1)
        sy = (cy[:, None] + offsets[None, :, 1]).clamp(0, st.H - 1)
        r = st.gray[sy * st.W + sx]
        spatial = (offsets.float() ** 2).sum(-1) / (2 * self.o.sigma_spatial**2)
        colour = (r - st.gray[c][:, None]) ** 2 / (2 * self.o.sigma_color**2)
        w = torch.exp(-spatial[None] - colour)
        return r, w / w.sum(-1, keepdim=True)

    def _evaluate(
        self, st: _Reference, idx: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor, it: int
    ):
        """Aggregated cost [N x K] of hypotheses ``depth`` [N x K], ``normal`` [N x K x 3] at pixels
        ``idx`` [N], +inf where out of range or no source view is valid."""
        n, k = depth.shape
        if normal.shape != (n, k, 3) or idx.shape != (n,):
            raise ValueError(f"bad hypothesis shapes {tuple(depth.shape)}, {tuple(normal.shape)}")
        out = torch.empty(n, k, device=self.device)
        if st.anchors is not None:  # weak pixels with anchors take the (wider) deformable path
            deform = (st.anchors[idx] >= 0).any(1)
            groups = [(~deform).nonzero().squeeze(1), deform.nonzero().squeeze(1)]
        else:
            groups = [torch.arange(n, device=self.device)]
        for g, rows in enumerate(groups):
            s_total = len(self.window) + g * self.o.anchor_directions * len(self.anchor_window)
            # ncc.c keeps no samples in memory: its batches only bound the per-call overhead
            step = NATIVE_BATCH if self.native else max(64, self.o.batch_elements // (k * s_total))
            for start in range(0, len(rows), step):
                r = rows[start : start + step]
                out[r] = self._evaluate_batch(
                    st, idx[r], depth[r], normal[r], it, deformable=g == 1
                )
        return out

    def _evaluate_batch(self, st, idx, depth, normal, it, deformable):
        """``_evaluate`` of one batch. PyTorch works it hypothesis-major: [K x N] planes with
        the pixels running along them, the layout ``affine_grid`` and ``ncc_cost`` take.
        Returns [N x K]."""
        anchors = st.anchors[idx] if deformable else None  # [N x A], -1 = none
        if anchors is not None and not (anchors >= 0).any():
            anchors = None
        if self.native:  # ncc.c: the planes, the costs and their aggregation in one call
            return self._native_cost(st, idx, depth, normal, anchors, it)
        depth = depth.T.contiguous()  # [K x N]
        normal = normal.transpose(0, 1).contiguous()  # [K x N x 3]
        rays = st.rays[idx]  # [N x 3]
        # plane n.X + d = 0 through X = z K^-1 p; m = n / d as a row vector times K_r^-1
        d = -depth * (normal * rays).sum(-1)  # [K x N]
        mK = (normal / d.clamp_min(1e-9)[..., None]) @ st.K_inv  # [K x N x 3]
        anchors = None if anchors is None else anchors.T  # [A x N]
        costs, valids = [], []
        for v, (c, ok, flat) in enumerate(self._view_costs_torch(st, idx, depth, mK, anchors)):
            if self.geometric and self.src_depth[v] is not None:
                c = c + self.o.geometric_weight * self._reprojection_error(st, v, idx, flat, ok)
            costs.append(c)
            valids.append(ok)
        agg = self._aggregate(torch.stack(costs, -1), torch.stack(valids, -1), it, depth, st)
        # a plane seen from behind (n . ray >= 0) is no hypothesis at all
        return torch.where(d > 1e-9, agg, torch.full_like(agg, math.inf)).T

    def _native_cost(self, st, idx, depth, normal, anchors, it):
        """The aggregated cost [N x K] from ncc.c: the planes, ``_view_costs_torch``, the
        geometric term and ``_aggregate`` in one call."""
        anchor_args = None
        if anchors is not None:
            anchor_args = (anchors, self.anchor_window_f, self._window_stats(st, "anchor"))
        return native.cost(
            self.native_views, st.frame.K, st.K_inv, st.rays, idx, st.W, depth, normal,
            self.window_f, self._window_stats(st, "centre"), anchor_args,
            centre_weight=self.o.centre_weight, exact=not self.o.affine_window,
            good=self._good_cost(it), depth_range=(st.lo, st.hi),
            geometric_weight=self.o.geometric_weight if self.geometric else 0.0,
            geometric_max_px=self.o.geometric_max_px,
        )

    def _view_costs_torch(self, st, idx, depth, mK, anchors):
        """Per source view: cost [K x N] (Eq. 19 with ``anchors`` [A x N]), Eq. 17's validity
        [K x N] and the projected centre's source pixel [K x N] (flat); ncc.c computes the
        same on the CPU (``_native_cost``)."""
        k, n = depth.shape
        # reference side: the centre window, and for weak pixels with anchors, 3 x 3 anchor windows
        w_all, wr_all, var_all = self._window_stats(st, "centre")
        w, wr, var_r = w_all[:, idx], wr_all[:, idx], var_all[idx]
        px, py = st.x[idx].float(), st.y[idx].float()
        pix = torch.stack([px, py, torch.ones_like(px)], 1)  # [N x 3]
        if anchors is not None:
            has = anchors >= 0
            a = anchors.clamp_min(0)
            na, nw = len(anchors), len(self.anchor_window)
            wa_all, wra_all, vara_all = self._window_stats(st, "anchor")
            fa = a.reshape(-1)  # [A*N] anchor pixels
            wa, wra = (t[:, fa].reshape(nw, na, 1, n) for t in (wa_all, wra_all))
            var_a = vara_all[fa].reshape(na, 1, n)
            q_a = torch.stack([st.x[a], st.y[a], torch.ones_like(a)], -1).float()  # [A x N x 3]
            # m . q per anchor and hypothesis: [A x K x N] (q's third component is 1)
            mq = torch.addcmul(mK[..., 2], mK[..., 0], q_a[:, None, :, 0])
            mq.addcmul_(mK[..., 1], q_a[:, None, :, 1])
            has_f = has[:, None].float()  # [A x 1 x N]
            n_anchor = has_f.sum(0)  # [1 x N]
        s0 = len(self.window)
        if not self.o.affine_window:  # offsets [S x N] of every sample from p, exact warp
            qx = px[:, None] + self.window[None, :, 0]
            qy = py[:, None] + self.window[None, :, 1]
            if anchors is not None:
                off = self.anchor_window.repeat(na, 1)  # [A*nw x 2]
                flat_a = a.T[:, :, None].expand(-1, -1, nw).reshape(n, -1)
                qx = torch.cat([qx, st.x[flat_a] + off[None, :, 0]], 1)
                qy = torch.cat([qy, st.y[flat_a] + off[None, :, 1]], 1)
            dx, dy = (qx - px[:, None]).T, (qy - py[:, None]).T

        for v, src in enumerate(self.srcs):
            # H = A - b mK^T, the plane-induced homography into normalised source coordinates;
            # its value at the centre, H p = A p + b / z, needs no 3 x 3 per hypothesis
            A, b = self.A[v], self.b[v]
            num_c = (pix @ A.T) + b / depth[..., None]  # [K x N x 3]
            if self.o.affine_window:  # each window warped to first order about its own centre
                cols = [A[:, j] - b * mK[..., j, None] for j in (0, 1)]  # [K x N x 3] each
                grid = self._affine_grid(*cols, num_c[None], self.window_basis)
                c = self._ncc(w, wr, var_r, _sample(src.gray, grid).reshape(s0, k, n))
                if anchors is not None:
                    num_a = (q_a @ A.T)[:, None] - b * mq[..., None]  # [A x K x N x 3]
                    grid = self._affine_grid(*cols, num_a, self.anchor_basis)
                    samples = _sample(src.gray, grid).reshape(nw, na, k, n)
                    ca = self._ncc(wa, wra, var_a, samples)  # [A x K x N]
            else:  # the exact homography at every sample, all windows in one batch
                H = A - b[:, None] * mK[..., None, :]  # [K x N x 3 x 3]
                samples = self._warp(src.gray, H, num_c, dx, dy)
                c = self._ncc(w, wr, var_r, samples[:s0])
                if anchors is not None:  # [A*nw x K x N], anchor-major -> [nw x A x K x N]
                    anchor_samples = samples[s0:].reshape(na, nw, k, n).transpose(0, 1)
                    ca = self._ncc(wa, wra, var_a, anchor_samples)
            if anchors is not None:
                mean_anchor = (ca * has_f).sum(0) / n_anchor.clamp_min(1)  # [K x N]
                lam = self.o.centre_weight
                # Eq. 19: only mask-valid anchors count; none left -> centre term alone
                c = torch.where(n_anchor > 0, lam * c + (1 - lam) * mean_anchor, c)
            # Eq. 17: the view counts only if the projected centre is in front, inside, mask-valid
            zc = num_c[..., 2]
            gc = num_c[..., :2] / zc.clamp_min(1e-8)[..., None]
            h, wdt = src.shape
            sx = ((gc[..., 0] + 1) * (wdt - 1) / 2).round().long()
            sy = ((gc[..., 1] + 1) * (h - 1) / 2).round().long()
            inside = (zc > 1e-8) & (sx >= 0) & (sx < wdt) & (sy >= 0) & (sy < h)
            flat = sy.clamp(0, h - 1) * wdt + sx.clamp(0, wdt - 1)
            ok = inside & src.valid.reshape(-1)[flat]
            yield c, ok, flat

    def _warp(self, gray, H, num_c, dx, dy) -> torch.Tensor:
        """Source samples [S x K x N] of ``gray`` through the homographies H [K x N x 3 x 3]
        at p + (dx, dy): ``num_c`` = H p [K x N x 3], offsets dx, dy [S x N] from p. The
        homography is applied as H p + dx H[:, 0] + dy H[:, 1] per component."""
        k, n, _ = num_c.shape
        dx, dy = dx[:, None], dy[:, None]  # [S x 1 x N]
        gx, gy, gz = (
            torch.addcmul(torch.addcmul(num_c[..., i], dx, H[..., i, 0]), dy, H[..., i, 1])
            for i in range(3)
        )  # [S x K x N] each
        inv_z = gz.clamp_min(1e-8).reciprocal_()
        grid = torch.stack([gx.mul_(inv_z), gy.mul_(inv_z)], -1)  # [S x K x N x 2]
        return _sample(gray, grid.reshape(1, len(dx), k * n, 2)).reshape(len(dx), k, n)

    def _reprojection_error(self, st, v, idx, flat, ok) -> torch.Tensor:
        """Forward-backward reprojection error [K x N] (px, capped) through source ``v``'s
        depth map, for the source pixels ``flat`` [K x N] of the pixels ``idx`` [N] (+cap
        where ``ok`` is False)."""
        src = self.srcs[v]
        sx, sy = flat % src.shape[1], flat // src.shape[1]
        d_s = self.src_depth[v].reshape(-1)[flat]  # [K x N]
        R, t = self.rel[v]
        K_s_inv = torch.as_tensor(np.linalg.inv(src.K), dtype=torch.float32, device=self.device)
        pix = torch.stack([sx.float(), sy.float(), torch.ones_like(d_s)], -1)
        X_s = (pix @ K_s_inv.T) * d_s[..., None]
        # back into the reference: X_r = R^T (X_s - t)
        R_t = torch.as_tensor(R, dtype=torch.float32, device=self.device)
        t_t = torch.as_tensor(t, dtype=torch.float32, device=self.device)
        X_r = (X_s - t_t) @ R_t
        K_r = torch.as_tensor(st.frame.K, dtype=torch.float32, device=self.device)
        p = X_r @ K_r.T
        back = p[..., :2] / p[..., 2:].clamp_min(1e-8)
        err = torch.linalg.norm(back - torch.stack([st.x[idx], st.y[idx]], -1).float(), dim=-1)
        err = torch.where(
            (d_s > 0) & (p[..., 2] > 0) & ok, err, torch.full_like(err, self.o.geometric_max_px)
        )
        return err.clamp_max(self.o.geometric_max_px)

    def _good_cost(self, it: int) -> float:
        """View selection's threshold of a 'good' cost at pass ``it`` (ACMM: 0.8 exp(-i^2/90))."""
        return self.o.good_cost * math.exp(-(it**2) / 90)

    def _aggregate(self, cost, valid, it, depth, st) -> torch.Tensor:
        """ACMM-style view selection: a view's weight is the likelihood of its good costs among
        the K hypotheses; the aggregated cost [K x N] is the weighted mean over the views valid
        for each hypothesis, +inf when none is (Eq. 17) or the depth is out of range.
        cost, valid: [K x N x V]; depth: [K x N]."""
        good = self._good_cost(it)
        like = torch.where(
            valid & (cost < good), torch.exp(-(cost**2) / 0.18), torch.zeros_like(cost)
        )
        weight = like.mean(0)  # [N x V]
        weight = torch.where(weight.sum(-1, keepdim=True) > 0, weight, torch.ones_like(weight))
        wv = weight * valid.float()  # [K x N x V]
        total = wv.sum(-1)
        agg = (wv * cost).sum(-1) / total.clamp_min(1e-12)
        in_range = (depth >= st.lo) & (depth <= st.hi)
        return torch.where(
            (total > 0) & in_range & torch.isfinite(depth), agg, torch.full_like(agg, math.inf)
        )

    # --- propagation and refinement -----------------------------------------------------

    def _evaluate_current(self, st: _Reference, idx: torch.Tensor) -> None:
        if len(idx):
            st.cost[idx] = self._evaluate(st, idx, st.depth[idx, None], st.normal[idx, None], 0)[
                :, 0
            ]

    def _iteration(self, st: _Reference, it: int) -> None:
        for colour in (0, 1):
            idx = (st.valid & ((st.x + st.y) % 2 == colour)).nonzero().squeeze(1)
            if len(idx) == 0:
                continue
            self._propagate(st, idx, it)
            self._refine(st, idx, it)

    def _propagate(self, st: _Reference, idx: torch.Tensor, it: int) -> None:
        """Try the best (lowest own cost) neighbour of each of the 8 regions, plane-extrapolated."""
        self._keep_best(st, idx, *self._propagation_candidates(st, idx), it)

    def _propagation_candidates(self, st: _Reference, idx: torch.Tensor):
        """Per pixel of ``idx`` [N] and region, the neighbour of lowest cost (the first of
        equal ones), its plane met along the pixel's ray: depth [N x R], normal [N x R x 3]."""
        if self.native:  # ncc.c: the same candidates, without [N x M] index tensors
            return native.propagate(self.native_regions, st.cost, st.depth, st.normal, st.rays,
                                    (st.H, st.W), idx)
        P, H, W = self.pad, st.H, st.W
        cost_pad = F.pad(st.cost.reshape(1, H, W), (P, P, P, P), value=math.inf).reshape(-1)
        Wp = W + 2 * P
        base = (st.y[idx] + P) * Wp + st.x[idx] + P
        chosen = []
        for region in self.regions:
            cand = base[:, None] + region[None, :, 1] * Wp + region[None, :, 0]  # [N x M]
            best = cost_pad[cand].argmin(-1)
            off = region[best]  # [N x 2]
            nx = (st.x[idx] + off[:, 0]).clamp(0, W - 1)
            ny = (st.y[idx] + off[:, 1]).clamp(0, H - 1)
            chosen.append(ny * W + nx)
        nb = torch.stack(chosen, 1)  # [N x R]
        n_nb = st.normal[nb]  # [N x R x 3]
        z_nb = st.depth[nb]
        ray_nb = st.rays[nb]
        ray_p = st.rays[idx][:, None, :]
        denom = (n_nb * ray_p).sum(-1)
        z = (
            z_nb
            * (n_nb * ray_nb).sum(-1)
            / torch.where(denom.abs() > 1e-6, denom, torch.ones_like(denom))
        )
        z = torch.where((denom < -1e-6) & (z > 0), z, z_nb)
        # unusable neighbours (masked, never estimated) fall back to the pixel's own hypothesis
        usable = torch.isfinite(st.cost[nb])
        z = torch.where(usable, z, st.depth[idx, None])
        n_nb = torch.where(usable[..., None], n_nb, st.normal[idx, None])
        return z, n_nb

    def _refine(self, st: _Reference, idx: torch.Tensor, it: int) -> None:
        """Random and perturbed hypotheses around the current one (ACMM/APD refinement)."""
        k = self.o.refine_candidates
        if k <= 0:
            return
        z, n = st.depth[idx], st.normal[idx]
        z_rand, n_rand = self._random_hypotheses(st, idx, 1)
        scale = 0.5**it
        u = torch.rand(len(idx), generator=self.gen, device=self.device) * 2 - 1
        z_pert = z * (1 + self.o.depth_perturbation * scale * u)
        noise = torch.randn(len(idx), 3, generator=self.gen, device=self.device)
        n_pert = F.normalize(
            n + noise * math.radians(self.o.normal_perturbation_deg) * scale, dim=-1
        )
        facing = (n_pert * st.rays[idx]).sum(-1, keepdim=True)
        n_pert = torch.where(facing > 0, n, n_pert)
        pairs = [
            (z_pert, n_pert),
            (z_rand[:, 0], n_rand[:, 0]),
            (z, n_pert),
            (z_pert, n),
            (z_rand[:, 0], n),
            (z, n_rand[:, 0]),
        ][:k]
        depth = torch.stack([p[0] for p in pairs], 1)
        normal = torch.stack([p[1] for p in pairs], 1)
        self._keep_best(st, idx, depth, normal, it)

    def _keep_best(self, st, idx, depth, normal, it) -> None:
        """Replace the current hypothesis where a candidate beats its stored cost (the current
        one is not re-evaluated: that would cost one more hypothesis per pixel and pass)."""
        cost = self._evaluate(st, idx, depth, normal, it)
        best_cost, best = cost.min(1)
        rows = torch.arange(len(idx), device=self.device)
        better = best_cost < st.cost[idx]
        upd = idx[better]
        st.depth[upd] = depth[rows, best][better]
        st.normal[upd] = normal[rows, best][better]
        st.cost[upd] = best_cost[better]

    # --- output -------------------------------------------------------------------------

    def _result(self, st: _Reference, full: Frame | None = None) -> DepthResult:
        ok = st.valid & torch.isfinite(st.cost) & (st.cost < self.o.max_cost)
        depth = torch.where(ok, st.depth, torch.zeros_like(st.depth))
        normal = torch.where(ok[:, None], st.normal, torch.zeros_like(st.normal))
        cost = torch.where(torch.isfinite(st.cost), st.cost, torch.full_like(st.cost, 2.0))
        cost = cost.clamp_max(2.0)
        weak = st.weak & st.valid
        H, W = st.H, st.W
        if self.o.normal_smoothing > 0:
            normal = smooth_normals(depth.reshape(H, W), normal.reshape(H, W, 3),
                                    self.o.normal_smoothing, self.o.normal_smoothing_depth)
            normal = normal.reshape(-1, 3)
        if full is not None and full.shape != (H, W):
            depth, normal, cost, weak = self._plane_upsample(st, full, depth, normal, cost, weak)
            H, W = full.shape
        return DepthResult(
            depth=depth.reshape(H, W).cpu().numpy().astype(np.float32),
            normal=normal.reshape(H, W, 3).cpu().numpy().astype(np.float32),
            cost=cost.reshape(H, W).cpu().numpy().astype(np.float32),
            weak=weak.reshape(H, W).cpu().numpy(),
        )

    def _plane_upsample(self, st: _Reference, full: Frame, depth, normal, cost, weak):
        """Each full-resolution pixel takes its coarse pixel's plane, intersected with its own
        ray (sharper than nearest-neighbour depth on slanted surfaces); mask at full size."""
        H, W = full.shape
        ys, xs = torch.meshgrid(
            torch.arange(H, device=self.device), torch.arange(W, device=self.device), indexing="ij"
        )
        xs, ys = xs.reshape(-1), ys.reshape(-1)
        cx = ((xs + 0.5) * st.W / W).long().clamp(0, st.W - 1)
        cy = ((ys + 0.5) * st.H / H).long().clamp(0, st.H - 1)
        c = cy * st.W + cx
        pix = torch.stack([xs, ys, torch.ones_like(xs)], 1).float()
        K_inv = torch.as_tensor(np.linalg.inv(full.K), dtype=torch.float32, device=self.device)
        rays = pix @ K_inv.T
        n, z_c = normal[c], depth[c]
        num = z_c * (n * st.rays[c]).sum(-1)
        den = (n * rays).sum(-1)
        facing = den < -1e-6
        z = torch.where(facing, num / torch.where(facing, den, -torch.ones_like(den)), z_c)
        # a plane that runs away within one coarse pixel keeps the coarse depth
        z = torch.where((z - z_c).abs() < 0.05 * z_c, z, z_c)
        valid = full.valid.reshape(-1) & (z_c > 0)
        z = torch.where(valid, z, torch.zeros_like(z))
        n = torch.where(valid[:, None], n, torch.zeros_like(n))
        return z, n, cost[c], weak[c] & valid
