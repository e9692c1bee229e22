"""Many sequences at once (``colmask batch``): one :func:`colmask.pipeline.runner.run` per sequence,
sequences in parallel on local job processes or a Dask cluster (colmask.executors).

A manifest is a JSON file::

    {"defaults": {"mvs_preset": "fast"},
     "sequences": [{"name": "site-a", "images": "site-a/images"},
                   {"name": "site-b", "images": "/data/b",
                    "options": {"sfm_preset": "calibrated"}}]}

(``defaults`` and ``options`` hold RunOptions fields; relative paths are from the
manifest's folder), or a folder of sequence folders: each
subfolder is a sequence of that name, its images in ``images/`` if it has one, else in
itself. ``OUT/<name>`` is each sequence's WORK folder; ``OUT/batch_report.md`` and
``.json`` hold one row per sequence (status, stage times, registered images, points, the
one-line failure reason), rewritten as each sequence ends. A sequence finished with the
same options is skipped, an interrupted one resumes (pipeline.run's own rules), and one
sequence's failure never stops the others.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from colmask import executors
from colmask.errors import ColmaskError
from colmask.files import output_lock, write_json, write_text
from colmask.pipeline import layout, state
from colmask.pipeline import runner as pipeline
from colmask.progress import progress
from colmask.reports import markdown

REPORT_MD, REPORT_JSON = "batch_report.md", "batch_report.json"
#: segmenter options that name a file or folder, resolved from the manifest's folder
PATH_OPTIONS = ("masks_from", "checkpoint")
#: the stage times of a row, from run_report.json's seconds
STAGE_SECONDS = ("frontend", "sfm", "depth", "fusion", "total")


@dataclass(frozen=True, kw_only=True)
class Sequence:
    """One manifest entry: ``OUT/<name>`` runs ``images`` with ``options``."""

    name: str
    images: Path
    options: state.RunOptions = field(default_factory=state.RunOptions)


def _options(values: Any, where: str, base: Path) -> dict[str, Any]:
    """RunOptions fields from a manifest object; unknown names raise, listing the valid."""
    if not isinstance(values, dict):
        raise ColmaskError(f"{where} must be an object of RunOptions fields")
    valid = [f.name for f in dataclasses.fields(state.RunOptions)]
    unknown = sorted(set(values) - set(valid))
    if unknown:
        raise ColmaskError(f"{where}: unknown option(s) {', '.join(unknown)}; valid: "
                           f"{', '.join(valid)}")
    values = dict(values)
    seg = values.get("segmenter_options")
    if seg is not None:
        if not isinstance(seg, dict):
            raise ColmaskError(f"{where}.segmenter_options must be an object")
        values["segmenter_options"] = {
            k: (base / v).resolve() if k in PATH_OPTIONS and isinstance(v, str) else v
            for k, v in seg.items()
        }
    return values


def read_manifest(manifest: str | Path, out: str | Path | None = None) -> list[Sequence]:
    """The sequences of a manifest file or folder (see the module docstring); a malformed
    manifest is one ColmaskError naming the entry. Image folders are not read here: a
    missing or empty one fails its own sequence, not the batch. A folder manifest leaves
    out the batch's own output ``out`` where it lies inside."""
    manifest = Path(manifest)
    if manifest.is_dir():
        skip = None if out is None else Path(out).resolve()
        subfolders = sorted(p for p in manifest.iterdir() if p.is_dir()
                            and not p.name.startswith(".") and p.resolve() != skip)
        if not subfolders:
            raise ColmaskError(f"{manifest} holds no sequence folders")
        return [Sequence(name=p.name, images=p / "images" if (p / "images").is_dir() else p)
                for p in subfolders]
    if not manifest.is_file():
        raise ColmaskError(f"manifest not found: {manifest}")
    try:
        data = json.loads(manifest.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ColmaskError(f"manifest {manifest} is not JSON: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("sequences"), list):
        raise ColmaskError(f"manifest {manifest} needs a \"sequences\" list")
    extra = sorted(set(data) - {"defaults", "sequences"})
    if extra:
        raise ColmaskError(f"manifest {manifest}: unknown key(s) {', '.join(extra)}; valid: "
                           "defaults, sequences")
    base = manifest.resolve().parent
    defaults = _options(data.get("defaults", {}), "defaults", base)
    sequences, names = [], set()
    for i, entry in enumerate(data["sequences"]):
        where = f"sequences[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("images"), str):
            raise ColmaskError(f"manifest {manifest}: {where} needs \"images\", a folder")
        extra = sorted(set(entry) - {"name", "images", "options"})
        if extra:
            raise ColmaskError(f"manifest {manifest}: {where}: unknown key(s) "
                               f"{', '.join(extra)}; valid: name, images, options")
        images = base / entry["images"]
        name = entry.get("name", images.parent.name if images.name == "images" else images.name)
        if not isinstance(name, str) or not name or name.startswith(".") or "/" in name:
            raise ColmaskError(f"manifest {manifest}: {where}: name {name!r} is no folder name")
        if name in names:
            raise ColmaskError(f"manifest {manifest}: two sequences are named {name!r}")
        names.add(name)
        own = _options(entry.get("options", {}), f"{where}.options", base)
        sequences.append(Sequence(name=name, images=images,
                                  options=state.RunOptions(**{**defaults, **own})))
    if not sequences:
        raise ColmaskError(f"manifest {manifest} lists no sequences")
    return sequences


def _same_run(work: Path, options: state.RunOptions) -> bool:
    """``work`` holds a finished run with ``options`` (its MVS device aside)."""
    if not layout.finished(work, layout.RUN_REPORT):
        return False
    try:
        recorded = json.loads((work / layout.RUN_REPORT).read_text()).get("options", {})
    except (OSError, ValueError, AttributeError):
        return False  # pipeline.run names what is wrong with it
    as_json = json.loads(json.dumps(vars(options), default=str))
    recorded = {**as_json, **recorded}  # a run from before an option existed ran its default
    speed_only = set(state.SPEED_ONLY)
    return ({k: v for k, v in recorded.items() if k not in speed_only}
            == {k: v for k, v in as_json.items() if k not in speed_only})


def _row(sequence: Sequence, work: Path, status: str, reason: str | None = None,
         wall_s: float | None = None, worker: str | None = None) -> dict[str, Any]:
    """A report row: the numbers of ``work``'s run_report.json where it has one."""
    report = {}
    if status != "failed" and (work / layout.RUN_REPORT).is_file():
        report = json.loads((work / layout.RUN_REPORT).read_text())
    seconds = report.get("seconds", {})
    return {
        "name": sequence.name, "status": status, "images": report.get("images"),
        "registered_images": report.get("registered_images"), "points": report.get("points"),
        "seconds": {k: seconds.get(k) for k in STAGE_SECONDS} if seconds else None,
        "wall_s": None if wall_s is None else round(wall_s, 3), "worker": worker,
        "reason": reason, "work": str(work), "images_dir": str(sequence.images),
    }


def run_sequence(sequence: Sequence, work: Path, overwrite: bool = False) -> dict[str, Any]:
    """One sequence's task, in a job process or a Dask worker: ``pipeline.run`` and its row.
    A ColmaskError is the row's one-line reason, not a failure of the batch."""
    # the stages inside run on this worker: a nested Dask client would wait for workers
    # that this batch's own tasks hold
    os.environ[executors.SCHEDULER_ENV] = ""
    start = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        pipeline.run(sequence.images, work, sequence.options, overwrite=overwrite)
    except ColmaskError as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return _row(sequence, work, "failed", reason, time.perf_counter() - start, worker)
    except Exception as exc:  # a bug: this sequence's row keeps its traceback, the rest runs
        import traceback

        first = (str(exc).splitlines() or [""])[0]
        row = _row(sequence, work, "failed", f"internal error {type(exc).__name__}: {first}",
                   time.perf_counter() - start, worker)
        return {**row, "traceback": traceback.format_exc()}
    return _row(sequence, work, "done", None, time.perf_counter() - start, worker)


def write_report(out: Path, rows: list[dict[str, Any]]) -> Path:
    """``OUT/batch_report.json`` and ``.md`` (rows in manifest order); returns the .md."""
    write_json(out / REPORT_JSON, {"sequences": rows})
    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "skipped", "failed",
                                                               "pending")}
    headers = ["Sequence", "Status", "Images", "Registered", "Points"] + [
        f"{s} s" for s in STAGE_SECONDS] + ["Wall s", "Reason"]
    body = [
        [r["name"], r["status"], r["images"], r["registered_images"], r["points"]]
        + [(r["seconds"] or {}).get(s) for s in STAGE_SECONDS]
        + [r["wall_s"], (r["reason"] or "").replace("|", "\\|") or None]
        for r in rows
    ]
    summary = ", ".join(f"{n} {s}" for s, n in counts.items() if n)
    text = (f"# Batch report\n\n{len(rows)} sequences: {summary}. Stage times are each run's "
            "own (run_report.json); wall s is this batch's task time (none: skipped).\n\n"
            f"{markdown.table(headers, body)}\n")
    return write_text(out / REPORT_MD, text)


