"""Progress bars on stderr. ``COLMASK_PROGRESS=0`` turns them off."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(iterable: Iterable[T], *, desc: str, total: int | None = None) -> Iterator[T]:
    disable = os.environ.get("COLMASK_PROGRESS", "1") == "0"
    yield from tqdm(
        iterable, desc=desc, total=total, file=sys.stderr, disable=disable, leave=False,
        dynamic_ncols=True, mininterval=0.5,
    )
