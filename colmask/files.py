"""Atomic writes and the output-folder rules every command follows.

Every file colmask writes goes to a temporary sibling first and is renamed
into place, so an interrupted run never leaves a half-written file that looks
complete. A folder that a stage is still filling holds ``.colmask-incomplete``;
a rerun resumes it, and a finished folder is refused unless ``overwrite``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colmask.errors import ColmaskError

INCOMPLETE = ".colmask-incomplete"


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    ``suffix`` defaults to ``path``'s own, so writers that look at the extension
    (OpenCV, Open3D) pick the right format.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.name}.",
            suffix=path.suffix if suffix is None else suffix,
            dir=path.parent,
        )
    except OSError as exc:
        raise ColmaskError(f"cannot write {path}: {exc.strerror or exc}") from exc
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:  # disk full, quota, a folder where the file should go: path unchanged
        tmp_path.unlink(missing_ok=True)
        other = exc.filename not in (None, str(tmp_path), str(path)) and exc.filename
        because = f" ({other})" if other else ""
        raise ColmaskError(f"cannot write {path}: {exc.strerror or exc}{because}") from exc
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    return write_text(
        path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n"
    )


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


def write_image(path: str | os.PathLike, image: np.ndarray, params: Iterable[int] = ()) -> Path:
    """Encode ``image`` (OpenCV channel order) by ``path``'s extension and write it atomically.

    Raises when OpenCV cannot encode it, as pycolmap's mask writer does.
    """
    path = Path(path)
    ok, buffer = cv2.imencode(path.suffix or ".png", image, list(params))
    if not ok:
        raise ColmaskError(f"could not encode {path}")
    return write_bytes(path, buffer.tobytes())


def prepare_output(
    out: str | os.PathLike, *, overwrite: bool = False, inputs: Iterable[str | os.PathLike] = ()
) -> Path:
    """Make ``out`` ready for a stage and mark it incomplete until :func:`finish_output`.

    - missing or empty: created;
    - left incomplete by an earlier run: kept, so the stage can resume;
    - finished (non-empty, no marker): refused, unless ``overwrite``, which empties it.
    ``out`` may never be, contain or lie inside one of ``inputs``.
    """
    out = Path(out).resolve()
    for inp in inputs:
        inp = Path(inp).resolve()
        if out == inp or inp.is_relative_to(out) or out.is_relative_to(inp):
            raise ColmaskError(f"output {out} overlaps input {inp}; choose another -o")
    if out.exists() and not out.is_dir():
        raise ColmaskError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / INCOMPLETE).exists():
        if not overwrite:
            raise ColmaskError(f"output {out} already exists; pass --overwrite to replace it")
        shutil.rmtree(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / INCOMPLETE).touch()
    except OSError as exc:
        raise ColmaskError(f"cannot write to {out}: {exc.strerror or exc}") from exc
    return out


def is_incomplete(out: str | os.PathLike) -> bool:
    return (Path(out) / INCOMPLETE).exists()


def finish_output(out: str | os.PathLike) -> None:
    (Path(out) / INCOMPLETE).unlink(missing_ok=True)


def refuse_existing_file(path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """For single-file outputs (a PLY, a database): refuse an existing one unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise ColmaskError(f"{path} already exists; pass --overwrite to replace it")
    if not os.access(path.parent if path.parent.exists() else Path.cwd(), os.W_OK):
        raise ColmaskError(f"cannot write to {path.parent}")
    return path


# --- one process per output folder, and what an interrupted one left -------------------------

LOCK_SUFFIX = ".colmask-lock"
#: the names ``atomic_path`` gives its temporary files: ``.<name>.<8 random chars><suffix>``
_PARTIAL = r"^\.(?P<name>.+)\.[a-z0-9_]{8}(?P<suffix>\.[^.]*)?$"
_held: dict[Path, int] = {}  # lock files this process holds, with their nesting depth


def lock_path(out: str | os.PathLike) -> Path:
    """The lock of output ``out`` (a folder or a file): ``.<name>.colmask-lock`` beside it,
    so that it never makes an empty output folder look used, nor goes with ``--overwrite``."""
    out = Path(out).resolve()
    return out.parent / f".{out.name}{LOCK_SUFFIX}"


def _holder(path: Path) -> str:
    try:
        return path.read_text().strip() or "an unknown process"
    except OSError:
        return "an unknown process"


@contextmanager
def output_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold ``out``'s lock while the block runs; a second process is refused at once.

    The lock is an ``flock`` on the lock file, which the kernel drops when its process
    dies, even by SIGKILL: a lock file left by a dead process is stale and simply taken
    over. The file says which process holds it (``pid N on HOST: command``), for the
    refusal's message. Re-entrant within one process.
    """
    import fcntl
    import socket
    import sys

    path = lock_path(out)
    if path in _held:
        _held[path] += 1
        try:
            yield path
        finally:
            _held[path] -= 1
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ColmaskError(f"cannot write to {path.parent}: {exc.strerror or exc}") from exc
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise ColmaskError(f"cannot create the lock {path}: {exc.strerror or exc}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise ColmaskError(
                f"{Path(out)} is in use by colmask {_holder(path)}; wait for it to end or "
                f"stop it (lock {path})"
            ) from None
        try:  # the holder before us may have removed the file between our open and flock
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    command = " ".join(Path(sys.argv[0]).name.split() + sys.argv[1:])[:200]
    os.ftruncate(fd, 0)
    os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}: {command}\n".encode())
    _held[path] = 1
    try:
        yield path
    finally:
        del _held[path]
        path.unlink(missing_ok=True)  # while still locked: a waiting opener retries
        os.close(fd)


def remove_partial_files(out: str | os.PathLike, *, recursive: bool = True) -> list[Path]:
    """Delete the temporary files that writes cut short by a killed process left in the
    folder ``out`` (``atomic_path``'s names), in its subfolders too if ``recursive``; returns
    them. Call it only on a folder whose lock this process holds, before resuming it."""
    import re

    removed = []
    for path in sorted(Path(out).rglob(".*") if recursive else Path(out).glob(".*")):
        match = re.match(_PARTIAL, path.name)
        if not (match and path.is_file() and not path.name.endswith(LOCK_SUFFIX)):
            continue
        if (match["suffix"] or "") != Path(match["name"]).suffix:
            continue
        path.unlink(missing_ok=True)
        removed.append(path)
    return removed
