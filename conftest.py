"""pytest's set-up for the tests and the doctests."""

import os
import sys

# The pixel envs render offscreen: on a Linux machine without a display, EGL unless the
# caller chose a backend (MuJoCo refuses "egl" elsewhere). Set before anything imports
# MuJoCo, which reads it once.
if sys.platform.startswith("linux") and "DISPLAY" not in os.environ:
    os.environ.setdefault("MUJOCO_GL", "egl")
