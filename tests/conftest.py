"""Shared fixtures: the CLI as a subprocess, the one-line-error contract, and a tiny dataset collected once per
session by the real `dimwam collect` (every task, one episode each, two worker processes)."""
from __future__ import annotations

import os

# headless rendering (docs/design.md, "Tasks"); inherited by CLI subprocesses
os.environ.setdefault("MUJOCO_GL", "egl")

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """`dimwam ARGS...` in a fresh interpreter (`python -m stages`), from the repository root."""
    return subprocess.run([sys.executable, "-m", "stages", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})


def assert_user_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """The CLI's bad-input contract: non-zero exit, no traceback, and the last line on stderr
    is the only one starting with `error:`; it contains every needle. Returns that line."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert proc.returncode != 0, f"exit 0 for a bad input; stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert len(errors) == 1 and lines[-1] == errors[0], f"want one final `error:` line, stderr:\n{proc.stderr}"
    for needle in needles:
        assert needle in errors[0], f"{needle!r} not in {errors[0]!r}"
    return errors[0]


@pytest.fixture(scope="session")
def cli():
    return run_cli


@pytest.fixture(scope="session")
def user_error():
    return assert_user_error


@pytest.fixture(scope="session")
def collected(tmp_path_factory) -> Path:
    """OUT of `dimwam collect --task all -n 1 --workers 2` with the default cameras and image size.
    Read-only for tests: copy it (`collected_copy`) to change anything."""
    out = tmp_path_factory.mktemp("collected") / "out"
    proc = run_cli("collect", "--task", "all", "-n", 1, "--out", out, "--workers", 2, timeout=1800)  # 9 tasks on a loaded 2-core machine took > 900 s
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.fixture
def collected_copy(collected, tmp_path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(collected, dst)
    return dst


@pytest.fixture(scope="module")
def one_thread():
    """Tiny tensors: torch threads only add contention on the shared 2-core machine."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
