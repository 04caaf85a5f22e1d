"""pytest's set-up for the tests and the doctests."""

import os
import sys

import pytest

# The pixel envs render offscreen: on a Linux machine without a display, EGL unless the
# caller chose a backend (MuJoCo refuses "egl" elsewhere). Set before anything imports
# MuJoCo, which reads it once.
if sys.platform.startswith("linux") and "DISPLAY" not in os.environ:
    os.environ.setdefault("MUJOCO_GL", "egl")

# Under pytest-xdist (`make test` runs a worker per core) each worker is one core's process:
# torch's and OpenMP's thread pools, theirs and those of the recipes they launch, would
# otherwise each take every core and the workers contend for them.
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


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


def pytest_collection_modifyitems(items):
    """The slow end-to-end tests first (in their order, then the rest in theirs): under
    pytest-xdist a long test dealt out last would run alone while the other workers idle."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
