"""`pf collect` as real processes: its own system (sim rendering, perception, the robot bridge), the
policy through the bridge, episodes that pass `pf data check`, and a resume after an interruption
that keeps what was written."""

from __future__ import annotations

import json
import signal
import subprocess

import numpy as np

from services.sim.dataset import episode_paths, load_manifest, read_episode, verify_dataset
from tests.conftest import REPO, pf_command, wait_until


def collect(out, episodes: int, creds, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(pf_command("collect", "--task", "box_pushing", "--episodes", str(episodes), "--frames", "6",
                                       "--out", str(out), "--credentials", str(creds), "--no-progress", *extra),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_collect_writes_checked_episodes_of_the_policy_through_the_bridge(tmp_path):
    out = tmp_path / "data"
    proc = collect(out, 2, tmp_path / "creds")
    text, _ = proc.communicate(timeout=400)
    assert proc.returncode == 0, text[-3000:]
    assert "2 of 2 episodes" in text and "; 0 steps refused by the bridge" in text
    assert verify_dataset(out) == []
    man = load_manifest(out)
    assert man["generator_version"] == "pf-collect-1" and man["settings"]["source"] == "pf collect"
    for path in episode_paths(out):
        ep = read_episode(path, render=False)
        assert ep.perceived is not None and ep.perceived.valid.all() and ep.perceived.points.shape[0] == 6
        moved = np.linalg.norm(ep.points[-1].mean(0) - ep.points[0].mean(0))
        assert moved > 0.01, moved  # the pushes reached the box
        assert np.linalg.norm(ep.actions, axis=1).max() > 0.005  # the policy's motion went out
        assert np.abs(np.diff(ep.tool_points.mean(1), axis=0) - ep.actions).max() < 1e-3  # and was applied
        # perception saw the box where it was (its surface: the visible side is nearer the camera)
        offset = np.linalg.norm(ep.perceived.points.mean(1) - ep.points.mean(1), axis=1)
        assert offset.max() < 0.02, offset


def test_an_interrupted_collect_keeps_its_episodes_and_resumes(tmp_path):
    out, creds = tmp_path / "data", tmp_path / "creds"
    proc = collect(out, 4, creds)

    def one_written() -> bool:
        man = out / "manifest.json"
        return proc.poll() is not None or (man.exists() and len(json.loads(man.read_text())["episodes"]) >= 1)

    assert wait_until(one_written, 300)
    proc.send_signal(signal.SIGINT)
    text, _ = proc.communicate(timeout=60)
    first = {e["file"]: e["sha256"] for e in load_manifest(out)["episodes"]}
    assert 1 <= len(first) < 4, text[-2000:]
    assert verify_dataset(out) == []  # what was written is whole
    proc = collect(out, 4, creds)
    text, _ = proc.communicate(timeout=500)
    assert proc.returncode == 0 and "4 of 4 episodes" in text, text[-3000:]
    after = {e["file"]: e["sha256"] for e in load_manifest(out)["episodes"]}
    assert len(after) == 4 and all(after[f] == sha for f, sha in first.items())  # kept, not redone
    assert verify_dataset(out) == []
