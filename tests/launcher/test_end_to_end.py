"""End to end: `pf demo` runs the whole system as real processes (router, sim, [perception],
world model, planner, robot bridge) on loopback Zenoh and pushes the box to an unseen goal
pose with the shipped ParticleFormer checkpoint. CI-sized: a 4 cm push straight ahead."""

from __future__ import annotations

import json
import subprocess

import pytest

from services.launcher.system import shipped_checkpoint
from tests.conftest import REPO, free_port, pf_command

CHECKPOINT = shipped_checkpoint("box_pushing", "particleformer")
# Opt-in (`make test-e2e`): they pass here, but a clean CI run once ended a 4 cm push with the box
# turned 32 deg (the CPU-scale model predicts almost no rotation); the closed-loop success rate is
# measured by bench/closed_loop.py instead of being gated on one episode.
pytestmark = [pytest.mark.e2e,
              pytest.mark.skipif(not CHECKPOINT.exists(), reason=f"no shipped checkpoint at {CHECKPOINT}")]


def run_demo(tmp_path, *extra: str) -> tuple[dict, str]:
    out = tmp_path / "report"
    cmd = pf_command("demo", "--goal", "short", "--budget", "150", "--out", str(out),
                     "--api-port", str(free_port()), *extra)
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=420)
    log = proc.stdout + proc.stderr
    assert (out / "result.json").exists(), log
    result = json.loads((out / "result.json").read_text())
    assert (out / "report.png").stat().st_size > 10_000
    return result, log


def test_demo_reaches_the_goal_on_ground_truth_particles(tmp_path):
    result, log = run_demo(tmp_path, "--truth-particles")
    assert result["reached"], log[-3000:]
    assert result["final_position_error_m"] <= 0.02 and result["final_yaw_error_deg"] <= 10
    assert result["steps"] >= 1 and not result["perception"]
    assert "step " in log and "distance to goal" in log and "planner status at http://127.0.0.1:" in log


def test_demo_reaches_the_goal_with_perception_on(tmp_path):
    result, log = run_demo(tmp_path)
    assert result["perception"]
    assert result["reached"], log[-3000:]
    assert result["final_position_error_m"] <= 0.02


def test_demo_sweeps_on_rope_sweeping_and_writes_its_report(tmp_path):
    if not shipped_checkpoint("rope_sweeping", "particleformer").exists():
        pytest.skip("no shipped rope_sweeping checkpoint")
    out = tmp_path / "report"
    cmd = pf_command("demo", "--task", "rope_sweeping", "--truth-particles", "--budget", "150", "--out", str(out),
                     "--api-port", str(free_port()))
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=420)
    log = proc.stdout + proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert (out / "report.png").stat().st_size > 10_000
    assert result["goal"].startswith("sweep") and len(result["goal_centroid"]) == 2
    assert result["final_centroid_error_m"] > 0 and result["final_chamfer_m"] > 0 and result["steps"] >= 1
    assert proc.returncode == (0 if result["reached"] else 1), log[-3000:]
    assert "grains' centroid" in log
