"""Mask-constrained PatchMatch stereo in the APD-MVS family (paper section 3.4).

A checkerboard half of the reference image is one batch of hypotheses. Per pixel the
hypothesis is a plane in the reference camera, ``n . X + d = 0`` with X = z * K^-1 p;
a source view sees the pixel's support window through the plane-induced homography
``H = K_s (R - t n^T / d) K_r^-1``. This module is the search: random initialisation,
coarse-to-fine upsampling, the deformable support's anchors, propagation and
refinement, which hypothesis each pixel keeps, and the output maps. The matching cost
is its kernel's (``kernels/``: PyTorch on CPU or CUDA, ``ncc.c`` on the CPU), chosen
once by :func:`resolve_kernel`; the state of a call lives in its
:class:`~colmask.dense.patchmatch.frames.Reference` objects, none on the estimator.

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

import numpy as np
import torch
import torch.nn.functional as F

from colmask.dense.patchmatch.frames import DepthResult, Frame, Reference, resize_nearest
from colmask.dense.patchmatch.kernels import native
from colmask.dense.patchmatch.kernels.base import CostKernel
from colmask.dense.patchmatch.kernels.native import NativeKernel
from colmask.dense.patchmatch.kernels.torch import TorchKernel
from colmask.dense.patchmatch.options import DEPTH_SAMPLING, KERNELS, PatchMatchOptions

#: the kernel classes by PatchMatchOptions.kernel (as resolve_kernel resolves it)
KERNEL_CLASSES: dict[str, type[CostKernel]] = {"native": NativeKernel, "torch": TorchKernel}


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


def make_kernel(options: PatchMatchOptions, device: torch.device) -> CostKernel:
    """The cost kernel ``options`` ask for on ``device`` (resolve_kernel's choice)."""
    # torch.compile works on the PyTorch cost: asking for it chooses that kernel
    kernel = "torch" if options.compile and options.kernel == "auto" else options.kernel
    return KERNEL_CLASSES[resolve_kernel(kernel, device)](options, device)


class PatchMatch:
    """Estimates one reference view's depth and normal map from its source views."""

    def __init__(self, options: PatchMatchOptions, device: str | torch.device = "cpu") -> None:
        if options.depth_sampling not in DEPTH_SAMPLING:
            raise ValueError(f"unknown depth_sampling {options.depth_sampling!r}; valid: "
                             f"{', '.join(DEPTH_SAMPLING)}")
        self.o = options
        self.device = torch.device(device)
        #: the matching cost (kernels/), chosen once
        self.kernel: CostKernel = make_kernel(options, self.device)

    @property
    def native(self) -> bool:
        """Whether the cost runs in ncc.c (``kernel.name``)."""
        return self.kernel.name == "native"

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
        # one random stream per call, shared by its scales' references
        gen = torch.Generator(device=self.device).manual_seed(self.o.seed * 1_000_003 + seed)
        if init is None:
            state = None
            for r, scale in enumerate(self.o.scales):
                srcs = [s[r] for s in sources]
                new = Reference(ref[r], depth_range, self.device, gen)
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
            state = Reference(ref[-1], depth_range, self.device, gen)
            self._setup_sources(state, [s[-1] for s in sources], source_depths)
            self._load(state, init)
            if self.o.deformable:
                self._find_anchors(state, self.o.scales[-1])
            self._evaluate_current(state, state.valid.nonzero().squeeze(1))
            for it in range(self.o.geometric_iterations):
                self._iteration(state, it + self.o.iterations[-1])
        return self._result(state, full)

    # --- set-up -------------------------------------------------------------------------

    def _setup_sources(self, st: Reference, srcs: list[Frame], depths) -> None:
        """``st``'s sources and their geometry (``Reference.set_sources``), and the same as
        the kernel reads them."""
        st.set_sources(srcs, depths)
        st.prepared = self.kernel.prepare(st)

    def _random_hypotheses(
        self, st: Reference, idx: torch.Tensor, k: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """[N x k] depths uniform in range (in depth or in inverse depth, as
        ``depth_sampling`` says) and [N x k x 3] unit normals facing the camera."""
        n = len(idx)
        u = torch.rand(n, k, generator=st.gen, device=self.device)
        if self.o.depth_sampling == "inverse":
            depth = 1 / (1 / st.lo + u * (1 / st.hi - 1 / st.lo))
        else:
            depth = st.lo + u * (st.hi - st.lo)
        normal = torch.randn(n, k, 3, generator=st.gen, device=self.device)
        normal = F.normalize(normal, dim=-1)
        facing = (normal * st.rays[idx, None, :]).sum(-1, keepdim=True)
        return depth, torch.where(facing > 0, -normal, normal)

    def _random_init(self, st: Reference) -> None:
        idx = st.valid.nonzero().squeeze(1)
        depth, normal = self._random_hypotheses(st, idx, 1)
        st.depth[idx], st.normal[idx] = depth[:, 0], normal[:, 0]

    def _upsample(self, coarse: Reference, fine: Reference) -> None:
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

    def _load(self, st: Reference, init: DepthResult) -> None:
        dev, shape = self.device, (st.H, st.W)
        depth = resize_nearest(torch.as_tensor(init.depth, device=dev).float(), shape)
        normal = resize_nearest(torch.as_tensor(init.normal, device=dev).float(), shape)
        weak = resize_nearest(torch.as_tensor(init.weak, device=dev).float(), shape)
        st.depth = depth.reshape(-1).clone()
        st.normal = F.normalize(normal.reshape(-1, 3), dim=-1)
        st.weak = weak.reshape(-1) > 0.5
        missing = st.valid & (st.depth <= 0)
        if missing.any():  # rejected photometric pixels get a fresh start
            idx = missing.nonzero().squeeze(1)
            d, n = self._random_hypotheses(st, idx, 1)
            st.depth[idx], st.normal[idx] = d[:, 0], n[:, 0]

    def _mark_weak(self, st: Reference) -> None:
        """Unreliable pixels: high cost or a flat window (APD scans a cost curve: docs/dense.md)."""
        std = self._window_std(st)
        st.weak = st.valid & ((st.cost > self.o.weak_cost) | (std < self.o.weak_std))

    def _window_std(self, st: Reference) -> torch.Tensor:
        return self._window_stats(st, "centre")[2].sqrt()

    def _window_stats(self, st: Reference, which: str):
        """The kernel's reference side of the cost of the ``centre`` or an ``anchor`` window,
        for every pixel, once per scale (``CostKernel.stats``)."""
        return self.kernel.stats(st, which)

    def _find_anchors(self, st: Reference, scale: int) -> None:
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
        angles = angles + torch.rand(1, generator=st.gen, device=self.device) * (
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

    def _evaluate(
        self, st: Reference, idx: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor, it: int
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
            s_total = len(self.kernel.window) + g * self.o.anchor_directions * len(
                self.kernel.anchor_window)
            step = self.kernel.batch_pixels(k, s_total)
            for start in range(0, len(rows), step):
                r = rows[start : start + step]
                out[r] = self._evaluate_batch(
                    st, idx[r], depth[r], normal[r], it, deformable=g == 1
                )
        return out

    def _evaluate_batch(self, st, idx, depth, normal, it, deformable):
        """``_evaluate`` of one batch, by the kernel: [N x K]."""
        anchors = st.anchors[idx] if deformable else None  # [N x A], -1 = none
        if anchors is not None and not (anchors >= 0).any():
            anchors = None
        return self.kernel.cost(st, idx, depth, normal, anchors, self._good_cost(it))

    def _good_cost(self, it: int) -> float:
        """View selection's threshold of a 'good' cost at pass ``it`` (ACMM: 0.8 exp(-i^2/90))."""
        return self.o.good_cost * math.exp(-(it**2) / 90)

    # --- propagation and refinement -----------------------------------------------------

    def _evaluate_current(self, st: Reference, idx: torch.Tensor) -> None:
        if len(idx):
            st.cost[idx] = self._evaluate(st, idx, st.depth[idx, None], st.normal[idx, None], 0)[
                :, 0
            ]

    def _iteration(self, st: Reference, it: int) -> None:
        for colour in (0, 1):
            idx = (st.valid & ((st.x + st.y) % 2 == colour)).nonzero().squeeze(1)
            if len(idx) == 0:
                continue
            self._propagate(st, idx, it)
            self._refine(st, idx, it)

    def _propagate(self, st: Reference, idx: torch.Tensor, it: int) -> None:
        """Try the best (lowest own cost) neighbour of each of the 8 regions, plane-extrapolated."""
        self._keep_best(st, idx, *self._propagation_candidates(st, idx), it)

    def _propagation_candidates(self, st: Reference, idx: torch.Tensor):
        """The kernel's candidates per pixel of ``idx`` [N] and region: depth [N x R], normal
        [N x R x 3] (``CostKernel.propagate``)."""
        return self.kernel.propagate(st, idx)

    def _refine(self, st: Reference, idx: torch.Tensor, it: int) -> None:
        """Random and perturbed hypotheses around the current one (ACMM/APD refinement)."""
        k = self.o.refine_candidates
        if k <= 0:
            return
        z, n = st.depth[idx], st.normal[idx]
        z_rand, n_rand = self._random_hypotheses(st, idx, 1)
        scale = 0.5**it
        u = torch.rand(len(idx), generator=st.gen, device=self.device) * 2 - 1
        z_pert = z * (1 + self.o.depth_perturbation * scale * u)
        noise = torch.randn(len(idx), 3, generator=st.gen, device=self.device)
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

    def _result(self, st: Reference, full: Frame | None = None) -> DepthResult:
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

    def _plane_upsample(self, st: Reference, full: Frame, depth, normal, cost, weak):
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
