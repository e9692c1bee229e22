"""Images as PatchMatch reads them, and the per-reference state of one estimate.

A :class:`Frame` is one image at one scale on the device; :class:`FrameCache` decodes
and downsamples them with bounded memory. A :class:`Reference` holds everything one
reference view's estimate at one scale works on: its pixel grid and rays, the current
hypotheses, the window statistics, the sources' geometry and whatever the cost kernel
prepared for them, and the random stream of the call. The estimator itself keeps
nothing of a call. :class:`DepthResult` is what an estimate returns.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from colmask.dense.validity import DenseMasks
from colmask.dense.workspace import View, Workspace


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


def resize_nearest(t: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """[H x W] or [H x W x C] map resampled to ``shape`` (nearest; a no-op at that size)."""
    if tuple(t.shape[:2]) == tuple(shape):
        return t
    x = t[None, None] if t.ndim == 2 else t.permute(2, 0, 1)[None]
    x = F.interpolate(x.float(), size=tuple(shape), mode="nearest")[0]
    return x[0] if t.ndim == 2 else x.permute(1, 2, 0)



class Reference:
    """One reference view's estimate at one scale: hypotheses as flat [H*W] maps, and the
    sources they are matched against.

    ``gen``: the call's random stream (one per ``PatchMatch.estimate``, shared by its
    scales); ``windows``: the window statistics per window kind, computed once by the
    kernel (``CostKernel.stats``); after :meth:`set_sources`, per source view its Frame
    (``srcs``), ``A`` = N K_s R K_r^-1 and ``b`` = N K_s t (N: pixel -> grid_sample
    coordinates), ``rel`` (src_from_ref R, t) and ``src_depth`` ([H_s x W_s] z, None =
    none) for the geometric term, and ``prepared``: the sources as the kernel reads them.
    """

    def __init__(self, frame: Frame, depth_range: tuple[float, float], device,
                 gen: torch.Generator | None = None) -> None:
        self.frame = frame
        self.H, self.W = frame.shape
        self.lo, self.hi = depth_range
        self.device = torch.device(device)
        self.gen = gen if gen is not None else torch.Generator(device=self.device).manual_seed(0)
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
        self.windows: dict[str, tuple] = {}  # CostKernel.stats, per window kind
        self.srcs: list[Frame] = []
        self.A: list[torch.Tensor] = []
        self.b: list[torch.Tensor] = []
        self.rel: list[tuple[np.ndarray, np.ndarray]] = []
        self.src_depth: list[torch.Tensor | None] = []
        self.geometric = False  # whether the cost has the geometric term (source depths given)
        self.prepared: Any = None  # CostKernel.prepare's

    def set_sources(self, srcs: list[Frame], depths: list[np.ndarray | None] | None) -> None:
        """The geometry of ``srcs`` seen from this reference; ``depths``: per source its
        [H_s x W_s] float32 z-depth (0 = none, None = no map), resampled (nearest) to its
        Frame's size, or None outside the geometric pass."""
        self.srcs = srcs
        self.A, self.b, self.src_depth, self.rel = [], [], [], []
        K_r_inv = np.linalg.inv(self.frame.K)
        for i, s in enumerate(srcs):
            h, w = s.shape
            norm = np.array([[2 / max(w - 1, 1), 0, -1], [0, 2 / max(h - 1, 1), -1], [0, 0, 1]])
            R = s.R @ self.frame.R.T  # src_from_ref
            t = s.t - R @ self.frame.t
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
                d = resize_nearest(d, s.shape)
            self.src_depth.append(d)
        self.geometric = depths is not None
