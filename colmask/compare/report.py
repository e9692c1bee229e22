"""``REPORT/report.md`` and ``report.html`` of ``colmask compare``: tables, figures, notes.

Reads the methods' run folders only (:mod:`colmask.compare.tables` for rows,
:mod:`colmask.compare.figures` for pictures), so it can be rebuilt from a
finished comparison at any time. Anything that cannot be evaluated for one
method (a stage it did not reach, an evaluation error) becomes a note, never
a lost report.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from colmask.compare import figures as cf
from colmask.compare import tables as ct
from colmask.files import write_text
from colmask.images import list_images
from colmask.pipeline.layout import CLOUD, MASKS, SFM, SFM_REPORT
from colmask.reports import figures, markdown

FIGURES = "figures"
ALIGNED = "aligned"
TITLES = {
    "stages": "Sparse- and dense-stage masking (Table 5; total excludes the front end)",
    "grid": "Grid-based anomaly aggregation (Table 6)",
    "masks": "Mask quality against ground truth (Table 2; occluder class, border excluded)",
    "sparse": "Sparse reconstruction (Table 3; pose errors after Sim(3) alignment to GT)",
    "graph": "Two-view graph (Table 4)",
    "dense": "Dense cloud against ground truth (accuracy, completeness, F1 per tolerance in m; "
             "occluder floaters; clouds aligned to GT by their cameras)",
    "clouds": "Fused clouds from one viewpoint and crop",
    "runtime": "Runtime and resources (Table 7; total includes the front end)",
}


class _Notes(list):
    def guard(self, what: str, fn: Callable[[], Any]) -> Any:
        """``fn()``, or None with a one-line note when it raises."""
        try:
            return fn()
        except Exception as exc:  # the report must survive one method's bad output
            first = (str(exc).strip().splitlines() or [""])[0]
            self.append(f"{what}: {type(exc).__name__}: {first}")
            return None


def _rows(works: dict[str, Path], fn, notes: _Notes, what: str) -> list[dict[str, Any]]:
    rows = []
    for label, work in works.items():
        row = notes.guard(f"{label}, {what} table", lambda w=work: fn(w))
        if row is not None:
            rows.append({"method": label, **row})
    return rows


def _reference_model(works: dict[str, Path], gt: Path | None) -> tuple[str, Path] | None:
    if gt is not None and (gt / "sparse").is_dir():
        return "ground truth", gt / "sparse"
    for label, work in works.items():
        if (work / SFM / "sparse" / "0").is_dir():
            return label, work / SFM / "sparse" / "0"
    return None


def _aligned_clouds(report: Path, works: dict[str, Path], slugs: dict[str, str],
                    reference: Path, notes: _Notes) -> dict[str, Path]:
    """Each method's cloud moved into the reference frame by its cameras' Sim(3)."""
    out = {}
    for label, work in works.items():
        model, cloud = work / SFM / "sparse" / "0", work / CLOUD
        if not (model.is_dir() and cloud.is_file()):
            continue
        sim = notes.guard(f"{label}, alignment", lambda m=model: ct.camera_alignment(m, reference))
        if sim is None:
            notes.append(f"{label}: fewer than 3 cameras shared with the reference frame; its "
                         "cloud is left out of the renderings and the dense table")
            continue
        aligned = notes.guard(f"{label}, alignment", lambda c=cloud, s=sim, lb=label: (
            ct.transform_cloud(c, report / ALIGNED / f"{slugs[lb]}.ply", s)))
        if aligned is not None:
            out[label] = aligned
    return out


def _has_dense_evaluation(notes: _Notes) -> bool:
    import importlib.util

    if importlib.util.find_spec("colmask.evaluate.dense") is None:
        notes.append("no dense table: colmask.evaluate.dense is not installed")
        return False
    return True


def _viewer(reference: Path) -> np.ndarray | None:
    centres = ct.camera_centres(reference)
    return np.mean(list(centres.values()), axis=0) if centres else None


def _cloud_figures(report: Path, clouds: dict[str, Path], scene: Path | None, gt: Path | None,
                   viewer: np.ndarray | None, figs: list) -> None:
    """The overview of every aligned cloud and, with GT, a local view around the hook."""
    loaded = {label: cf.read_cloud(path) for label, path in clouds.items()}
    has_scene = scene is not None and scene.is_file()
    base = cf.read_cloud(scene)[0] if has_scene else next(iter(loaded.values()))[0]
    view = figures.overview_view(base, size=(480, 360), viewer=viewer)
    _figure(report, "clouds.png", cf.cloud_sheet(loaded, view),
            "Fused clouds, same viewpoint and crop", figs)
    meta = ct.read_json(gt / "meta.json") if gt is not None else None
    focus = cf.occluder_focus(gt / "occluder.ply", meta) if meta else None
    local = cf.local_view(base, focus, (480, 360), viewer) if focus is not None else None
    if local is not None:
        _figure(report, "clouds_local.png", cf.cloud_sheet(loaded, local, point_px=3),
                "Fused clouds around the middle frame's hook position, same viewpoint and "
                "crop (where occluder floaters appear)", figs)


def _figure(report: Path, name: str, rgb: np.ndarray | None, alt: str, figs: list) -> None:
    if rgb is not None:
        figures.save_png(report / FIGURES / name, rgb)
        figs.append((f"{FIGURES}/{name}", alt))


def build(
    images: Path,
    report: Path,
    statuses: list[dict[str, Any]],
    *,
    gt: Path | None,
    ablation: str | None,
    tolerances: tuple[float, ...] | None,
) -> dict[str, Any]:
    """Tables, figures, ``report.md`` and ``report.html``; returns the JSON part of them."""
    sequence = list_images(images)
    works = {s["label"]: report / s["work"] for s in statuses}
    slugs = {s["label"]: s["slug"] for s in statuses}
    notes = _Notes()
    tables: dict[str, list[dict[str, Any]]] = {}
    if ablation == "stages":
        tables["stages"] = _rows(works, ct.stages_row, notes, "stages")
    if ablation == "grid":
        tables["grid"] = _rows(works, lambda w: ct.grid_row(w, gt), notes, "grid")
    if gt is not None:
        tables["masks"] = _rows(works, lambda w: ct.mask_row(w, gt), notes, "masks")
    tables["sparse"] = _rows(works, lambda w: ct.sparse_row(w, gt), notes, "sparse")
    tables["graph"] = _rows(works, ct.graph_row, notes, "graph")

    figs: dict[str, list[tuple[str, str]]] = {
        k: [] for k in ("masks", "graph", "clouds", "runtime")
    }
    frames = cf.pick_frames(len(sequence))
    mask_dirs = {lb: w / MASKS for lb, w in works.items() if (w / MASKS).is_dir()}
    if gt is not None and (gt / "masks").is_dir():
        mask_dirs = {"ground truth": gt / "masks", **mask_dirs}
    if mask_dirs:
        _figure(report, "masks.png", notes.guard("mask figure", lambda: cf.mask_sheet(
            sequence, mask_dirs, frames)), "Masks per method on the same frames (red = invalid)",
            figs["masks"])
    prompts = {lb: p for lb, w in works.items() if (p := ct.read_json(w / MASKS / "prompts.json"))}
    _figure(report, "prompts.png", notes.guard("prompt figure", lambda: cf.prompt_sheet(
        sequence, prompts, frames)), "Prompts (blue) and geometric outliers (yellow)",
        figs["masks"])
    diagnoses = {lb: (ct.read_json(w / SFM / SFM_REPORT) or {}).get("two_view_graph")
                 for lb, w in works.items()}
    graph = notes.guard("graph figure", lambda: cf.graph_figure(
        diagnoses, report / FIGURES / "two_view_graph.png"))
    if graph is not None:
        figs["graph"].append((f"{FIGURES}/two_view_graph.png", "Per-boundary verified edges "
                              "and weighted inlier ratio (Figure 4; first four methods)"))

    alignment = None
    ref = _reference_model(works, gt)
    if ref is not None:
        ref_label, ref_model = ref
        clouds = _aligned_clouds(report, works, slugs, ref_model, notes)
        alignment = (f"clouds aligned to the {ref_label} frame by a Sim(3) on camera centres "
                     "(images matched by name)")
        scene = gt / "scene.ply" if gt is not None else None
        if gt is not None and not (gt / "scene.ply").is_file():
            notes.append(f"no dense table: {gt / 'scene.ply'} not found")
        if clouds and scene is not None and scene.is_file() and _has_dense_evaluation(notes):
            tables["dense"] = _rows(clouds, lambda c: ct.dense_row(c, gt, tolerances), notes,
                                    "dense")
            ct.add_floaters_removed(tables["dense"])
        if clouds:
            notes.guard("cloud figures", lambda: _cloud_figures(
                report, clouds, scene, gt, _viewer(ref_model), figs["clouds"]))
    tables["runtime"] = _rows(works, ct.runtime_row, notes, "runtime")
    if tables["runtime"]:
        total, stages = cf.runtime_charts(tables["runtime"])
        _figure(report, "runtime_total.png", total, "Total runtime per method (s)",
                figs["runtime"])
        _figure(report, "runtime_stages.png", stages, "Runtime per stage (s)", figs["runtime"])

    text = render_markdown(images, gt, statuses, tables, figs, notes, alignment, len(sequence))
    write_text(report / "report.md", text)
    write_text(report / "report.html", markdown.to_html(text, report, title="colmask compare"))
    return {
        "tables": {name: {"columns": [k for k, _ in columns_of(name, rows)], "rows": rows}
                   for name, rows in tables.items()},
        "figures": [src for group in figs.values() for src, _ in group],
        "alignment": alignment,
        "notes": list(notes),
    }


def columns_of(name: str, rows: list[dict[str, Any]]) -> list[tuple[str, str]]:
    return ct.dense_columns(rows) if name == "dense" else ct.COLUMNS[name]


def render_markdown(images, gt, statuses, tables, figs, notes, alignment, n_images) -> str:
    lines = ["# colmask compare", ""]
    lines.append(f"Images: `{images}` ({n_images}); ground truth: "
                 + (f"`{gt}`." if gt is not None else "none."))
    first = statuses[0]["options"] if statuses else {}
    shared = ", ".join(f"{k} `{first.get(k)}`" for k in
                       ("mask_preset", "sfm_preset", "mvs_preset", "backend", "device",
                        "camera_model", "camera_params"))
    lines += ["", f"Shared settings: {shared}; every method has its own fresh COLMAP "
              "database. Only the mask generator (and, in an ablation, the stage switches) "
              "changes.", "", "## Methods", ""]
    for s in statuses:
        state = s["status"] if s["status"] != "failed" else f"failed: {s['reason']}"
        lines.append(f"- **{s['label']}** (segmenter `{s['options']['segmenter']}`): {state}")
    sections = [("stages", None), ("grid", None), ("masks", "masks"), ("sparse", None),
                ("graph", "graph"), ("dense", None), ("clouds", "clouds"), ("runtime", "runtime")]
    for name, fig_group in sections:
        rows = tables.get(name)
        pictures = figs.get(fig_group, []) if fig_group else []
        if not rows and not pictures:
            continue
        lines += ["", f"## {TITLES[name]}", ""]
        if rows and name == "dense":
            lines.append(ct.dense_markdown(rows))
        elif rows:
            lines.append(ct.to_markdown(rows, columns_of(name, rows)))
        if name == "clouds" and alignment:
            lines += ["", alignment[0].upper() + alignment[1:] + "."]
        for src, alt in pictures:
            lines += ["", markdown.image(src, alt)]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"
