"""Comparison benchmark: ``colmask compare`` on synthetic crane sequences with ground truth.

For each scene it synthesises the sequence (reused when present), runs the
comparison with the geometry segmenter, the ground-truth masks (``gt``), no
masks (``none``) and every installed learned baseline, and prints the tables
of each ``REPORT/compare.json`` as Markdown.

    python benchmarks/bench_compare.py -o bench-compare
    python benchmarks/bench_compare.py -o bench-compare --scenes crane-easy --mvs-preset fast
    python benchmarks/bench_compare.py -o bench-compare --sfm-preset calibrated  # true intrinsics

Learned baselines (``yolo-box``, ``text-prompt``, ``geometry-sam2``,
``manual-sam2``) run only when their plugin is installed and ``--option``
gives them a checkpoint; this machine has no weights, so a baseline run here
uses whatever checkpoint is given, and one made from random weights only
proves the plumbing. The output says which ran and how.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from colmask import plugins, synth
from colmask.cli.compare import parse_segmenter_options
from colmask.compare.methods import COMPARE_JSON, compare
from colmask.compare.report import columns_of
from colmask.compare.tables import to_markdown
from colmask.pipeline.state import RunOptions

LEARNED = ("yolo-box", "text-prompt", "geometry-sam2", "manual-sam2")


def segmenters(wanted: list[str], options: dict[str, dict]) -> tuple[list[str], list[str]]:
    """The segmenters to run and one line per one that is skipped, with why."""
    installed = set(plugins.names("segmenter"))
    run, skipped = [], []
    for name in wanted:
        if name != "gt" and name not in installed:
            skipped.append(f"{name}: not installed")
        elif name in LEARNED and "checkpoint" not in options.get(name, {}):
            skipped.append(f"{name}: installed, but no checkpoint given (--option {name}:"
                           "checkpoint=PATH)")
        else:
            run.append(name)
    return run, skipped


def print_tables(scene: str, report: Path, command: str) -> None:
    summary = json.loads((report / COMPARE_JSON).read_text())
    print(f"\n### {scene}\n\n```\n{command}\n```\n")
    for method in summary["methods"]:
        reason = f" ({method['reason']})" if method["reason"] else ""
        print(f"- {method['label']}: {method['status']}{reason}")
    for name, table in summary["tables"].items():
        if table["rows"]:
            print(f"\n{name}:\n\n{to_markdown(table['rows'], columns_of(name, table['rows']))}")
    for note in summary.get("notes", []):
        print(f"- note: {note}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--scenes", default="crane-easy,crane-hard")
    parser.add_argument("--segmenters", default="geometry,gt,none," + ",".join(LEARNED))
    parser.add_argument("--sfm-preset", default="paper")
    parser.add_argument("--mvs-preset", default="fast")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--option", action="append", default=[],
                        metavar="SEGMENTER:KEY=VALUE")
    parser.add_argument("--ablation", choices=("stages", "grid"))
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)

    options = parse_segmenter_options(args.option)
    names, skipped = segmenters(args.segmenters.split(","), options)
    options = {k: v for k, v in options.items() if k in names}
    base = RunOptions(sfm_preset=args.sfm_preset, mvs_preset=args.mvs_preset,
                      device=args.device)
    print(f"cpu cores: {os.cpu_count()}, load average before: {os.getloadavg()}")
    print(f"segmenters: {', '.join(names)}")
    for line in skipped:
        print(f"skipped: {line}")
    for scene in args.scenes.split(","):
        data = args.out / "data" / scene
        if not (data / "gt" / "meta.json").is_file():
            synth.generate(data, preset=scene, seed=0, overwrite=True)
        report = args.out / scene
        camera = []
        if args.sfm_preset == "calibrated":  # the synthetic camera's true intrinsics
            model, params = synth.calibration(data / "gt")
            base = replace(base, camera_model=model, camera_params=params)
            camera = [f"--camera-model {model} --camera-params {params}"]
        start = time.perf_counter()
        compare(data / "images", report, names, gt=data / "gt", ablation=args.ablation,
                base=base, segmenter_options=options, overwrite=args.overwrite)
        wall = time.perf_counter() - start
        command = (f"colmask compare {data / 'images'} -o {report} --segmenters "
                   f"{','.join(names)} --gt {data / 'gt'} --sfm-preset {args.sfm_preset} "
                   f"--mvs-preset {args.mvs_preset}" + "".join(f" {c}" for c in camera)
                   + (f" --ablation {args.ablation}" if args.ablation else ""))
        print_tables(scene, report, command)
        print(f"\nwall {wall:.1f} s (reused methods take none), load average after: "
              f"{os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
