"""Occluder-mask benchmark of the ``geometry`` segmenter (docs/benchmarks.md).

    python benchmarks/bench_masks.py --suite tune|held-out|all [--data DIR] [--only NAME,...]
        [--segmenter NAME --option KEY=VALUE ...]
    python benchmarks/bench_masks.py [--data DIR] [--datasets crane-easy,crane-hard,crane-traffic]

``--suite`` runs the wider evaluation set (docs/masks.md, "The evaluation set") and prints
one table: the ``tune`` split is what the segmenter's settings were chosen on, the
``held-out`` split is looked at only to report (never to choose a setting):

- synthetic crane presets: seed 0 is ``tune``; seeds 1 and 2 (``--seeds``) and six new
  variants of crane-easy (rig height, thin cables, a slew jump, weak texture, a beam on
  two hoist lines, no shadows and a label-textured hook) are ``held-out``;
- DAVIS-2016 real footage with a moving object (``mask_data.DAVIS_TUNE`` / ``DAVIS_HELD_OUT``):
  the raw occluder against the object;
- real photo sets with no occluder (sceaux is ``tune``, every ``extra/<name>`` is
  ``held-out``): the share of pixels masked, which should be about 0;
- real-background composites (``mask_data.composite``: a hook rig and a date plate drawn
  onto DAVIS frames, the object counted as occluder), of the split of their DAVIS sequence;
- ``--suite fresh --fresh DIR``: DAVIS-layout sequences (``DIR/NAME/images``,
  ``DIR/NAME/gt``) that neither split holds, to judge a change once on footage that
  nobody has looked at (docs/masks.md, "The evaluation set").

Real data comes from ``COLMASK_DATA``; a set that is not there
is left out with a note. The rest of this docstring is the original Table 2 run:

For every synthetic sequence (rendered once into ``--data``, seed 0) and every
variant, runs the whole mask stage (``colmask.masks.generate.generate``: segmenter,
screening, border merge) and scores the written masks against ``gt/masks``:

- ``final``: the validity masks as COLMAP gets them (border included), the
  number ``colmask eval masks OUT GT`` prints;
- ``occluder``: the same with the border excluded (``--ignore gt/camera_mask.png``),
  i.e. the occluder alone.

Variants: the ``paper`` and ``fast`` presets, the no-grid ablation (paper
Table 6) and the paper preset without the second (stillness) cue. Then the
speed of both presets on 1882 x 1056 frames (the paper's Scene B size): wall
and process CPU seconds per image, with the load average, since the machine
may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

#: the segmenter ``--suite`` runs: name and options (``--segmenter``, ``--option``)
SUITE_SEGMENTER: dict = {"segmenter": "geometry", "segmenter_options": {}}

VARIANTS = {
    "paper": ("paper", {}),
    "fast": ("fast", {}),
    "paper-no-grid": ("paper", {"grid": False}),
    "paper-no-cue": ("paper", {"stationary_cue": False}),
}


def dataset(data: Path, preset: str, frames: int | None = None, size=None) -> Path:
    from colmask.synth import generate

    name = preset + (f"-{frames}f" if frames else "") + (f"-{size[0]}x{size[1]}" if size else "")
    out = data / name
    if not (out / "gt" / "masks").is_dir():
        generate(out, preset=preset, seed=0, frames=frames, size=size, overwrite=True)
    return out


def run_variant(seq: Path, preset: str, options: dict, work: Path) -> dict:
    from colmask.evaluate.masks import evaluate
    from colmask.masks.generate import generate

    start = time.perf_counter()
    out = generate(seq / "images", work, segmenter="geometry", segmenter_options=options,
                   preset=preset, overwrite=True)
    seconds = time.perf_counter() - start
    report = json.loads((out / "masks_report.json").read_text())
    prompts = json.loads((out / "prompts.json").read_text())
    final = evaluate(out, seq / "gt" / "masks")
    occluder = evaluate(out, seq / "gt" / "masks", ignore=seq / "gt" / "camera_mask.png")
    images = prompts["images"]
    return {
        "final": {k: final[k] for k in ("mIoU", "mDice", "mRecall", "mPrecision", "micro_IoU")},
        "occluder": {k: occluder[k] for k in ("mIoU", "mDice", "mRecall", "mPrecision")},
        "prompts": sum(len(p["prompts"]) for p in images),
        "raw_foreground_ratio": sum(p["raw_foreground_ratio"] for p in images) / len(images),
        "accepted_masks": report["screening"].get("accepted", 0),
        "images": len(images),
        "s_per_image": seconds / len(images),
    }


def speed(seq: Path, preset: str) -> dict:
    from colmask import plugins
    from colmask.images import list_images

    sequence = list_images(seq / "images")
    seg = plugins.create("segmenter", "geometry", preset=preset,
                         **SUITE_SEGMENTER["segmenter_options"])  # --option, as strings
    wall, cpu = time.perf_counter(), time.process_time()
    n = sum(1 for _ in seg.segment(sequence))
    return {
        "wall_s_per_image": (time.perf_counter() - wall) / n,
        "cpu_s_per_image": (time.process_time() - cpu) / n,
        "load_average": os.getloadavg()[0],
        "size": sequence.size,
    }


def davis(folder: Path) -> dict:
    """The suite's segmenter's raw occluders against DAVIS objects (gt: 255 = object)."""
    import cv2

    from colmask import plugins
    from colmask.evaluate.masks import confusion, summarize
    from colmask.images import list_images

    sequence = list_images(folder / "images")
    counts, abstained = [], 0
    segmenter = plugins.create("segmenter", SUITE_SEGMENTER["segmenter"],
                               **SUITE_SEGMENTER["segmenter_options"])
    for result in segmenter.segment(sequence):
        stem = Path(sequence.names[result.index]).stem
        gt = cv2.imread(str(folder / "gt" / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
        counts.append(confusion(result.occluder, gt))
        abstained += bool(result.info.get("abstained"))
    return {**summarize(counts), "abstained": abstained}


def figure(images: Path, index: int, out: Path, context: int = 5) -> Path:
    """Frame ``index``: raw outliers (red), prompts (blue rings), geometry mask (tint)."""
    import dataclasses

    import cv2
    import numpy as np

    from colmask.images import list_images
    from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter

    sequence = list_images(images)
    lo, hi = max(0, index - context), min(len(sequence), index + context + 1)
    sequence = dataclasses.replace(
        sequence, names=sequence.names[lo:hi], sizes=sequence.sizes[lo:hi]
    )
    seg = GeometrySegmenter()
    for result in seg.segment(sequence):
        if result.index == index - lo:
            break
    image = cv2.cvtColor(sequence.read(index - lo), cv2.COLOR_RGB2BGR)
    tinted = image.copy()
    tinted[result.occluder] = (0.45 * tinted[result.occluder] + (0, 0, 140)).astype(np.uint8)
    scale = max(1, round(image.shape[1] / 640))
    for x, y in np.asarray(seg._last_outliers):
        cv2.circle(tinted, (int(x), int(y)), scale, (0, 0, 255), -1)
    for x, y in result.prompts:
        cv2.circle(tinted, (int(x), int(y)), 6 * scale, (255, 160, 0), 2 * scale)
    cv2.imwrite(str(out), np.hstack([image, tinted]))
    return out


# -- the wider evaluation set (--suite) ----------------------------------------------------------

#: crane-easy variants the segmenter was never tuned on: ``SynthOptions`` changes, 30 frames
VARIANTS_SYNTH = {
    "low-rig": {"camera_height_m": 24.0, "rope_length_m": (8.0, 12.0)},
    "thin-cables": {"falls": 6, "cable_width_m": 0.03},
    "slew-jump": {"boundaries": (0.5,), "boundary_slew_deg": 28.0},
    "weak-texture": {"ground_contrast": 0.3},
    "beam-two-lines": {"load": "beam", "second_cables": True},
    "no-shadows-label": {"shadows": False, "hook_material": "label"},
}
SYNTH_PRESETS = ("crane-easy", "crane-hard", "crane-traffic")
VARIANT_FRAMES = 30


def synth_case(data: Path, preset: str, seed: int, changes: dict | None = None,
               frames: int | None = None, label: str | None = None) -> Path:
    from colmask.synth import generate

    out = data / "suite" / (label or f"{preset}-s{seed}")
    if not (out / "gt" / "masks").is_dir():
        generate(out, preset=preset, seed=seed, frames=frames, changes=changes, overwrite=True)
    return out


def score_stage(seq: Path, work: Path, ignore: Path | None) -> dict:
    """The whole mask stage on ``seq/images``, scored against ``seq/gt/masks``."""
    from colmask.evaluate.masks import evaluate
    from colmask.masks.generate import generate

    start = time.perf_counter()
    out = generate(seq / "images", work, overwrite=True, **SUITE_SEGMENTER)
    seconds = time.perf_counter() - start
    scores = evaluate(out, seq / "gt" / "masks", ignore=ignore)
    prompts = json.loads((out / "prompts.json").read_text())["images"]
    return {"mIoU": scores["mIoU"], "mRecall": scores["mRecall"],
            "mPrecision": scores["mPrecision"], "masked": _masked(prompts),
            "abstained": sum(1 for p in prompts if p.get("abstained")),
            "images": len(prompts), "s_per_image": seconds / len(prompts)}


def _masked(prompts: list[dict]) -> float:
    """Mean share of each image's pixels masked as occluder (the border left out)."""
    return float(sum(p["foreground_ratio"] for p in prompts) / max(len(prompts), 1))


