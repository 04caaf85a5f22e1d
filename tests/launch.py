"""The end-to-end tests' way to run a recipe: :func:`autospeed_rl.launch.run_script` with
its output captured, as ``subprocess.run(..., capture_output=True, text=True)`` gives it.

The server that the runs fork from imports, at the first run, every module of
:data:`~autospeed_rl.launch.PRELOAD` that is installed (imported here first), so that no
test's run pays for them; what those imports read once (``MUJOCO_GL``) is the test
process's at the first run.
"""

from __future__ import annotations

import importlib
import importlib.util
import subprocess
import tempfile
from pathlib import Path

from autospeed_rl import launch

__all__ = ["run_script"]

ROOT = Path(__file__).resolve().parents[1]
_SIMULATORS = {"autospeed_rl.envs.metaworld": "metaworld", "autospeed_rl.envs.aloha": "gym_aloha"}


def run_script(
    script: str | Path, *args: str, cwd: str | Path = ROOT, timeout: float = 900, env=None
) -> subprocess.CompletedProcess:
    """``python script *args``, run in ``cwd`` with ``env`` (default: this process's), as
    ``subprocess.run(..., capture_output=True, text=True)`` returns it.

    Raises:
        subprocess.TimeoutExpired: the run took more than ``timeout`` seconds (it is killed).
    """
    for name in launch.PRELOAD:  # a simulator's module where the simulator is installed
        if importlib.util.find_spec(_SIMULATORS.get(name, name).split(".")[0]) is not None:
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
