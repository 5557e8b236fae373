"""Simulated world: MuJoCo scenes per task, interaction policies, dataset writer, sim service."""

import os

# MuJoCo picks its OpenGL backend when it is first imported; without a display the default (GLFW)
# cannot render, so headless machines get EGL unless the user chose otherwise.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
