"""Windows of a sequence for the mask stage's tasks (``colmask masks --scheduler``).

A window is ``core`` frames, whose masks its task writes, plus up to ``halo`` read-only
neighbours on each side (the segmenter's :attr:`~colmask.interfaces.Segmenter.halo`),
whose images and pairs the core's masks depend on. A :class:`SequenceWindow` is an
:class:`~colmask.images.ImageSequence` of the window's frames only (it reads nothing
else) that also says where it sits in the whole sequence: ``start``, ``core`` and
``total``, all in whole-sequence indices. A segmenter that depends on absolute indices
(the ``geometry`` segmenter seeds OpenCV's random generator per frame pair) uses them, so
that a window's core masks are those of one run over the whole sequence; where a mask
depends on state from beyond the halo, the segmenter says so in its report and
:func:`regroup` names the windows to redo as one.
"""

from __future__ import annotations

from dataclasses import dataclass

from colmask.errors import ColmaskError
from colmask.images import ImageSequence

#: windows per worker by default: a slow or lost worker holds up a quarter of its share
TASKS_PER_WORKER = 4
#: the default window's core is at least this many halos long: each window redoes its two
#: halos' work, so the overhead stays at most about 2 / MIN_CORE_PER_HALO (docs/scale-out.md)
MIN_CORE_PER_HALO = 4


@dataclass(frozen=True)
class SequenceWindow(ImageSequence):
    """Frames ``start .. start + len(names) - 1`` of a ``total``-frame sequence; the masks
    of the frames in ``core`` (whole-sequence indices) are the window's output, the others
    are its halo. ``read(i)`` and ``names[i]`` are the window's own i-th frame."""

    start: int = 0
    core: range = range(0)
    total: int = 0


def window_size(n: int, workers: int, halo: int, window: int | None = None) -> int:
    """Core frames per task: ``window`` if given, else ceil(n / (TASKS_PER_WORKER x
    workers)), at least ``MIN_CORE_PER_HALO x halo`` and 1."""
    if window is not None:
        if int(window) < 1:
            raise ColmaskError(f"the mask window needs at least 1 frame, got {window}")
        return int(window)
    share = -(-n // (TASKS_PER_WORKER * max(1, workers)))
    return max(share, MIN_CORE_PER_HALO * halo, 1)


def plan(sequence: ImageSequence, halo: int, size: int) -> list[SequenceWindow]:
    """``sequence`` cut into windows of ``size`` consecutive core frames (the last may be
    shorter), each with ``halo`` neighbours each side where the sequence has them."""
    n = len(sequence)
    return [window(sequence, range(first, min(n, first + size)), halo)
            for first in range(0, n, size)]


def window(sequence: ImageSequence, core: range, halo: int) -> SequenceWindow:
    """The window of ``sequence`` whose core is ``core``, with ``halo`` frames each side
    where the sequence has them."""
    n = len(sequence)
    lo, hi = max(0, core.start - halo), min(n, core.stop + halo)
    return SequenceWindow(sequence.root, sequence.names[lo:hi], sequence.sizes[lo:hi],
                          start=lo, core=core, total=n)


def regroup(parts: list[SequenceWindow], states: list[dict | None]) -> int | None:
    """Which window to merge with the next one so that state carried along the sequence
    reaches it, or None: window ``i + 1`` whose segmenter said its first core frames took a
    mask from before its core (``leading``), or the first window when it had no mask to give
    its own (not ``anchored``: a run over the whole sequence gives them the first later one).
    ``states``: each window's report's ``_window`` entry (None: it carries nothing)."""
    for i, state in enumerate(states):
        if state is None:
            continue
        if i > 0 and state.get("leading"):
            return i - 1
        if i == 0 and len(parts) > 1 and not state.get("anchored", True):
            return 0
    return None