def score_davis(folder: Path) -> dict:
    start = time.perf_counter()
    d = davis(folder)
    return {"mIoU": d["mIoU"], "mRecall": d["mRecall"], "mPrecision": d["mPrecision"],
            "masked": None, "abstained": d.get("abstained", 0), "images": d["n_images"],
            "s_per_image": (time.perf_counter() - start) / d["n_images"]}


def suite_cases(data: Path, split: str, seeds: list[int],
                fresh: Path | None = None) -> list[tuple[str, str, object]]:
    """(name, split, thunk) per case; the thunk returns its scores."""
    import mask_data

    cases: list[tuple[str, str, object]] = []
    if split == "fresh":  # DAVIS-layout sequences that neither split holds, judged once
        held = [p for p in fresh.iterdir() if (p / "images").is_dir() and (p / "gt").is_dir()]
        for folder in sorted(held):
            cases.append((f"davis {folder.name}", "fresh", lambda f=folder: score_davis(f)))
        return cases
    want = {"tune", "held-out"} if split == "all" else {split}
    for preset in SYNTH_PRESETS:
        for seed in [0, *seeds]:
            part = "tune" if seed == 0 else "held-out"
            if part in want:
                cases.append((f"synth {preset} seed {seed}", part, lambda p=preset, s=seed: (
                    score_stage(q := synth_case(data, p, s), data / "out" / q.name,
                                q / "gt" / "camera_mask.png"))))
    if "held-out" in want:
        for name, changes in VARIANTS_SYNTH.items():
            cases.append((f"variant {name}", "held-out", lambda n=name, c=changes: (
                score_stage(q := synth_case(data, "crane-easy", 3, c, VARIANT_FRAMES, n),
                            data / "out" / q.name, q / "gt" / "camera_mask.png"))))
    root = mask_data.data_root()
    if root is None:
        print("no real data (set COLMASK_DATA): DAVIS, photo sets and composites left out")
        return cases
    for part, names in (("tune", mask_data.DAVIS_TUNE), ("held-out", mask_data.DAVIS_HELD_OUT)):
        if part not in want:
            continue
        for name in names:
            folder = root / "davis" / name
            if (folder / "images").is_dir():
                cases.append((f"davis {name}", part, lambda f=folder: score_davis(f)))
        first = names[0]
        if (root / "davis" / first / "images").is_dir():
            def composite(first=first):
                out = data / "suite" / f"composite-{first}"
                if not (out / "manifest.json").is_file():
                    mask_data.composite(root / "davis" / first / "images", out, seed=0,
                                        kind="rig+overlay", object_gt_dir=root / "davis" / first
                                        / "gt", overwrite=True)
                return score_stage(out, data / "out" / out.name, out / "gt" / "camera_mask.png")
            cases.append((f"composite rig+overlay on {first}", part, composite))
    for name, images in mask_data.photo_sets(root).items():
        part = "tune" if name == "sceaux" else "held-out"
        if part in want:
            cases.append((f"photos {name} (no occluder)", part,
                          lambda i=images, n=name: score_photos(i, data / "out" / f"photos-{n}")))
    return cases


