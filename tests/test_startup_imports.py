"""What each process of `pf up` imports before it serves (issue 43, the system's footprint).

Every service is its own process, so a heavy package imported where it is not used costs its
resident memory and its import time at every start, on cores the other services share. Each
check runs in a fresh interpreter: a service's module imported, then the heavy packages it
pulled in compared with the ones its main path uses.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO

#: packages that weigh tens to hundreds of MB each once imported (``matplotlib.figure``: pyplot
#: executed, not only registered for later)
HEAVY = ("torch", "open3d", "mujoco", "h5py", "matplotlib.figure", "fastapi", "cv2")

#: the heavy packages each process's start-up uses: the simulator MuJoCo; perception OpenCV
#: (open3d on its first frame, not before); the robot bridge torch, for pytorch-kinematics
#: (without its MJCF loader's MuJoCo or pyplot); the planner torch and its API; the world model
#: torch; the launcher and the router (`pf bus router`, in services.common.cli) none
STARTUP = {
    "services.sim.service": {"mujoco"},
    "services.perception.service": {"cv2"},
    "services.robot_bridge.service": {"torch"},
    "services.planner.service": {"torch", "fastapi"},
    "services.worldmodel.service": {"torch"},
    "services.launcher.up": set(),
    "services.common.cli": set(),
}

COMMANDS = ("sim", "perception", "robot-bridge", "planner", "worldmodel", "up")


def heavy_after(code: str) -> set[str]:
    """The HEAVY packages in ``sys.modules`` after running ``code`` in a fresh interpreter."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return set(json.loads(out.stdout.splitlines()[-1]))


@pytest.mark.parametrize("module", sorted(STARTUP))
def test_a_service_imports_only_what_its_start_up_uses(module):
    assert heavy_after(f"import {module}") == STARTUP[module]


@pytest.mark.parametrize("command", COMMANDS)
def test_help_imports_nothing_heavy(command):
    code = ("from services.cli import main\ntry:\n    main([%r, '--help'])\nexcept SystemExit:\n    pass" % command)
    assert heavy_after(code) == set()


def test_pyplot_stays_unexecuted_in_the_bridge_until_used():
    code = ("import sys, services.robot_bridge.kinematics as k\n"
            "before = 'matplotlib.figure' in sys.modules\n"
            "k.pk.ik.plt.figure\n"  # the first use executes it
            "assert not before and 'matplotlib.figure' in sys.modules, before\n"
            "import pytorch_kinematics.mjcf")  # still importable on request (MuJoCo then comes)
    assert heavy_after(code) >= {"torch", "mujoco", "matplotlib.figure"}
