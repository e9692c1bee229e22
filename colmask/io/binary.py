"""Reading files that may be truncated, oversized or not what their name says.

Every reader of a user's or a backend's file goes through these helpers, so a
bad file gives one :class:`ColmaskError` naming it, never another exception
type, and no size read from a header is trusted before it is compared with
the bytes that are actually there.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from colmask.errors import ColmaskError


def read_file(path: str | Path, what: str) -> bytes:
    """All bytes of ``path``; ``what`` names the format in the error ("OpenMVS depth map")."""
    path = Path(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ColmaskError(f"cannot read {what} {path}: {exc.strerror or exc}") from exc


def read_text(path: str | Path, what: str) -> str:
    """``path`` decoded as UTF-8; undecodable bytes raise naming the file and the offset."""
    path = Path(path)
    data = read_file(path, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ColmaskError(
            f"corrupt {what} {path}: not UTF-8 text (byte {exc.start})"
        ) from exc


def read_json(path: str | Path, what: str = "JSON file", *, kind: type = dict) -> Any:
    """Parse ``path`` as JSON whose top level is a ``kind`` (a report is an object).

    NaN and Infinity are accepted: Python's own json writer emits them for
    float fields, so refusing them would refuse colmask's own reports.
    """
    path = Path(path)
    text = read_text(path, what)
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ColmaskError(f"corrupt {what} {path}: {exc}") from exc
    except RecursionError as exc:  # "[[[[..." nested deeper than the parser's stack
        raise ColmaskError(f"corrupt {what} {path}: nested too deeply") from exc
    if not isinstance(obj, kind):
        raise ColmaskError(
            f"corrupt {what} {path}: top level is {type(obj).__name__}, expected {kind.__name__}"
        )
    return obj


class Cursor:
    """Bounds-checked reader over a file's bytes: never reads or allocates past the end.

    Errors read ``corrupt <what> <path>: <field> needs N bytes at offset O but
    the file has S``.
    """

    def __init__(self, data: bytes, path: str | Path, what: str) -> None:
        self.data, self.path, self.what, self.offset = data, Path(path), what, 0

    @property
    def remaining(self) -> int:
        return len(self.data) - self.offset

    def fail(self, message: str) -> ColmaskError:
        return ColmaskError(f"corrupt {self.what} {self.path}: {message}")

    def take(self, n: int, field: str) -> bytes:
        if n < 0 or n > self.remaining:
            raise self.fail(
                f"{field} needs {n} bytes at offset {self.offset} but the file has {len(self.data)}"
            )
        chunk = self.data[self.offset : self.offset + n]
        self.offset += n
        return chunk

    def skip(self, count: int, item_size: int, field: str) -> None:
        """Step over ``count`` records of ``item_size`` bytes, ``count`` from a header."""
        if count < 0 or count * item_size > self.remaining:
            raise self.fail(
                f"{field}: {count} x {item_size} bytes at offset {self.offset} but the file "
                f"has {len(self.data)}"
            )
        self.offset += count * item_size

    def unpack(self, fmt: struct.Struct | str, field: str) -> tuple:
        fmt = fmt if isinstance(fmt, struct.Struct) else struct.Struct(fmt)
        return fmt.unpack(self.take(fmt.size, field))

    def array(self, dtype: str, shape: tuple[int, ...], field: str) -> np.ndarray:
        """A copy of the next ``prod(shape)`` items; the size is checked before allocating."""
        if any(s < 0 for s in shape):
            raise self.fail(f"{field}: negative shape {shape}")
        count = int(np.prod(shape, dtype=object))  # Python ints: a huge header cannot overflow
        raw = self.take(count * np.dtype(dtype).itemsize, field)
        return np.frombuffer(raw, dtype).reshape(shape).copy()

    def cstring(self, field: str, limit: int = 1 << 16) -> bytes:
        """A NUL-terminated string (the NUL is consumed, not returned)."""
        end = self.data.find(b"\0", self.offset, self.offset + limit)
        if end < 0:
            raise self.fail(f"{field} at offset {self.offset} has no terminating NUL")
        value = self.data[self.offset : end]
        self.offset = end + 1
        return value