def score_photos(images: Path, work: Path) -> dict:
    from colmask.masks.generate import generate

    start = time.perf_counter()
    out = generate(images, work, overwrite=True, **SUITE_SEGMENTER)
    prompts = json.loads((out / "prompts.json").read_text())["images"]
    return {"mIoU": None, "mRecall": None, "mPrecision": None, "masked": _masked(prompts),
            "abstained": sum(1 for p in prompts if p.get("abstained")), "images": len(prompts),
            "s_per_image": (time.perf_counter() - start) / len(prompts)}


def run_suite(data: Path, split: str, seeds: list[int], only: list[str], json_out,
              fresh: Path | None = None) -> None:
    import warnings

    warnings.simplefilter("ignore")  # the segmenter's one-line warnings: counted in the table
    rows = []
    for name, part, thunk in suite_cases(data, split, seeds, fresh):
        if only and not any(o in name for o in only):
            continue
        r = thunk()
        rows.append({"case": name, "split": part, **r})
        print(_row(rows[-1]), flush=True)
    print("\n| case | split | images | occluder mIoU | mRecall | mPrecision | masked | "
          "abstained | s/image |\n| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for row in rows:
        print(_row(row))
    if json_out:
        json_out.write_text(json.dumps(rows, indent=2))


def _row(r: dict) -> str:
    def f(v, spec=".3f"):
        return "—" if v is None else format(v, spec)
    return (f"| {r['case']} | {r['split']} | {r['images']} | {f(r['mIoU'])} | {f(r['mRecall'])} "
            f"| {f(r['mPrecision'])} | {f(r['masked'], '.2%')} | {r['abstained']} "
            f"| {r['s_per_image']:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "colmask-bench")
    parser.add_argument("--datasets", default="crane-easy,crane-hard,crane-traffic")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--speed-frames", type=int, default=8)
    parser.add_argument("--json", type=Path, help="also write every number here")
    parser.add_argument("--no-davis", dest="davis", action="store_false",
                        help="skip $COLMASK_DATA/davis (real footage, moving objects)")
    parser.add_argument("--figures", type=Path, help="write prompt figures here and stop")
    parser.add_argument("--suite", choices=("tune", "held-out", "all", "fresh"),
                        help="run the wider evaluation set (one split, or both) and stop; "
                        "fresh: the sequences in --fresh")
    parser.add_argument("--fresh", type=Path, help="--suite fresh: a folder of DAVIS-layout "
                        "sequences (NAME/images, NAME/gt) that neither split holds")
    parser.add_argument("--seeds", default="1,2", help="held-out seeds of the crane presets")
    parser.add_argument("--only", default="", help="comma-separated substrings of case names")
    parser.add_argument("--segmenter", default="geometry", help="--suite: the segmenter run")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="--suite: the segmenter's options (repeatable), e.g. "
                        "checkpoint=WEIGHTS/yolov3-tiny.weights for geometry-objects; the "
                        "speed run: the geometry segmenter's, e.g. still_sway=10")
    args = parser.parse_args()
    from colmask.errors import ColmaskError
    from colmask.files import output_lock

    try:  # a second run on the same --data would overwrite this one's outputs mid-way
        with output_lock(args.data):
            _main(args)
    except ColmaskError as exc:
        raise SystemExit(f"bench_masks.py: {exc}") from None


def _main(args: argparse.Namespace) -> None:
    SUITE_SEGMENTER.update(segmenter=args.segmenter, segmenter_options=dict(
        item.split("=", 1) for item in args.option))
    os.environ.setdefault("COLMASK_PROGRESS", "0")
    if args.suite:
        if (args.suite == "fresh") != (args.fresh is not None):
            raise SystemExit("bench_masks.py: --suite fresh and --fresh DIR go together")
        if args.fresh is not None and not args.fresh.is_dir():
            raise SystemExit(f"bench_masks.py: --fresh {args.fresh}: no such folder")
        seeds = [int(s) for s in args.seeds.split(",") if s]
        run_suite(args.data, args.suite, seeds, [o for o in args.only.split(",") if o],
                  args.json, args.fresh)
        return
    if args.figures:
        args.figures.mkdir(parents=True, exist_ok=True)
        for name, index in (("crane-easy", 30), ("crane-hard", 30)):
            figure(dataset(args.data, name) / "images", index,
                   args.figures / f"prompts_{name.replace('-', '_')}.png")
        import mask_data

        root = mask_data.data_root()
        soapbox = root / "davis" / "soapbox" / "images" if root else None
        if soapbox is not None and soapbox.is_dir():
            figure(soapbox, 40, args.figures / "prompts_davis_soapbox.png")
        return
    results: dict = {}
    for name in [n for n in args.datasets.split(",") if n]:
        seq = dataset(args.data, name)
        for variant in args.variants.split(","):
            preset, options = VARIANTS[variant]
            r = run_variant(seq, preset, options, args.data / "out" / f"{name}-{variant}")
            results[f"{name} / {variant}"] = r
            f, o = r["final"], r["occluder"]
            print(f"{name:11s} {variant:18s} final mIoU {f['mIoU']:.3f} mRecall {f['mRecall']:.3f}"
                  f" | occluder mIoU {o['mIoU']:.3f} mDice {o['mDice']:.3f} mRecall "
                  f"{o['mRecall']:.3f} mPrec {o['mPrecision']:.3f} | prompts {r['prompts']}"
                  f" raw fg {r['raw_foreground_ratio']:.3f} accepted {r['accepted_masks']}/"
                  f"{r['images']} | {r['s_per_image']:.2f} s/img", flush=True)
    import mask_data

    root = mask_data.data_root()
    for folder in sorted((root / "davis").glob("*")) if args.davis and root else []:
        d = davis(folder)
        results[f"davis / {folder.name}"] = d
        print(f"davis {folder.name:13s} paper  mIoU {d['mIoU']:.3f} mRecall {d['mRecall']:.3f} "
              f"mPrec {d['mPrecision']:.3f} ({d['n_images']} frames)", flush=True)
    for preset in ("paper", "fast") if args.speed_frames > 0 else ():
        big = dataset(args.data, "crane-easy", frames=args.speed_frames, size=(1882, 1056))
        s = speed(big, preset)
        results[f"speed / {preset}"] = s
        print(f"speed {preset:5s} {s['size'][0]}x{s['size'][1]}: {s['wall_s_per_image']:.2f} s/img "
              f"wall, {s['cpu_s_per_image']:.2f} CPU-s/img (load average {s['load_average']:.1f})")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
