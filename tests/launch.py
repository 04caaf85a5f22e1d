"""The end-to-end tests' way to run a recipe: :func:`autospeed_rl.launch.run_script` with
its output captured, as ``subprocess.run(..., capture_output=True, text=True)`` gives it.

The server that the runs fork from imports, at the first run, every module of
:data:`~autospeed_rl.launch.PRELOAD` (imported here first), so that no test's run pays for
them; what those imports read once is the test process's at the first run.
"""

from __future__ import annotations

import importlib
import subprocess
import tempfile
from pathlib import Path

from autospeed_rl import launch

__all__ = ["run_script"]

ROOT = Path(__file__).resolve().parents[1]


def run_script(
    script: str | Path, *args: str, cwd: str | Path = ROOT, timeout: float = 900, env=None
) -> subprocess.CompletedProcess:
    """``python script *args``, run in ``cwd`` with ``env`` (default: this process's), as
    ``subprocess.run(..., capture_output=True, text=True)`` returns it.

    Raises:
        subprocess.TimeoutExpired: the run took more than ``timeout`` seconds (it is killed).
    """
    for name in launch.PRELOAD:  # none imports a simulator: the envs import theirs when made
        importlib.import_module(name)
    with tempfile.TemporaryDirectory() as folder:
        out, err = Path(folder, "stdout"), Path(folder, "stderr")
        with out.open("w") as stdout, err.open("w") as stderr:
            done = launch.run_script(
                script, *args, cwd=cwd, env=env, stdout=stdout.fileno(),
                stderr=stderr.fileno(), timeout=timeout,
            )  # fmt: skip
        return subprocess.CompletedProcess(
            done.args, done.returncode, out.read_text(), err.read_text()
        )
