"""Every mask generator through the same pipeline, then one report (``colmask compare``).

The paper's protocol (section 4.5): the same images, common border mask,
COLMAP settings (a fresh database per method), MVS and fusion settings; only
the mask generator changes. ``ablation="stages"`` runs Table 5's conditions
(no mask / sparse-stage only / dense-stage only / full) and ``"grid"``
Table 6's (grid vs no-grid prompts) for each named segmenter instead.

``REPORT`` layout::

    REPORT/methods/<slug>/   one `colmask run` work folder per method (colmask.pipeline.runner)
    REPORT/aligned/<slug>.ply that method's cloud in the reference frame (GT when given)
    REPORT/figures/          overlays, Figure 3/4-style plots, cloud renderings, bar charts
    REPORT/compare.json      settings, every method's status and every table's rows
    REPORT/report.md, REPORT/report.html (self-contained)

A method that fails is marked failed with its one-line reason; the others
still get their rows. Re-running the same command reuses finished methods
and retries failed ones; ``overwrite`` starts from scratch.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from colmask import plugins
from colmask.errors import ColmaskError
from colmask.files import INCOMPLETE, finish_output, prepare_output, write_json
from colmask.io.binary import read_json
from colmask.pipeline import runner as pipeline
from colmask.pipeline import state
from colmask.pipeline.layout import RUN_REPORT
from colmask.pipeline.state import RunOptions

COMPARE_JSON = "compare.json"
METHODS = "methods"
ABLATIONS = ("stages", "grid")
GT = "gt"  # pseudo-segmenter: the `folder` segmenter on GT/masks
#: segmenters whose prompts have the grid switch (Table 6); the option is a PromptOptions field
GRID_OPTION = "grid"


@dataclass(frozen=True)
class Method:
    """One row of every table: a label and the pipeline settings behind it."""

    label: str
    options: RunOptions

    @property
    def slug(self) -> str:
        """The method's folder name under ``REPORT/methods``."""
        return re.sub(r"[^a-z0-9]+", "-", self.label.lower()).strip("-") or "method"


def _takes_device(name: str) -> bool:
    """Whether segmenter ``name`` runs a model, i.e. takes a ``device`` option."""
    return name != GT and plugins.takes("segmenter", name, "device")


