"""Where ``colmask run`` writes each stage inside ``WORK`` (the layout in
:mod:`colmask.pipeline.runner`), and when a stage's folder counts as finished.

Imports nothing of colmask but the output helpers, so every module that reads a run
(reports, ``compare``, ``batch``) can name these without importing the pipeline.
"""

from __future__ import annotations

from pathlib import Path

from colmask.files import is_incomplete

MASKS, SFM, DENSE_MASKS, CLOUD = "masks", "sfm", "dense_masks", "cloud.ply"
SFM_FIRST, MASKS_REFINED = "sfm_first", "masks_refined"
RUN_REPORT = "run_report.json"
RUN_STATE = ".run_state.json"
#: the stages' own reports (CONTRACTS)
SFM_REPORT, MVS_REPORT, FUSE_REPORT = "sfm_report.json", "mvs_report.json", "fuse_report.json"


def finished(folder: Path, report: str) -> bool:
    """A stage's output is complete: its report exists and no incomplete marker remains."""
    return (folder / report).is_file() and not is_incomplete(folder)

