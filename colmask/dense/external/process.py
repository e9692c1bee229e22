"""Finding and running external binaries: clear errors with the tail of their output."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from colmask.errors import ColmaskError
from colmask.interfaces import MVSBackend

TAIL_CHARS = 1500


class ExternalBackend(MVSBackend):
    """An MVS backend that runs an external program and converts its maps into
    ``workspace/stereo``; :meth:`report` says what its last run did."""

    def __init__(self, options=None, /, **overrides) -> None:
        super().__init__(options, **overrides)
        self._report: dict = {}

    def finish(self, workspace: Path, masks_dir: Path | None, binary: Path,
               reused: bool = False) -> Path:
        """The masks applied to the converted maps (as ``colmask filter-depth`` does), the
        run recorded for :meth:`report`; returns ``workspace/stereo``."""
        from colmask.dense.depth_filters import list_colmap_maps, mask_colmap_maps

        stereo = Path(workspace) / "stereo"
        masking = None if masks_dir is None else mask_colmap_maps(
            Path(workspace), Path(masks_dir), stereo)
        self._report = {
            "images": len({name for name, _ in list_colmap_maps(stereo)}),
            "binary": str(binary), "reused": reused, "masking": masking,
        }
        return stereo

    def report(self) -> dict:
        return dict(self._report)


def resolve_binary(given: str | os.PathLike | None, env: str, default: str, what: str) -> Path:
    """``given``, else ``$env``, else ``default`` on PATH; a missing one says how to point at it."""
    candidate = given or os.environ.get(env) or shutil.which(default)
    hint = f"pass its path as an option or set {env}"
    if not candidate:
        raise ColmaskError(f"{what} binary {default!r} not found on PATH; {hint}")
    path = Path(candidate)
    if not path.is_file():
        found = shutil.which(str(candidate))
        if found is None:
            raise ColmaskError(f"{what} binary not found: {candidate}; {hint}")
        path = Path(found)
    if not os.access(path, os.X_OK):
        raise ColmaskError(f"{what} binary {path} is not executable")
    return path


def tail(text: str, limit: int = TAIL_CHARS) -> str:
    text = text.strip()
    return text if len(text) <= limit else "..." + text[-limit:]


def marked_lines(text: str, marker: str) -> list[str]:
    """Each line of ``text`` holding ``marker`` (any case), from the marker on."""
    found = []
    for line in text.splitlines():
        at = line.lower().find(marker.lower())
        if at >= 0:
            found.append(line[at:].strip())
    return found


def _failure(what: str, cmd: Sequence[str], code: int, stderr: str, stdout: str,
             error_marker: str | None = None) -> ColmaskError:
    marked = marked_lines(stderr + "\n" + stdout, error_marker) if error_marker else []
    if marked:  # the program's own error lines, not the banner that ends its log
        return ColmaskError(
            f"{what} failed (exit code {code}): {' '.join(map(str, cmd))}; its errors: "
            + tail(" | ".join(marked))
        )
    shown = tail(stderr) or tail(stdout) or "(no output)"
    return ColmaskError(
        f"{what} failed (exit code {code}): {' '.join(map(str, cmd))}; output tail: "
        + shown.replace("\n", " | ")
    )


def run_binary(
    cmd: Sequence[str | os.PathLike], what: str, log_dir: Path, *,
    on_line: Callable[[str], None] | None = None, timeout_s: float | None = None,
    cwd: Path | None = None, error_marker: str | None = None,
) -> None:
    """Run ``cmd``; stdout and stderr go to ``log_dir/<name>.{stdout,stderr}.log``.

    ``on_line`` sees each stdout line as it arrives (the binary keeps running
    meanwhile). A non-zero exit raises with the tail of stderr (or stdout), or,
    for a binary that logs its errors among everything else (OpenMVS prints
    ``error: ...`` on stdout before a memory report), with the lines holding
    ``error_marker``; past ``timeout_s`` the binary is killed, even one that prints nothing.
    """
    cmd = [str(c) for c in cmd]
    log_dir.mkdir(parents=True, exist_ok=True)
    stem = Path(cmd[0]).name
    out_log, err_log = log_dir / f"{stem}.stdout.log", log_dir / f"{stem}.stderr.log"
    try:
        with open(out_log, "w") as out_f, open(err_log, "w") as err_f:
            proc = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=err_f, text=True, bufsize=1, cwd=cwd,
                start_new_session=True,  # its own process group: a kill reaches its children
            )
            expired = threading.Event()

            def kill() -> None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)

            def expire() -> None:
                expired.set()
                kill()

            timer = None if timeout_s is None else threading.Timer(timeout_s, expire)
            if timer is not None:
                timer.start()
            try:
                assert proc.stdout is not None
                for line in proc.stdout:
                    out_f.write(line)
                    if on_line is not None:
                        on_line(line.rstrip("\n"))
                code = proc.wait()
            except BaseException:
                kill()
                proc.wait()
                raise
            finally:
                if timer is not None:
                    timer.cancel()
    except OSError as exc:
        raise ColmaskError(f"cannot run {what} ({cmd[0]}): {exc.strerror or exc}") from exc
    if expired.is_set():
        raise ColmaskError(f"{what} did not finish within {timeout_s} s: {' '.join(cmd)}")
    if code != 0:
        raise _failure(what, cmd, code, err_log.read_text(errors="replace"),
                       out_log.read_text(errors="replace"), error_marker)
