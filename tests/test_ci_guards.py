"""CI cannot pass without running what matters: a cut-short step fails `.ci/run`, and a
missing built-in plugin is an error, not a silently empty registry."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from colmask import plugins

ROOT = Path(__file__).resolve().parents[1]


def _fake_make(tmp_path: Path, slow_target: str) -> dict[str, str]:
    """A ``make`` on PATH that passes every target at once, but sleeps in ``slow_target``."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    make = bin_dir / "make"
    make.write_text(
        "#!/usr/bin/env bash\n"
        f'echo "make $1" >> {tmp_path / "calls"}\n'
        f'if [ "$1" = "{slow_target}" ]; then exec sleep 60; fi\n'
        "exit 0\n"
    )
    make.chmod(0o755)
    return {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}"}


def _ci(env: dict[str, str], **budget: int) -> subprocess.CompletedProcess:
    env = {**env, **{k: str(v) for k, v in budget.items()}}
    return subprocess.run(["bash", str(ROOT / ".ci" / "run")], env=env, capture_output=True,
                          text=True, timeout=120)


def test_a_step_cut_short_by_the_budget_fails_the_ci_run(tmp_path):
    env = _fake_make(tmp_path, "test-plugins")
    # test-plugins gets 425 - 420 = 5 s of the budget, then is stopped
    result = _ci(env, CI_BUDGET_S=425, CI_MIN_STEP_S=1)
    assert result.returncode != 0
    assert "make test-plugins stopped by the CI time budget" in result.stderr
    assert "make test-slow" not in (tmp_path / "calls").read_text()


def test_a_step_the_budget_leaves_out_fails_the_ci_run(tmp_path):
    env = _fake_make(tmp_path, "none")
    result = _ci(env, CI_BUDGET_S=300, CI_MIN_STEP_S=120)  # test-plugins: 300 - 420 < 120
    assert result.returncode != 0
    assert "make test-plugins not run" in result.stderr


def test_the_ci_run_passes_when_every_step_passes_in_time(tmp_path):
    env = _fake_make(tmp_path, "none")
    result = _ci(env, CI_BUDGET_S=1800)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "calls").read_text().split("\n")[:3] == [
        "make test", "make test-plugins", "make test-slow"
    ]


def test_a_missing_built_in_plugin_is_an_error(monkeypatch):
    monkeypatch.setattr(plugins, "DEFAULT_PLUGINS",
                        (*plugins.DEFAULT_PLUGINS, "colmask.no_such_builtin"))
    plugins.reset()
    try:
        with pytest.raises(ModuleNotFoundError, match="colmask.no_such_builtin"):
            plugins.get_plugin_manager()
    finally:
        monkeypatch.undo()
        plugins.reset()
    assert "patchmatch" in plugins.names("mvs_backend")