def _segmenter(name: str, gt: Path | None, extra: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """RunOptions fields for segmenter ``name``; an unknown one lists the installed ones."""
    if name == GT:
        if gt is None:
            raise ColmaskError("segmenter 'gt' needs --gt DIR (a folder with masks/)")
        if not (gt / "masks").is_dir():
            raise ColmaskError(f"ground-truth masks not found: {gt / 'masks'}")
        return {"segmenter": "folder",
                "segmenter_options": {"masks_from": str((gt / "masks").resolve())}}
    plugins.get("segmenter", name)  # raises naming the installed ones and the extra to install
    return {"segmenter": name, "segmenter_options": dict(extra.get(name, {})) or None}


def plan(
    segmenters: list[str],
    base: RunOptions,
    *,
    gt: Path | None = None,
    ablation: str | None = None,
    segmenter_options: dict[str, dict[str, Any]] | None = None,
    device: str | None = None,
) -> list[Method]:
    """The methods to run: one per segmenter, or the ablation's conditions per segmenter.

    ``base`` holds the settings every method shares (``base.device`` is the MVS
    stage's); ``segmenter_options`` maps a segmenter name to its own options (e.g. a
    checkpoint); ``device`` goes to every segmenter that runs a model (one that takes a
    ``device`` option), unless its own options name one.
    """
    extra = {name: dict(opts) for name, opts in (segmenter_options or {}).items()}
    names = list(dict.fromkeys(s.strip() for s in segmenters if s.strip()))
    if not names:
        raise ColmaskError("--segmenters needs at least one name, e.g. none,geometry")
    if device is not None:
        takers = [name for name in names if _takes_device(name)]
        if not takers:
            raise ColmaskError(
                f"--device is for segmenters that run a model and none of {', '.join(names)} "
                "does; the MVS stage's device is --mvs-device"
            )
        for name in takers:
            extra.setdefault(name, {}).setdefault("device", device)
    if ablation is not None and ablation not in ABLATIONS:
        raise ColmaskError(f"unknown ablation {ablation!r}; valid: {', '.join(ABLATIONS)}")
    unused = set(segmenter_options or {}) - set(names)
    if unused:
        raise ColmaskError(
            f"options given for segmenter(s) not compared: {', '.join(sorted(unused))}"
        )
    specs = {name: _segmenter(name, gt, extra) for name in names}
    if ablation is None:
        return [Method(name, replace(base, **specs[name])) for name in names]
    masked = [n for n in names if n != "none"]
    if not masked:
        raise ColmaskError(f"--ablation {ablation} needs a segmenter other than 'none'")
    methods = []
    if ablation == "stages":
        # the no-mask condition uses no masks at all, so it runs once, with `none`
        methods.append(Method("no mask", replace(base, segmenter="none", segmenter_options=None,
                                                 sparse_masks=False, dense_masks=False)))
        for name in masked:
            for label, sparse, dense in (("sparse only", True, False),
                                         ("dense only", False, True), ("full", True, True)):
                methods.append(Method(f"{name} {label}", replace(
                    base, **specs[name], sparse_masks=sparse, dense_masks=dense)))
        return methods
    for name in masked:
        if name in (GT, "folder"):
            raise ColmaskError(f"--ablation grid needs a prompt-based segmenter, not {name!r}")
        for label, grid in (("grid", True), ("no grid", False)):
            options = {**(specs[name]["segmenter_options"] or {}), GRID_OPTION: grid}
            methods.append(Method(f"{name} {label}", replace(
                base, segmenter=name, segmenter_options=options)))
    return methods


def _as_json(options: RunOptions) -> dict[str, Any]:
    return json.loads(json.dumps(vars(options), default=str))


def _without_speed_options(options: dict[str, Any]) -> dict[str, Any]:
    """``options`` less those that change only how fast a method runs (the MVS and the
    segmenter's device, state.SPEED_ONLY): a rerun on another device reuses a method."""
    out = {k: v for k, v in options.items() if k not in state.SPEED_ONLY}
    if isinstance(out.get("segmenter_options"), dict):
        seg = {k: v for k, v in out["segmenter_options"].items() if k not in state.SPEED_ONLY}
        out["segmenter_options"] = seg or None
    return out


def method_state(work: Path, method: Method) -> str:
    """``"new"``, ``"partial"`` (an interrupted or failed run to resume) or ``"finished"``.

    A finished run with other settings raises: reusing it would compare unlike runs.
    """
    if not work.is_dir() or not any(work.iterdir()):
        return "new"
    if (work / INCOMPLETE).exists():
        return "partial"
    report_path = work / RUN_REPORT
    if not report_path.is_file():
        raise ColmaskError(f"{work} is not a finished colmask run; pass --overwrite")
    ran = read_json(report_path, "run report").get("options", {})
    if not isinstance(ran, dict):
        raise ColmaskError(f"corrupt run report {report_path}: options is not an object")
    ran, wanted = _without_speed_options(ran), _without_speed_options(_as_json(method.options))
    differ = sorted(k for k in wanted if ran.get(k) != wanted[k])
    if differ:
        key = differ[0]
        raise ColmaskError(
            f"method {method.label!r} in {work} ran with other settings ({key}: "
            f"{ran.get(key)!r}, now {wanted[key]!r}); pass --overwrite or choose another -o"
        )
    return "finished"


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def run_methods(images: Path, report: Path, methods: list[Method]) -> list[dict[str, Any]]:
    """Run (or reuse) every method; a failure is recorded, never raised.

    Returns one status dict per method: ``label``, ``slug``, ``work``,
    ``status`` (``ok``, ``reused``, ``failed``), ``reason`` and ``options``.
    """
    from colmask.progress import progress

    states = {m.slug: method_state(report / METHODS / m.slug, m) for m in methods}
    results = []
    for method in progress(methods, desc="compare", total=len(methods)):
        work = report / METHODS / method.slug
        entry: dict[str, Any] = {"label": method.label, "slug": method.slug,
                                 "work": f"{METHODS}/{method.slug}", "reason": None,
                                 "options": _as_json(method.options)}
        if states[method.slug] == "finished":
            entry["status"] = "reused"
        else:
            try:
                pipeline.run(images, work, method.options)
                entry["status"] = "ok"
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # one method's failure must not lose the others
                entry.update(status="failed", reason=_one_line(exc))
        results.append(entry)
    return results


def _prepare(report: Path, images: Path, methods: list[Method], overwrite: bool) -> Path:
    """A compare report folder is resumable: an earlier report is reused method by method.

    Everything that would refuse the rerun is checked before anything is touched.
    """
    previous = report / COMPARE_JSON
    if previous.is_file() and not overwrite:
        ran_on = read_json(previous, "compare report").get("images")
        if ran_on != str(images.resolve()):
            raise ColmaskError(
                f"{report} compares another image folder ({ran_on}); pass --overwrite "
                "or choose another -o"
            )
        for method in methods:
            method_state(report / METHODS / method.slug, method)
        (report / INCOMPLETE).touch()  # prepare_output then keeps it as a resumed run
    return prepare_output(report, overwrite=overwrite, inputs=[images])


def compare(
    images: str | Path,
    report: str | Path,
    segmenters: list[str],
    *,
    gt: str | Path | None = None,
    ablation: str | None = None,
    base: RunOptions | None = None,
    segmenter_options: dict[str, dict[str, Any]] | None = None,
    device: str | None = None,
    tolerances: tuple[float, ...] | None = None,
    overwrite: bool = False,
) -> Path:
    """Run every method, evaluate, draw and write ``REPORT``; returns ``report``.

    ``device``: the segmenters' (those that run a model; :func:`plan`), the MVS
    stage's is ``base.device``. ``tolerances`` (m, ground-truth units) for the dense
    table; None = the evaluation's defaults.
    """
    from colmask.compare import report as compare_report

    images = Path(images)
    if not images.is_dir():
        raise ColmaskError(f"image folder not found: {images}")
    gt = Path(gt) if gt is not None else None
    if gt is not None and not gt.is_dir():
        raise ColmaskError(f"ground-truth folder not found: {gt}")
    methods = plan(segmenters, base or RunOptions(), gt=gt, ablation=ablation,
                   segmenter_options=segmenter_options, device=device)
    report = _prepare(Path(report), images, methods, overwrite)
    statuses = run_methods(images, report, methods)
    summary = {
        "images": str(images.resolve()),
        "gt": str(gt.resolve()) if gt is not None else None,
        "ablation": ablation,
        "segmenters": segmenters,
        "methods": statuses,
    }
    write_json(report / COMPARE_JSON, summary)  # statuses survive a failing report step
    summary.update(compare_report.build(images, report, statuses, gt=gt, ablation=ablation,
                                        tolerances=tolerances))
    write_json(report / COMPARE_JSON, summary)
    finish_output(report)
    return report
