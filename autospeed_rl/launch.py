"""A recipe run as its own process, as from a shell, without paying for its imports each time.

``python recipes/train.py ...`` spends seconds importing torch, torchrl and this library
before it does anything, and ``compare.py`` and ``frontier.py`` launch it once per method and
sweep point (a finished run, reused, is then nearly all imports). :func:`run_script` forks
each run from a server process that imported those once (multiprocessing's ``forkserver``:
it never ran a thread, a GL context or a torch op, so forking it is safe) and runs the
script there as Python would: ``__main__``, ``sys.argv``, ``sys.path[0]`` its folder, the
working directory and environment given, standard output and error the caller's (or the
files given: file descriptors 1 and 2, so the processes it launches write there too), the
exit status that ``SystemExit`` or an exception gives, and the ``atexit`` handlers run at
the end. It is still a process of its own: its locks, pools and memory go with it.

The server imports those of :data:`PRELOAD` that the caller has imported when it first
launches (so a Meta-World run's server does not import ALOHA), with the caller's
environment then: what the imports read once (``MUJOCO_GL``, ``MPLBACKEND``,
``OMP_NUM_THREADS``, ``PYTHONPATH`` into ``sys.path``) is the caller's at its first launch,
whatever ``env`` a later launch passes. A launch interrupted in the caller (Ctrl-C) kills
its run, as ``subprocess.run`` does.
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing
import os
import runpy
import subprocess
import sys
from multiprocessing import reduction
from pathlib import Path

__all__ = ["PRELOAD", "forkserver", "main_script_hidden", "run_script"]

#: What the server imports, of what the caller has imported: the slow imports of every recipe.
PRELOAD = (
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
    "autospeed_rl.envs.aloha",
)


def forkserver() -> multiprocessing.context.BaseContext:
    """multiprocessing's ``forkserver`` context, its server to import those of
    :data:`PRELOAD` that this process has imported (read when the server starts: at the
    first process started from it, here or by a pool of this context). Its processes start
    with this process's environment variables as they were then (:func:`run_script` passes
    the current ones)."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([name for name in PRELOAD if name in sys.modules])
    return context


class _PassedFd:
    """A file descriptor of the caller's, duplicated into the forked process (as
    multiprocessing passes a pipe's: over the server's socket, while the process starts)."""

    def __init__(self, fd: int):
        self.fd = fd

    def __reduce__(self):
        return _received_fd, (reduction.DupFd(self.fd),)


def _received_fd(duplicate) -> int:
    return duplicate.detach()


def _run(script: str, args: list[str], cwd: str, env: dict, stdout: int, stderr: int) -> None:
    for fd, received in ((1, stdout), (2, stderr)):
        os.dup2(received, fd)
        os.close(received)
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


@contextlib.contextmanager
def main_script_hidden():
    """Hides the main script's path from the processes started meanwhile.

    A spawned process (or a forkserver) runs the parent's main script again before its task
    unless the script guards its body with ``if __name__ == "__main__"``; the recipes are
    scripts without one (read top to bottom), and a worker needs only its own modules.
    """
    main = sys.modules["__main__"]
    path = main.__dict__.pop("__file__", None)
    try:
        yield
    finally:
        if path is not None:
            main.__file__ = path


def run_script(
    script: str | Path,
    *args: str,
    cwd: str | Path | None = None,
    env: dict | None = None,
    stdout: int | None = None,
    stderr: int | None = None,
    timeout: float | None = None,
    check: bool = False,
) -> subprocess.CompletedProcess:
    """``python script *args``, run in ``cwd`` (default: this process's) with ``env``
    (default: this process's), writing to the file descriptors ``stdout`` and ``stderr``
    (default: this process's own), as ``subprocess.run(...)`` returns it (``stdout`` and
    ``stderr`` not captured: None).

    Raises:
        subprocess.CalledProcessError: ``check`` and the script exited with another status
            than 0.
        subprocess.TimeoutExpired: the run took more than ``timeout`` seconds (it is killed).
    """
    command = [sys.executable, str(script), *map(str, args)]
    for stream in (sys.stdout, sys.stderr):  # what this process printed comes first
        if stream is not None:
            stream.flush()
    process = forkserver().Process(
        target=_run,
        args=(
            str(script), command[2:], str(Path.cwd() if cwd is None else cwd),
            dict(os.environ if env is None else env),
            _PassedFd(1 if stdout is None else stdout), _PassedFd(2 if stderr is None else stderr),
        ),
    )  # fmt: skip
    with main_script_hidden():
        process.start()
    try:
        process.join(timeout)
        timed_out = process.exitcode is None
    finally:  # past its timeout, or its caller interrupted: the run goes with it
        if process.exitcode is None:
            process.kill()
            process.join()
    if timed_out:
        raise subprocess.TimeoutExpired(command, timeout)
    returncode = process.exitcode  # -N: killed by signal N, as subprocess says it
    if check and returncode != 0:
        raise subprocess.CalledProcessError(returncode, command)
    return subprocess.CompletedProcess(command, returncode)
