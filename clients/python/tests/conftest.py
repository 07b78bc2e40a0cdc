"""MuJoCo renders headless through EGL in the tests (set before anything imports mujoco)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
