"""``colmask compare IMAGES -o REPORT --segmenters a,b,c [--gt DIR]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import add_mask_margin, add_output
from colmask.errors import ColmaskError


def parse_segmenter_options(pairs: list[str]) -> dict[str, dict[str, object]]:
    """``["geometry:grid=false", ...]`` -> ``{"geometry": {"grid": False}}``."""
    from colmask.cli.masks import parse_options

    out: dict[str, dict[str, object]] = {}
    for pair in pairs:
        name, sep, option = pair.partition(":")
        if not sep or not name or "=" not in option:
            raise ColmaskError(f"--option takes SEGMENTER:KEY=VALUE, got {pair!r}")
        out.setdefault(name, {}).update(parse_options([option]))
    return out


def _tolerances(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a comma-separated list of numbers: {text!r}"
        ) from None
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(f"tolerances must be positive, got {text!r}")
    return values


def add_parser(subparsers) -> None:
    from colmask.compare.methods import ABLATIONS

    parser = subparsers.add_parser(
        "compare", help="one pipeline run per mask generator, under identical settings, and "
        "a report with tables and figures",
        description="Run masks -> SfM -> MVS -> fusion once per segmenter with the same border "
        "mask, COLMAP settings (a fresh database each), MVS and fusion settings; only the mask "
        "generator changes. Writes REPORT/methods/<method>/ (one `colmask run` folder each), "
        "REPORT/compare.json, REPORT/report.md and a self-contained REPORT/report.html. "
        "Segmenter 'gt' = the folder segmenter on GT/masks. A failing method is reported as "
        "failed with its reason (exit status 1, the others' results kept); a rerun reuses "
        "finished methods and retries failed ones unless --overwrite.",
    )
    parser.add_argument("images", type=Path, help="image folder (name order = temporal order)")
    add_output(parser, help="report folder")
    parser.add_argument(
        "--segmenters", required=True, type=lambda s: s.split(","), metavar="A,B,C",
        help="comma-separated segmenter names (`colmask plugins`), plus 'gt' with --gt",
    )
    parser.add_argument(
        "--gt", type=Path, help="ground-truth folder (colmask synth's DIR/gt: masks/, "
        "camera_mask.png, sparse/, scene.ply, occluder.ply); enables the quality tables",
    )
    parser.add_argument(
        "--ablation", choices=ABLATIONS, help="stages: no mask / sparse-stage only / "
        "dense-stage only / full per segmenter (Table 5); grid: grid vs no-grid prompts "
        "(Table 6)",
    )
    parser.add_argument("--mask-preset", default="paper", help="mask preset (default: paper)")
    parser.add_argument("--sfm-preset", default="paper", help="COLMAP preset (default: paper)")
    parser.add_argument(
        "--mvs-preset", default="default",
        help="MVS preset: default, paper (Table A1) or fast (default: default)"
    )
    parser.add_argument("--backend", default="patchmatch", help="MVS backend (default: patchmatch)")
    parser.add_argument(
        "--mvs-device", default="cpu",
        help="cpu, cuda or cuda:N, for the MVS backend (default: cpu; --device is the "
        "segmenters')",
    )
    parser.add_argument(
        "--device", help="cpu or cuda, for every compared segmenter that runs a model "
        "(SEGMENTER:device=... in --option overrides it for one)",
    )
    parser.add_argument("--camera-model", help="COLMAP camera model (default: the preset's)")
    parser.add_argument("--camera-params", help="intrinsics, px, e.g. 'fx,fy,cx,cy'")
    add_mask_margin(parser)
    parser.add_argument(
        "--option", action="append", default=[], metavar="SEGMENTER:KEY=VALUE",
        help="an option of one segmenter, repeatable (e.g. yolo-box:checkpoint=best.pt)",
    )
    parser.add_argument(
        "--tolerances", type=_tolerances, metavar="T1,T2",
        help="dense-table tolerances in ground-truth units, m (default: the evaluation's)",
    )
    parser.set_defaults(func=run)


def base_options(args: argparse.Namespace):
    """The RunOptions every compared method shares; ``device`` is the MVS stage's."""
    from colmask.pipeline.state import RunOptions

    return RunOptions(
        mask_preset=args.mask_preset, sfm_preset=args.sfm_preset, mvs_preset=args.mvs_preset,
        backend=args.backend, device=args.mvs_device, camera_model=args.camera_model,
        camera_params=args.camera_params, mask_margin=args.mask_margin,
    )


def run(args: argparse.Namespace) -> int:
    from colmask.compare.methods import COMPARE_JSON, compare
    from colmask.io.binary import read_json

    report = compare(
        args.images, args.out, args.segmenters, gt=args.gt, ablation=args.ablation,
        base=base_options(args), segmenter_options=parse_segmenter_options(args.option),
        device=args.device, tolerances=args.tolerances, overwrite=args.overwrite,
    )
    summary = read_json(report / COMPARE_JSON, "compare report")
    for method in summary["methods"]:
        reason = f": {method['reason']}" if method["reason"] else ""
        print(f"{method['label']:<24} {method['status']}{reason}")
    print(f"report: {report / 'report.html'}")
    return 1 if any(m["status"] == "failed" for m in summary["methods"]) else 0
