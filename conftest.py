"""pytest's set-up for the tests and the doctests."""

import os
import sys

import pytest

# The pixel envs render offscreen: on a Linux machine without a display, EGL unless the
# caller chose a backend (MuJoCo refuses "egl" elsewhere). Set before anything imports
# MuJoCo, which reads it once.
if sys.platform.startswith("linux") and "DISPLAY" not in os.environ:
    os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _scheduling_kept():
    """Fails a test that leaves the test process's thread at another scheduling policy (and
    puts it back): a real-time thread spinning on a core starves every process there, so
    the suite, and any run beside it, hangs (SVT-AV1 opened as root does this; see
    ``autospeed_rl.data.video``)."""
    if not hasattr(os, "sched_getscheduler"):
        yield
        return
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    yield
    after = os.sched_getscheduler(0), os.sched_getparam(0)
    if after != before:
        os.sched_setscheduler(0, *before)
        pytest.fail(f"the test left the process at scheduling {after}, not {before}.")
