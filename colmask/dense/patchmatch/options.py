"""The built-in PatchMatch's options and named presets (the paper's Table A1 is ``paper``).

Every field says its unit and where its default comes from; ``PRESETS`` is what
``colmask mvs --preset`` selects, ``KERNELS`` what ``--kernel`` takes.
"""

from __future__ import annotations

from dataclasses import dataclass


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
    # random hypotheses uniform in "depth" (APD-MVS, ACMM) or in "inverse" depth, i.e. in
    # disparity: as many near as far hypotheses over a wide range (docs/dense.md, "Presets")
    depth_sampling: str = "depth"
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
    # the cut instead, in every image, when the masks mark an occluder in any image: the
    # parts of an occluder that they missed are what a looser max_cost lets through
    # (docs/dense.md, "Presets"); None = max_cost
    occluder_max_cost: float | None = None
    # px at the matching scale: each written normal is the mean over its (2r+1)^2 neighbours
    # whose depth is within normal_smoothing_depth of its own (docs/dense.md, "Smoothed
    # normals"); 0 = the planes' own normals
    normal_smoothing: int = 4
    normal_smoothing_depth: float = 0.01  # relative depth (the fusion's tau_d, Table A1)
    batch_elements: int = 1 << 20  # N * K * S per batch: bounds memory, fits CPU caches
    source_cache: int = 12  # source images kept decoded (bounded cache)
    seed: int = 0  # random initialisation and refinement


PRESETS = {
    # the default: the paper's matching with one photometric pass at full scale after the
    # three at half scale, hypotheses uniform in disparity and a looser final cost cut;
    # chosen on Middlebury Teddy / Venus and Sceaux, judged on the held-out pairs and
    # crane seeds (docs/dense.md, "Presets"; docs/benchmarks.md)
    "default": PatchMatchOptions(
        iterations=(3, 1),
        depth_sampling="inverse",
        max_cost=1.0,
        occluder_max_cost=0.6,
    ),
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

KERNELS = ("auto", "native", "torch")  # PatchMatchOptions.kernel, colmask mvs --kernel
DEPTH_SAMPLING = ("depth", "inverse")  # PatchMatchOptions.depth_sampling
