"""``WORK/report.md`` (and ``report.html``) for one ``colmask run``: tables and a few figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from colmask.files import write_text
from colmask.images import list_images
from colmask.io.binary import read_json
from colmask.io.mask_files import colmap_mask_name, read_mask
from colmask.pipeline import layout
from colmask.reports import figures
from colmask.reports.markdown import image, table, to_html

FIGURES = "figures"


def _json(path: Path) -> dict:
    return read_json(path, "report") if path.is_file() else {}


def overlay_figure(images: Path, masks: Path, out: Path, count: int = 4) -> Path:
    """A sheet of ``count`` evenly spaced frames with their masks overlaid."""
    sequence = list_images(images)
    picks = np.linspace(0, len(sequence) - 1, min(count, len(sequence))).round().astype(int)
    tiles, captions = [], []
    for i in picks:
        name = sequence.names[i]
        valid = read_mask(masks / colmap_mask_name(name), sequence.sizes[i])
        tiles.append(figures.mask_overlay(sequence.read(i), valid))
        captions.append(name)
    return figures.save_png(out, figures.tile(tiles, columns=2, captions=captions))


def cloud_figure(cloud_ply: Path, model_dir: Path, out: Path) -> Path | None:
    """The fused cloud seen along its thinnest axis from the cameras' side."""
    import open3d as o3d

    from colmask.io.colmap_model import read_model

    cloud = o3d.io.read_point_cloud(str(cloud_ply))
    points = np.asarray(cloud.points)
    if len(points) < 10:
        return None
    colors = (np.asarray(cloud.colors) * 255).astype(np.uint8) if cloud.has_colors() else None
    model = read_model(model_dir)
    centres = np.array([im.projection_center() for im in model.images.values()])
    K, cam_from_world = figures.overview_view(points, viewer=centres.mean(axis=0))
    return figures.save_png(out, figures.render_cloud(points, colors, K, cam_from_world))


def write(work: Path, images: Path, evaluation: dict[str, Any] | None = None) -> Path:
    """Write ``work/report.md`` and ``work/report.html``; returns the Markdown path."""
    run = _json(work / layout.RUN_REPORT)
    masks = _json(work / layout.MASKS / "masks_report.json")
    sfm = _json(work / layout.SFM / layout.SFM_REPORT)
    fuse = _json(work / layout.FUSE_REPORT)
    fig_dir = work / FIGURES
    lines = [
        "# colmask run",
        "",
        f"Images: `{images}` ({run.get('images')} frames). "
        f"Segmenter: `{run.get('options', {}).get('segmenter')}`; "
        f"MVS preset: `{run.get('options', {}).get('mvs_preset')}`.",
        "",
        "## Time and resources (paper Table 7 columns)",
        "",
    ]
    s = run.get("seconds", {})
    lines.append(table(
        ["front end s", "SfM s", "depth s", "fusion s", "total s", "s/image", "peak RSS MiB",
         "GPU peak MiB", "output GiB"],
        [[s.get("frontend"), s.get("sfm"), s.get("depth"), s.get("fusion"), s.get("total"),
          run.get("seconds_per_image"), run.get("peak_rss_mib"), run.get("gpu_peak_mib"),
          run.get("output_gib")]],
    ))
    lines += ["", "## Sparse reconstruction (paper Table 3 columns)", ""]
    lines.append(table(
        ["input images", "registered", "points", "mean track length", "mean reproj. error px"],
        [[sfm.get("input_images"), sfm.get("registered_images"), sfm.get("points3D"),
          sfm.get("mean_track_length"), sfm.get("mean_reprojection_error_px")]],
    ))
    lines += ["", "## Masks", ""]
    lines.append(
        f"Mean occluder share {masks.get('mean_foreground_ratio', 0):.3f}, "
        f"{masks.get('prompts_per_image', 0):.1f} prompts per image, screening "
        f"{masks.get('screening', {})}."
    )
    overlay = overlay_figure(images, work / layout.MASKS, fig_dir / "masks.png")
    lines += ["", image(overlay.relative_to(work), "frames with their masks (red = invalid)")]
    lines += ["", "## Dense cloud", "", f"{fuse.get('points', 0)} fused points."]
    cloud = cloud_figure(work / layout.CLOUD, work / layout.SFM / "sparse" / "0",
                         fig_dir / "cloud.png")
    if cloud is not None:
        lines += ["", image(cloud.relative_to(work), "fused cloud, overview")]
    for title, rows in (evaluation or {}).items():
        lines += ["", f"## {title}", "", rows]
    text = "\n".join(lines) + "\n"
    write_text(work / "report.html", to_html(text, work, title="colmask run"))
    return write_text(work / "report.md", text)
