"""pytest's set-up for the tests and the doctests."""

import os

# The pixel envs render offscreen: EGL unless the caller chose a backend. Set before anything
# imports MuJoCo, which reads it once.
os.environ.setdefault("MUJOCO_GL", "egl")
