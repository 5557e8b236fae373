"""`pf train` as a real subprocess: trains, writes its outputs, resumes after SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.worldmodel import toy

REPO = Path(__file__).resolve().parents[2]


def _cmd(data, out, *extra):
    return [sys.executable, "-m", "services.cli", "train", "--task", toy.TASK, "--data", str(data), "--out", str(out),
            "--model", "particleformer-cd", "--epochs", "3", "--steps-per-epoch", "4", "--batch-size", "4", "--k", "2",
            "--d-model", "16", "--n-heads", "2", "--threads", "1", "--no-progress", *extra]


def _env():
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def test_pf_train_resumes_after_being_killed(tmp_path):
    data = toy.write_dataset(tmp_path / "data", episodes=5, frames=8, per_side=3, tool_points=4)
    out = tmp_path / "out"
    # A slow first run (many steps per epoch) that we kill once its first epoch is checkpointed.
    slow = _cmd(data, out)
    slow[slow.index("--steps-per-epoch") + 1] = "15"
    proc = subprocess.Popen(slow, cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 90
        while not (out / "last.pt").exists():
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline, "no checkpoint within 90 s"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (out / "model.pt").exists()
    done_epochs = len((out / "log.jsonl").read_text().splitlines())
    assert done_epochs >= 1
    # Same command again, with the same schedule: resumes instead of starting over.
    run = subprocess.run(slow, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"resuming particleformer-cd from epoch {done_epochs}" in run.stderr
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in log] == [1, 2, 3]
    assert (out / "model.pt").stat().st_size > 0 and (out / "loss.png").stat().st_size > 0
    assert "val CD" in run.stdout


def test_pf_train_reports_bad_input_clearly(tmp_path):
    data = toy.write_dataset(tmp_path / "data", episodes=3, frames=6, per_side=2, tool_points=3)
    cmd = _cmd(data, tmp_path / "out")
    cmd[cmd.index("--task") + 1] = "rope"
    run = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "holds task 'toy_box', not 'rope'" in run.stderr


def test_pf_train_help():
    run = subprocess.run([sys.executable, "-m", "services.cli", "train", "--help"], cwd=REPO, env=_env(),
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and "--preset" in run.stdout and "particleformer-cd" in run.stdout


def test_pf_train_net_flags_reach_the_checkpoint(tmp_path):
    from services.worldmodel.checkpoint import read_checkpoint

    data = toy.write_dataset(tmp_path / "data", episodes=3, frames=6, per_side=2, tool_points=3)
    cmd = _cmd(data, tmp_path / "gbnd", "--epochs", "1", "--steps-per-epoch", "2", "--net", "top_k=3",
               "--net", "max_dist=0.5")
    cmd[cmd.index("--model") + 1] = "gbnd"
    run = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    config = read_checkpoint(tmp_path / "gbnd" / "model.pt")["config"]
    assert config["top_k"] == 3 and config["max_dist"] == 0.5


def test_pf_train_refuses_an_unknown_net_setting(tmp_path):
    data = toy.write_dataset(tmp_path / "data", episodes=3, frames=6, per_side=2, tool_points=3)
    run = subprocess.run(_cmd(data, tmp_path / "out", "--net", "top_k=3"), cwd=REPO, env=_env(),
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--net top_k: not a setting of particleformer" in run.stderr
    assert not (tmp_path / "out" / "model.pt").exists()


def test_eval_all_episodes_default_per_task():
    from services.worldmodel.evaluation.pipeline import DEFAULT_EPISODES, episodes_for

    assert episodes_for("box_pushing", None) == 300
    assert episodes_for("rope", None) == DEFAULT_EPISODES == 100
    assert episodes_for("box_pushing", 7) == episodes_for("rope", 7) == 7
