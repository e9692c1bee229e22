"""``colmask batch MANIFEST -o OUT [--jobs N] [--scheduler ADDRESS]``: many sequences at once."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import HelpFormatter, add_output


def add_scheduler(parser: argparse.ArgumentParser, *, what: str) -> None:
    """``--scheduler``, for every command whose tasks may run on Dask (colmask.executors)."""
    parser.add_argument(
        "--scheduler", metavar="ADDRESS",
        help=f"run {what} on a Dask cluster: a scheduler's address (tcp://HOST:8786) or "
        "local:N for N worker processes on this machine (default: $COLMASK_SCHEDULER, else "
        "local job processes; needs pip install 'colmask[dask]'; docs/scale-out.md)",
    )


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "batch", help="colmask run for every sequence of a manifest, sequences in parallel",
        description="One colmask run per sequence into OUT/<name>, sequences in parallel, "
        "with a table per sequence (status, stage times, registered images, points, failure "
        "reason) in OUT/batch_report.md and .json. MANIFEST is a JSON file "
        '({"defaults": {...}, "sequences": [{"name": ..., "images": ..., "options": {...}}]}, '
        "options as RunOptions fields) or a folder of sequence folders. A sequence finished "
        "with the same options is skipped, an interrupted one resumes; a failing sequence "
        "is reported and the others go on (exit status 1).",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("manifest", type=Path, help="JSON manifest, or a folder of sequences")
    add_output(parser, help="batch folder: OUT/<name> per sequence, OUT/batch_report.md")
    parser.add_argument(
        "--jobs", type=int, default=1,
        help="sequences run at once in local job processes (each one's stages use the "
        "cores as colmask run does)",
    )
    add_scheduler(parser, what="one task per sequence")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from colmask.pipeline import batch

    rows = batch.run(args.manifest, args.out, jobs=args.jobs, scheduler=args.scheduler,
                     overwrite=args.overwrite)
    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "skipped", "failed")}
    print(f"{len(rows)} sequences: " + ", ".join(f"{n} {s}" for s, n in counts.items() if n)
          + f"; report {Path(args.out) / batch.REPORT_MD}")
    for row in rows:
        if row["status"] == "failed":
            print(f"  {row['name']} failed: {row['reason']}")
    return 1 if counts["failed"] else 0