def run(
    manifest: str | Path,
    out: str | Path,
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    overwrite: bool = False,
) -> list[dict[str, Any]]:
    """Every sequence of ``manifest`` into ``out/<name>``, ``jobs`` at a time (local job
    processes) or on ``scheduler``'s Dask cluster; returns the rows of the report.

    ``overwrite`` redoes finished sequences too. One batch per ``out`` at a time.
    """
    if jobs < 1:
        raise ColmaskError(f"--jobs needs a positive count, got {jobs}")
    sequences = read_manifest(manifest, out)
    scheduler = executors.resolve(scheduler)
    out = Path(out)
    with output_lock(out):
        out.mkdir(parents=True, exist_ok=True)
        rows = {s.name: _row(s, out / s.name, "pending") for s in sequences}
        todo = []
        for s in sequences:
            if not overwrite and _same_run(out / s.name, s.options):
                rows[s.name] = _row(s, out / s.name, "skipped")
            else:
                todo.append(s)
        write_report(out, list(rows.values()))
        if todo:
            # a sequence per task; no more job processes than sequences
            with executors.make_executor(scheduler or "", min(jobs, len(todo))) as pool:
                futures = {pool.submit(run_sequence, s, out / s.name, overwrite): s
                           for s in todo}
                for done in progress(as_completed(futures), desc="batch", total=len(futures)):
                    s = futures[done]
                    try:
                        rows[s.name] = done.result()
                    except Exception as exc:
                        if not executors.lost_worker(exc):
                            raise
                        rows[s.name] = _row(s, out / s.name, "failed", (
                            "its worker process died (out of memory?); rerun to resume"))
                    write_report(out, list(rows.values()))
        return list(rows.values())
