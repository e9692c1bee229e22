"""The protocol of PatchMatch's matching-cost kernels, and the windows and regions they share.

The estimator (``colmask.dense.patchmatch.estimator``) owns the search: random
initialisation, upsampling, anchors, refinement, which hypothesis to keep. A kernel
owns the three inner loops it spends its time in, each over a
:class:`~colmask.dense.patchmatch.frames.Reference` (the call's state) and never
keeping any of it:

- :meth:`CostKernel.prepare`: the reference's sources as the kernel reads them, once
  per reference and scale (``Reference.prepared``);
- :meth:`CostKernel.window_stats`: the reference side of the NCC for every pixel
  (:meth:`CostKernel.stats` caches it on the reference per window kind);
- :meth:`CostKernel.cost`: a batch of hypotheses' aggregated cost over the sources;
- :meth:`CostKernel.propagate`: ACMM's propagation candidates.

``kernels.torch.TorchKernel`` (CPU and CUDA, the reference implementation) and
``kernels.native.NativeKernel`` (``ncc.c`` on the CPU) implement it; the parity tests
(tests/test_native.py) hold the two to the same results.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np
import torch

from colmask.dense.patchmatch.frames import Reference
from colmask.dense.patchmatch.options import PatchMatchOptions

#: (w, wr, var): bilateral weights [S x HW] summing to 1 over S, w times the samples minus
#: their weighted mean [S x HW], the weighted variance [HW]; sample-major
WindowStats = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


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


class CostKernel(ABC):
    """A matching-cost implementation for ``options`` on ``device``: its support windows
    and propagation regions, and the four calls of the module docstring."""

    name: ClassVar[str]  # PatchMatchOptions.kernel, and the report's "kernel"

    def __init__(self, options: PatchMatchOptions, device: torch.device) -> None:
        self.o, self.device = options, torch.device(device)
        o = options
        #: [S x 2] and [Sa x 2] long (dx, dy) px: the centre window and an anchor's window
        self.window = torch.as_tensor(
            window_offsets(o.window_radius, o.window_step, o.sparse_window), device=self.device
        )
        self.anchor_window = torch.as_tensor(
            window_offsets(o.anchor_radius, o.anchor_step), device=self.device
        )
        # [S x 3] rows (1, dx, dy) of each window, for the affine warp
        self.window_basis, self.anchor_basis = (
            torch.cat([torch.ones(len(w), 1, device=self.device), w.float()], 1)
            for w in (self.window, self.anchor_window)
        )
        #: ACMM's regions, each [M x 2] long (dx, dy) px
        self.regions = [torch.as_tensor(r, device=self.device)
                        for r in _propagation_regions(o.far_lines)]

    def stats(self, ref: Reference, which: str) -> WindowStats:
        """The ``centre`` or ``anchor`` window's :data:`WindowStats` of every pixel of
        ``ref``, computed once per reference and scale."""
        if which not in ref.windows:
            offsets = self.window if which == "centre" else self.anchor_window
            ref.windows[which] = self.window_stats(ref, offsets)
        return ref.windows[which]

    @abstractmethod
    def prepare(self, ref: Reference) -> Any:
        """``ref``'s sources (``ref.srcs`` and their geometry) as :meth:`cost` reads them."""

    @abstractmethod
    def window_stats(self, ref: Reference, offsets: torch.Tensor) -> WindowStats:
        """The :data:`WindowStats` of the window ``offsets`` [S x 2] (integer px, clamped at
        the border) at every pixel of ``ref``."""

    @abstractmethod
    def batch_pixels(self, k: int, samples: int) -> int:
        """Pixels per :meth:`cost` call for ``k`` hypotheses of ``samples`` window samples."""

    @abstractmethod
    def cost(self, ref: Reference, idx: torch.Tensor, depth: torch.Tensor,
             normal: torch.Tensor, anchors: torch.Tensor | None, good: float) -> torch.Tensor:
        """Aggregated cost [N x K] of the hypotheses ``depth`` [N x K], ``normal``
        [N x K x 3] at the pixels ``idx`` [N] over ``ref``'s sources: per view the NCC
        (Eq. 19 with ``anchors`` [N x A] flat, -1 = none), plus the geometric term where
        ``ref.geometric``, aggregated by ACMM's view selection with the good-cost threshold
        ``good``; +inf where no view counts (Eq. 17), the depth is out of range or the plane
        is seen from behind."""

    @abstractmethod
    def propagate(self, ref: Reference, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per pixel of ``idx`` [N] and region, the neighbour of lowest cost (the first of
        equal ones, +inf outside the image), its plane met along the pixel's ray: depth
        [N x R], normal [N x R x 3]; the pixel's own plane where that neighbour's cost is
        not finite."""
