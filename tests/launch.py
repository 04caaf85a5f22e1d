"""A script run as its own process, as from a shell, without paying for its imports each time.

``python recipes/train.py ...`` spends seconds importing torch, torchrl and the simulators
before it does anything, and the end-to-end tests launch the recipes dozens of times.
:func:`run_script` forks each run from a server process that imported those once
(multiprocessing's ``forkserver``, which never ran a thread, a GL context or a torch op, so
forking it is safe) and runs the script there as Python would: ``__main__``, ``sys.argv``,
``sys.path[0]`` its folder, the working directory and environment given, its stdout and stderr
(file descriptors 1 and 2, so the processes it launches print there too) captured, the exit
status that ``SystemExit`` or an exception gives, and the ``atexit`` handlers run at the end.
It is still a process of its own: its locks, pools and memory go with it. Only what the
imports read once (``MUJOCO_GL``) is the test process's, at the first run.
"""

from __future__ import annotations

import atexit
import multiprocessing
import os
import runpy
import subprocess
import sys
import tempfile
from pathlib import Path

from autospeed_rl.eval import _main_script_hidden

__all__ = ["run_script"]

ROOT = Path(__file__).resolve().parents[1]
_PRELOAD = [
    "torch",
    "tensordict",
    "torchrl.envs",
    "torchrl.data",
    "torchrl.objectives",
    "torchrl.record.loggers",
    "omegaconf",
    "matplotlib.pyplot",
    "autospeed_rl.eval",
    "autospeed_rl.makers",
    "autospeed_rl.report",
    "autospeed_rl.frontier",
    "autospeed_rl.envs.metaworld",
]
_context = multiprocessing.get_context("forkserver")
_context.set_forkserver_preload(_PRELOAD)


def _run(script: str, args: list[str], cwd: str, env: dict, stdout: str, stderr: str) -> None:
    for fd, path in ((1, stdout), (2, stderr)):
        file = os.open(path, os.O_WRONLY)
        os.dup2(file, fd)
        os.close(file)
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    sys.argv = [script, *args]
    sys.path[0] = str(Path(script).parent)
    try:
        runpy.run_path(script, run_name="__main__")
    finally:  # a process's exit runs them (multiprocessing's children skip them)
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()


def run_script(
    script: str | Path, *args: str, cwd: str | Path = ROOT, timeout: float = 900, env=None
) -> subprocess.CompletedProcess:
    """``python script *args``, run in ``cwd`` with ``env`` (default: this process's), as
    ``subprocess.run(..., capture_output=True, text=True)`` returns it.

    Raises:
        subprocess.TimeoutExpired: the run took more than ``timeout`` seconds (it is killed).
    """
    args = [str(arg) for arg in args]
    with tempfile.TemporaryDirectory() as folder:
        out, err = Path(folder, "stdout"), Path(folder, "stderr")
        out.touch()
        err.touch()
        environment = dict(os.environ if env is None else env)
        process = _context.Process(
            target=_run, args=(str(script), args, str(cwd), environment, str(out), str(err))
        )
        with _main_script_hidden():  # the test's own script is not the child's to run
            process.start()
        process.join(timeout)
        if process.exitcode is None:
            process.kill()
            process.join()
            raise subprocess.TimeoutExpired([sys.executable, str(script), *args], timeout)
        return subprocess.CompletedProcess(
            [sys.executable, str(script), *args],
            process.exitcode,
            out.read_text(),
            err.read_text(),
        )
