"""`pf calibrate` as real processes: the simulator renders the ChArUco board on its tool, the arm
moves (and turns) through the robot bridge, and the camera pose comes back within 5 mm and 1 degree
of the simulator's."""

from __future__ import annotations

import re
import subprocess

from services.perception import handeye as he
from services.perception.sources import load_extrinsics
from services.sim.render import camera_pose
from tests.conftest import REPO, pf_command


def test_calibrate_recovers_the_simulated_camera(tmp_path):
    out = tmp_path / "extrinsics.yaml"
    proc = subprocess.run(pf_command("calibrate", "--out", str(out), "--views", "8", "--credentials",
                                     str(tmp_path / "creds")),
                          cwd=REPO, capture_output=True, text=True, timeout=500)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert len(re.findall(r"view +\d+: \d+ corners", proc.stdout)) >= 6, proc.stdout
    mm, deg = he.pose_error(load_extrinsics(out), camera_pose(0))
    assert mm < 5.0 and deg < 1.0, (mm, deg, proc.stdout)
    reported = re.search(r"against the true camera pose: ([\d.]+) mm, ([\d.]+) deg", proc.stdout)
    assert reported and abs(float(reported.group(1)) - mm) < 0.01, proc.stdout
    assert "residual median" in proc.stdout
