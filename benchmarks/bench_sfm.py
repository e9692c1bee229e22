"""Sparse benchmark: the paper's Table 3, Table 4 and Figure 4 on synthetic crane sequences.

For every synthetic sequence and SfM preset it runs ``sparse.reconstruct``
without masks and with each mask source, back to back in one process, and
scores the largest model against the ground-truth cameras
(``evaluation.sparse``). Mask sources: ``gt`` (the synthesiser's occluder
masks) and ``colmask`` (``colmask masks`` with the geometry segmenter, when it
is installed).

    python benchmarks/bench_sfm.py -o bench-sfm                       # everything
    python benchmarks/bench_sfm.py -o bench-sfm --scenes crane-easy --presets paper
    python benchmarks/bench_sfm.py -o bench-sfm --presets calibrated   # true intrinsics, fixed

Writes ``OUT/bench_sfm.json``, ``OUT/<scene>_two_view_graph.png`` (Figure 4:
per-boundary verified edges and inlier ratio, all conditions) and prints
Markdown tables. Timings: ``sfm_seconds`` = wall time of features + matching +
mask filter + verification + mapping (the paper's "SfM time"), and
``sfm_cpu_seconds`` the CPU time of the same stages, all threads, which a busy
shared machine disturbs far less; the load average is recorded before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from colmask import plugins, synth
from colmask.errors import ColmaskError
from colmask.evaluate.sparse import evaluate
from colmask.files import is_incomplete, write_json
from colmask.sparse.reconstruct import PRESETS, reconstruct
from colmask.sparse.two_view_graph import plot_boundaries


def mask_sources(scene_dir: Path, out: Path, wanted: list[str]) -> dict[str, Path]:
    sources: dict[str, Path] = {}
    if "gt" in wanted:
        sources["gt"] = scene_dir / "gt" / "masks"
    if "colmask" in wanted:
        if "geometry" not in plugins.names("segmenter"):
            print("colmask masks: geometry segmenter not installed; skipped", file=sys.stderr)
        else:
            from colmask.masks import generate as masks

            target = out / "masks" / scene_dir.name
            if not (target / "masks_report.json").is_file():
                start = time.perf_counter()
                masks.generate(scene_dir / "images", target, segmenter="geometry",
                               overwrite=True)
                print(f"colmask masks {scene_dir.name}: {time.perf_counter() - start:.1f} s",
                      file=sys.stderr)
            sources["colmask"] = target
    return sources


def run_one(scene_dir: Path, work: Path, masks: Path | None, preset: str,
            reuse: bool = False) -> dict:
    finished = (work / "sfm_report.json").is_file() and not is_incomplete(work)
    if not (reuse and finished):
        # the calibrated preset gets the synthetic camera's true intrinsics
        camera = synth.calibration(scene_dir / "gt")[1] if preset == "calibrated" else None
        try:
            reconstruct(scene_dir / "images", work, masks=masks, preset=preset,
                        camera_params=camera, overwrite=True)
        except ColmaskError as exc:
            print(f"  {exc}", file=sys.stderr)  # a failed SfM still wrote its report
    report = json.loads((work / "sfm_report.json").read_text())
    row = {k: report[k] for k in ("input_images", "registered_images", "points3D",
                                  "mean_track_length", "mean_reprojection_error_px",
                                  "sfm_seconds", "sfm_cpu_seconds", "models", "status")}
    row["seconds"] = report["seconds"]
    graph = dict(report["two_view_graph"])
    row["two_view_graph"] = {k: graph[k] for k in ("images", "components", "largest_component",
                                                   "verified_edges", "weighted_inlier_ratio",
                                                   "weakest_boundary")}
    row["_graph"] = graph
    row["boundaries"] = [[b["verified_edges"], b["weighted_inlier_ratio"]]
                         for b in graph["boundaries"]]
    if report["status"] == "ok":
        pose = evaluate(work / "sparse" / "0", scene_dir / "gt" / "sparse")
        row["eval"] = {k: pose[k] for k in ("fraction_registered", "rotation_error_deg",
                                            "center_error_rel")}
    else:
        row["eval"] = {"fraction_registered": 0.0}
    return row


def fmt_table(rows: list[dict]) -> str:
    lines = [
        "| scene | preset | masks | registered | sparse points | mean track length | "
        "mean reproj. error (px) | SfM time (s) | SfM CPU (s) | models | "
        "median centre err / extent | median rot. err (deg) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        ev = r["eval"]
        centre = ev.get("center_error_rel") or {}
        rot = ev.get("rotation_error_deg") or {}
        reproj = r["mean_reprojection_error_px"]
        lines.append(
            f"| {r['scene']} | {r['preset']} | {r['masks']} | "
            f"{r['registered_images']}/{r['input_images']} | {r['points3D']} | "
            f"{r['mean_track_length']:.3f} | {reproj if reproj is None else f'{reproj:.3f}'} | "
            f"{r['sfm_seconds']:.1f} | {r['sfm_cpu_seconds']:.1f} | {len(r['models'])} | "
            f"{centre.get('median', float('nan')):.4f} | {rot.get('median', float('nan')):.2f} |"
        )
    return "\n".join(lines)


def fmt_graph(rows: list[dict]) -> str:
    """Table 4; every condition at the weakest boundary of the no-mask run, as the paper
    compares both at the boundary where plain SfM broke."""
    lines = ["| scene | preset | masks | graph images | components | largest component | "
             "verified edges | weighted inlier ratio | boundary (after frame) | "
             "cross edges | boundary inlier ratio | largest registered model |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        g = r["two_view_graph"]
        base = next(b for b in rows if (b["scene"], b["preset"], b["masks"]) ==
                    (r["scene"], r["preset"], "none"))
        k = (base["two_view_graph"]["weakest_boundary"] or {}).get("index")
        edges, ratio = r["boundaries"][k] if k is not None else (None, None)
        w = {"after": None if k is None else f"{k}-{k + 1}", "verified_edges": edges}
        lines.append(
            f"| {r['scene']} | {r['preset']} | {r['masks']} | {g['images']} | {g['components']} | "
            f"{g['largest_component']} | {g['verified_edges']} | "
            f"{100 * (g['weighted_inlier_ratio'] or 0):.2f}% | {w.get('after')} | "
            f"{w.get('verified_edges')} | {'-' if ratio is None else f'{100 * ratio:.2f}%'} | "
            f"{r['registered_images']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--scenes", default="crane-easy,crane-hard")
    parser.add_argument("--presets", default="paper,fast")
    parser.add_argument("--masks", default="gt,colmask", help="mask sources besides no mask")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reuse", action="store_true",
                        help="read finished runs already in OUT instead of repeating them "
                        "(their times then come from another run)")
    args = parser.parse_args(argv)
    os.environ.setdefault("COLMASK_PROGRESS", "0")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    rows, ratios = [], {}
    load_before = os.getloadavg()
    for scene in args.scenes.split(","):
        scene_dir = out / "data" / scene
        if not (scene_dir / "gt" / "meta.json").is_file():
            synth.generate(scene_dir, preset=scene, seed=args.seed, overwrite=True)
        sources = mask_sources(scene_dir, out, args.masks.split(","))
        for preset in args.presets.split(","):
            if preset not in PRESETS:
                raise SystemExit(f"unknown sfm preset {preset}")
            graphs = {}
            # no-mask first, then each mask source, back to back on the same machine state
            for label, masks in [("none", None), *sources.items()]:
                print(f"{scene} {preset} masks={label} ...", file=sys.stderr)
                row = run_one(scene_dir, out / "runs" / scene / preset / label, masks, preset,
                              reuse=args.reuse)
                row.update(scene=scene, preset=preset, masks=label)
                graphs[f"{label} masks" if label != "none" else "without mask"] = row.pop("_graph")
                rows.append(row)
                print(f"  registered {row['registered_images']}/{row['input_images']}, "
                      f"SfM {row['sfm_seconds']:.1f} s", file=sys.stderr)
            plot_boundaries(graphs, out / f"{scene}_{preset}_two_view_graph.png")
            base = next(r for r in rows if (r["scene"], r["preset"], r["masks"]) ==
                        (scene, preset, "none"))
            for r in rows:
                if (r["scene"], r["preset"]) == (scene, preset) and r["masks"] != "none":
                    ratios[f"{scene}/{preset}/{r['masks']}"] = {
                        "wall": round(r["sfm_seconds"] / base["sfm_seconds"], 4),
                        "cpu": round(r["sfm_cpu_seconds"] / base["sfm_cpu_seconds"], 4),
                    }
    result = {
        "command": " ".join([Path(sys.argv[0]).name, *(argv or sys.argv[1:])]),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "cpu_count": os.cpu_count(),
        "rows": rows,
        "sfm_time_ratio_masked_over_none": ratios,
    }
    write_json(out / "bench_sfm.json", result)
    print(fmt_table(rows))
    print()
    print(fmt_graph(rows))
    print()
    print("SfM time ratio (masked / no mask):", json.dumps(ratios))
    print(f"load average before {load_before}, after {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
