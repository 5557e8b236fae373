"""bench/gpu.sh, the prepared GPU run (issue 43), end to end at CI size on the CPU: every part runs
and prints its figure."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.conftest import REPO


@pytest.mark.slow
def test_the_gpu_script_runs_end_to_end_on_the_cpu(tmp_path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHON": sys.executable, "MUJOCO_GL": "egl"}
    run = subprocess.run(["bash", "bench/gpu.sh", "--ci", "--device", "cpu", "--out", str(tmp_path)], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=900)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-3000:]
    assert re.search(r"^training: \d+\.\d windows/s \(cpu-small preset, batch 4", out, re.M), out[-3000:]
    assert re.search(r"^planner: \d+\.\d+ s a step at 16x3x50, \d+\.\d+ x the previous path$", out, re.M), out[-3000:]
    assert re.search(r"^\| particleformer-cpu \| random-100 \| (yes|no) \|", out, re.M), out[-3000:]
    assert (tmp_path / "train" / "log.jsonl").is_file()


def test_the_gpu_script_refuses_a_device_torch_does_not_see(tmp_path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHON": sys.executable, "CUDA_VISIBLE_DEVICES": ""}
    run = subprocess.run(["bash", "bench/gpu.sh", "--ci", "--device", "cuda", "--out", str(tmp_path)], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode != 0 and "torch sees no CUDA device" in run.stderr
    assert not (tmp_path / "data").exists()  # nothing started
