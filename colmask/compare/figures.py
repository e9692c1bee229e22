"""The figures of ``colmask compare``, all [H x W x 3] uint8 RGB (:mod:`colmask.reports.figures`).

- :func:`mask_sheet`: every method's mask over the same frames (rows = frames);
- :func:`prompt_sheet`: like the paper's Figure 3, geometric outliers yellow and
  prompt points blue, from each method's ``prompts.json``;
- :func:`graph_figure`: Figure 4, drawn by :func:`colmask.sparse.two_view_graph.plot_boundaries`
  from the diagnoses the SfM stage already stored;
- :func:`cloud_sheet`: every method's cloud from one viewpoint and crop;
- :func:`runtime_charts`: per-method totals and per-stage bars.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colmask.images import ImageSequence
from colmask.io.mask_files import mask_name, read_mask
from colmask.reports import figures

OUTLIER_RGB = (255, 220, 0)  # Figure 3: geometric outliers yellow
PROMPT_RGB = (30, 90, 255)  # Figure 3: prompts blue
TILE_WIDTH = 480  # px, widest tile in a sheet; larger frames are shrunk


def pick_frames(n: int, count: int = 3) -> list[int]:
    """``count`` frames spread over a sequence of ``n``, away from both ends."""
    if n <= 0:
        return []
    count = min(count, n)
    return sorted({int(round((k + 0.5) * n / count - 0.5)) for k in range(count)})


def _shrink(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    if w <= TILE_WIDTH:
        return image
    return cv2.resize(image, (TILE_WIDTH, round(h * TILE_WIDTH / w)), interpolation=cv2.INTER_AREA)


def mask_sheet(sequence: ImageSequence, masks: dict[str, Path], frames: list[int]) -> np.ndarray:
    """Rows = ``frames``, columns = ``masks`` (label -> mask folder, COLMAP naming).

    A method without a mask for a frame shows the bare image.
    """
    if not masks or not frames:
        raise ValueError("mask_sheet needs at least one method and one frame")
    tiles, captions = [], []
    for index in frames:
        image, name = sequence.read(index), sequence.names[index]
        for label, folder in masks.items():
            path = folder / mask_name(name)
            valid = read_mask(path, sequence.sizes[index]) if path.is_file() else None
            tiles.append(_shrink(image if valid is None else figures.mask_overlay(image, valid)))
            captions.append(f"{label} | {Path(name).stem}")
    return figures.tile(tiles, columns=len(masks), captions=captions)


def _prompt_entry(prompts: dict, name: str) -> dict | None:
    return next((e for e in prompts.get("images", []) if e.get("image") == name), None)


def prompt_sheet(
    sequence: ImageSequence, prompts: dict[str, dict], frames: list[int]
) -> np.ndarray | None:
    """Rows = ``frames``, columns = methods with prompts (label -> parsed ``prompts.json``).

    Outliers are drawn when the entry holds them (``outliers``: [K x 2] px), prompts
    always; methods without a single prompt are left out; None when none is left.
    """
    with_prompts = {label: p for label, p in prompts.items()
                    if any(len(e.get("prompts", [])) for e in p.get("images", []))}
    if not with_prompts or not frames:
        return None
    tiles, captions = [], []
    for index in frames:
        image, name = sequence.read(index), sequence.names[index]
        for label, data in with_prompts.items():
            entry = _prompt_entry(data, name) or {}
            out = figures.draw_points(image, np.asarray(entry.get("outliers", []), np.float32),
                                      color=OUTLIER_RGB, radius=1)
            out = figures.draw_points(out, np.asarray(entry.get("prompts", []), np.float32),
                                      color=PROMPT_RGB, radius=4)
            tiles.append(_shrink(out))
            captions.append(f"{label} | {len(entry.get('prompts', []))} prompts")
    return figures.tile(tiles, columns=len(with_prompts), captions=captions)


def graph_figure(diagnoses: dict[str, dict], path: Path) -> Path | None:
    """Figure 4 for up to four methods (the plot's palette); None without any diagnosis."""
    from colmask.sparse.two_view_graph import plot_boundaries

    usable = {k: d for k, d in diagnoses.items() if d and d.get("boundaries")}
    if not usable:
        return None
    return plot_boundaries(dict(list(usable.items())[:4]), path)


def read_cloud(path: Path, max_points: int = 400_000) -> tuple[np.ndarray, np.ndarray | None]:
    """[N x 3] float64 points and [N x 3] uint8 RGB (None without colours) of a PLY.

    Clouds over ``max_points`` are thinned with a fixed stride, the same for every run.
    """
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points)
    colors = None
    if cloud.has_colors():
        colors = (np.asarray(cloud.colors) * 255).round().astype(np.uint8)
    if len(points) > max_points:
        step = -(-len(points) // max_points)
        points = points[::step]
        colors = None if colors is None else colors[::step]
    return points, colors


def occluder_focus(occluder_ply: Path, meta: dict) -> np.ndarray | None:
    """[M x 3] occluder samples of the middle frame (``colmask synth``'s occluder.ply rows)."""
    n = int(meta.get("occluder_ply", {}).get("points_per_frame", 0))
    frames = int(meta.get("frames", 0))
    if n <= 0 or frames <= 0 or not occluder_ply.is_file():
        return None
    points, _ = read_cloud(occluder_ply, max_points=10**9)
    middle = points[frames // 2 * n:(frames // 2 + 1) * n]
    return middle if len(middle) else None


def local_view(
    scene: np.ndarray, focus: np.ndarray, size: tuple[int, int], viewer: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray] | None:
    """A view framing the scene (z up) around ``focus`` [M x 3], like the paper's Figures 5, 7.

    The crop is a vertical cylinder about the focus centre, three times the focus's
    horizontal extent or 5% of the scene's, whichever is larger; None when it is empty.
    """
    centre = np.median(focus, axis=0)
    radius = max(3 * float(np.ptp(focus[:, :2], axis=0).max()),
                 0.05 * float(np.ptp(scene[:, :2], axis=0).max()), 1e-6)
    near = scene[np.linalg.norm(scene[:, :2] - centre[:2], axis=1) < radius]
    return figures.overview_view(near, size, viewer) if len(near) >= 10 else None


def cloud_sheet(
    clouds: dict[str, tuple[np.ndarray, np.ndarray | None]],
    view: tuple[np.ndarray, np.ndarray],
    size: tuple[int, int] = (480, 360),
    columns: int = 3,
    point_px: int = 2,
) -> np.ndarray:
    """Every cloud (label -> (points, colours)) rendered from ``view`` = (K, cam_from_world)."""
    if not clouds:
        raise ValueError("cloud_sheet needs at least one cloud")
    K, cam_from_world = view
    tiles = [figures.render_cloud(p, c, K, cam_from_world, size=size, point_px=point_px)
             for p, c in clouds.values()]
    captions = [f"{label} | {len(p)} points" for label, (p, _) in clouds.items()]
    return figures.tile(tiles, columns=min(columns, len(tiles)), captions=captions)


def runtime_charts(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Bar charts: total seconds per method, and seconds per (method, stage)."""
    total = figures.bar_chart([r["method"] for r in rows], [r.get("total") or 0.0 for r in rows])
    labels, values = [], []
    for row in rows:
        for stage in ("frontend", "sfm", "depth", "fusion"):
            labels.append(f"{row['method'][:14]} {stage}")
            values.append(row.get(stage) or 0.0)
    return total, figures.bar_chart(labels, values)
