"""PatchMatch's matching cost in PyTorch: the reference kernel, and the one that runs on CUDA.

One code path for CPU and CUDA, vectorised over pixels. Per pixel the hypothesis
is a plane in the reference camera, ``n . X + d = 0`` with X = z * K^-1 p; a source
view sees the pixel's support window through the plane-induced homography
``H = K_s (R - t n^T / d) K_r^-1`` (``grid_sample``). The work is hypothesis-major:
[K x N] planes with the pixels running along them, the layout ``affine_grid`` and
``ncc_cost`` take. ``kernels/native.py`` computes the same on the CPU, several times
faster; this one stays the reference (tests/test_native.py).

Shapes: N pixels in a batch, K hypotheses per pixel, V source views, S samples per
support window. Intensities are grey levels 0-255 (the unit of Table A1's sigma_color).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
import torch.nn.functional as F

from colmask.dense.patchmatch.frames import Reference
from colmask.dense.patchmatch.kernels.base import CostKernel, WindowStats
from colmask.dense.patchmatch.options import PatchMatchOptions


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


class TorchKernel(CostKernel):
    """The matching cost in PyTorch on any device; ``options.compile`` runs the NCC and the
    affine grid through torch.compile."""

    name = "torch"

    def __init__(self, options: PatchMatchOptions, device: torch.device) -> None:
        super().__init__(options, device)
        # torch.compile fuses the elementwise work; grid_sample stays eager (inductor's
        # decomposition of it is slower than ATen's kernel on the CPU)
        self._ncc, self._affine_grid = (
            (_compiled(ncc_cost), _compiled(affine_grid)) if options.compile
            else (ncc_cost, affine_grid)
        )
        # the padding that keeps every region's offsets inside the padded cost map
        self.pad = int(max(max(int(r.abs().max()) for r in self.regions), 1))

    def prepare(self, ref: Reference) -> None:
        """Nothing: PyTorch samples the sources' Frames as they are."""
        return None

    def batch_pixels(self, k: int, samples: int) -> int:
        """``batch_elements`` bounds N * K * S: the sample tensors' memory."""
        return max(64, self.o.batch_elements // (k * samples))

    def window_stats(self, ref: Reference, offsets: torch.Tensor) -> WindowStats:
        """:meth:`CostKernel.window_stats` from [N x S] sample tensors, ``batch_elements``
        samples at a time."""
        n = ref.H * ref.W
        w = torch.empty(len(offsets), n, device=self.device)
        wr, var = torch.empty_like(w), torch.empty(n, device=self.device)
        step = max(1, self.o.batch_elements // len(offsets))
        for start in range(0, n, step):
            idx = torch.arange(start, min(start + step, n), device=self.device)
            r, wb = self._ref_samples(ref, idx, offsets, None)
            rc = r - (wb * r).sum(-1, keepdim=True)
            w[:, idx], wr[:, idx] = wb.T, (wb * rc).T
            var[idx] = (wb * rc * rc).sum(-1).clamp_min(0)
        return w, wr, var

    def _ref_samples(
        self, ref: Reference, idx, offsets, centres
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference samples [N x S] and normalised bilateral weights [N x S] around ``centres``
        ([N] flat index, default ``idx``), clamped at the border."""
        c = idx if centres is None else centres
        cx, cy = ref.x[c], ref.y[c]
        sx = (cx[:, None] + offsets[None, :, 0]).clamp(0, ref.W - 1)
        sy = (cy[:, None] + offsets[None, :, 1]).clamp(0, ref.H - 1)
        r = ref.gray[sy * ref.W + sx]
        spatial = (offsets.float() ** 2).sum(-1) / (2 * self.o.sigma_spatial**2)
        colour = (r - ref.gray[c][:, None]) ** 2 / (2 * self.o.sigma_color**2)
        w = torch.exp(-spatial[None] - colour)
        return r, w / w.sum(-1, keepdim=True)

    def cost(self, ref: Reference, idx: torch.Tensor, depth: torch.Tensor,
             normal: torch.Tensor, anchors: torch.Tensor | None, good: float) -> torch.Tensor:
        """:meth:`CostKernel.cost`, hypothesis-major. Returns [N x K]."""
        depth = depth.T.contiguous()  # [K x N]
        normal = normal.transpose(0, 1).contiguous()  # [K x N x 3]
        rays = ref.rays[idx]  # [N x 3]
        # plane n.X + d = 0 through X = z K^-1 p; m = n / d as a row vector times K_r^-1
        d = -depth * (normal * rays).sum(-1)  # [K x N]
        mK = (normal / d.clamp_min(1e-9)[..., None]) @ ref.K_inv  # [K x N x 3]
        anchors = None if anchors is None else anchors.T  # [A x N]
        costs, valids = [], []
        for v, (c, ok, flat) in enumerate(self._view_costs(ref, idx, depth, mK, anchors)):
            if ref.geometric and ref.src_depth[v] is not None:
                c = c + self.o.geometric_weight * self._reprojection_error(ref, v, idx, flat, ok)
            costs.append(c)
            valids.append(ok)
        agg = self._aggregate(torch.stack(costs, -1), torch.stack(valids, -1), good, depth, ref)
        # a plane seen from behind (n . ray >= 0) is no hypothesis at all
        return torch.where(d > 1e-9, agg, torch.full_like(agg, math.inf)).T

    def _view_costs(self, ref, idx, depth, mK, anchors):
        """Per source view: cost [K x N] (Eq. 19 with ``anchors`` [A x N]), Eq. 17's validity
        [K x N] and the projected centre's source pixel [K x N] (flat); ncc.c computes the
        same on the CPU (``NativeKernel.cost``)."""
        k, n = depth.shape
        # reference side: the centre window, and for weak pixels with anchors, 3 x 3 anchor windows
        w_all, wr_all, var_all = self.stats(ref, "centre")
        w, wr, var_r = w_all[:, idx], wr_all[:, idx], var_all[idx]
        px, py = ref.x[idx].float(), ref.y[idx].float()
        pix = torch.stack([px, py, torch.ones_like(px)], 1)  # [N x 3]
        if anchors is not None:
            has = anchors >= 0
            a = anchors.clamp_min(0)
            na, nw = len(anchors), len(self.anchor_window)
            wa_all, wra_all, vara_all = self.stats(ref, "anchor")
            fa = a.reshape(-1)  # [A*N] anchor pixels
            wa, wra = (t[:, fa].reshape(nw, na, 1, n) for t in (wa_all, wra_all))
            var_a = vara_all[fa].reshape(na, 1, n)
            q_a = torch.stack([ref.x[a], ref.y[a], torch.ones_like(a)], -1).float()  # [A x N x 3]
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
                qx = torch.cat([qx, ref.x[flat_a] + off[None, :, 0]], 1)
                qy = torch.cat([qy, ref.y[flat_a] + off[None, :, 1]], 1)
            dx, dy = (qx - px[:, None]).T, (qy - py[:, None]).T

        for v, src in enumerate(ref.srcs):
            # H = A - b mK^T, the plane-induced homography into normalised source coordinates;
            # its value at the centre, H p = A p + b / z, needs no 3 x 3 per hypothesis
            A, b = ref.A[v], ref.b[v]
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

    def _reprojection_error(self, ref, v, idx, flat, ok) -> torch.Tensor:
        """Forward-backward reprojection error [K x N] (px, capped) through source ``v``'s
        depth map, for the source pixels ``flat`` [K x N] of the pixels ``idx`` [N] (+cap
        where ``ok`` is False)."""
        src = ref.srcs[v]
        sx, sy = flat % src.shape[1], flat // src.shape[1]
        d_s = ref.src_depth[v].reshape(-1)[flat]  # [K x N]
        R, t = ref.rel[v]
        K_s_inv = torch.as_tensor(np.linalg.inv(src.K), dtype=torch.float32, device=self.device)
        pix = torch.stack([sx.float(), sy.float(), torch.ones_like(d_s)], -1)
        X_s = (pix @ K_s_inv.T) * d_s[..., None]
        # back into the reference: X_r = R^T (X_s - t)
        R_t = torch.as_tensor(R, dtype=torch.float32, device=self.device)
        t_t = torch.as_tensor(t, dtype=torch.float32, device=self.device)
        X_r = (X_s - t_t) @ R_t
        K_r = torch.as_tensor(ref.frame.K, dtype=torch.float32, device=self.device)
        p = X_r @ K_r.T
        back = p[..., :2] / p[..., 2:].clamp_min(1e-8)
        err = torch.linalg.norm(back - torch.stack([ref.x[idx], ref.y[idx]], -1).float(), dim=-1)
        err = torch.where(
            (d_s > 0) & (p[..., 2] > 0) & ok, err, torch.full_like(err, self.o.geometric_max_px)
        )
        return err.clamp_max(self.o.geometric_max_px)

    def _aggregate(self, cost, valid, good, depth, ref) -> torch.Tensor:
        """ACMM-style view selection: a view's weight is the likelihood of its good costs among
        the K hypotheses; the aggregated cost [K x N] is the weighted mean over the views valid
        for each hypothesis, +inf when none is (Eq. 17) or the depth is out of range.
        cost, valid: [K x N x V]; depth: [K x N]."""
        like = torch.where(
            valid & (cost < good), torch.exp(-(cost**2) / 0.18), torch.zeros_like(cost)
        )
        weight = like.mean(0)  # [N x V]
        weight = torch.where(weight.sum(-1, keepdim=True) > 0, weight, torch.ones_like(weight))
        wv = weight * valid.float()  # [K x N x V]
        total = wv.sum(-1)
        agg = (wv * cost).sum(-1) / total.clamp_min(1e-12)
        in_range = (depth >= ref.lo) & (depth <= ref.hi)
        return torch.where(
            (total > 0) & in_range & torch.isfinite(depth), agg, torch.full_like(agg, math.inf)
        )

    def propagate(self, ref: Reference, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`CostKernel.propagate` through [N x M] index tensors per region."""
        P, H, W = self.pad, ref.H, ref.W
        cost_pad = F.pad(ref.cost.reshape(1, H, W), (P, P, P, P), value=math.inf).reshape(-1)
        Wp = W + 2 * P
        base = (ref.y[idx] + P) * Wp + ref.x[idx] + P
        chosen = []
        for region in self.regions:
            cand = base[:, None] + region[None, :, 1] * Wp + region[None, :, 0]  # [N x M]
            best = cost_pad[cand].argmin(-1)
            off = region[best]  # [N x 2]
            nx = (ref.x[idx] + off[:, 0]).clamp(0, W - 1)
            ny = (ref.y[idx] + off[:, 1]).clamp(0, H - 1)
            chosen.append(ny * W + nx)
        nb = torch.stack(chosen, 1)  # [N x R]
        n_nb = ref.normal[nb]  # [N x R x 3]
        z_nb = ref.depth[nb]
        ray_nb = ref.rays[nb]
        ray_p = ref.rays[idx][:, None, :]
        denom = (n_nb * ray_p).sum(-1)
        z = (
            z_nb
            * (n_nb * ray_nb).sum(-1)
            / torch.where(denom.abs() > 1e-6, denom, torch.ones_like(denom))
        )
        z = torch.where((denom < -1e-6) & (z > 0), z, z_nb)
        # unusable neighbours (masked, never estimated) fall back to the pixel's own hypothesis
        usable = torch.isfinite(ref.cost[nb])
        z = torch.where(usable, z, ref.depth[idx, None])
        n_nb = torch.where(usable[..., None], n_nb, ref.normal[idx, None])
        return z, n_nb
