"""`pf eval sweep` (GBND top_k x max_dist vs ParticleFormer) and `pf eval all` (the full rebuild)."""

import json
import subprocess
import sys

import pytest
import torch

from services.worldmodel import toy
from services.worldmodel.data import load_split
from services.worldmodel.evaluation.sweep import SweepConfig, profile_train_step, run_sweep
from services.worldmodel.gbnd import GBND, GBNDConfig


def test_sweep_trains_every_grid_point_and_reports_error_time_and_memory(tmp_path):
    torch.set_num_threads(1)
    data = toy.write_dataset(tmp_path / "toy", episodes=10, frames=8, mode="push", per_side=3, tool_points=6)
    cfg = SweepConfig(top_k=(2, 8), max_dist=(0.03, 0.3), eval_k=2, profile_steps=2,
                      train={"epochs": 1, "steps_per_epoch": 2, "batch_size": 4, "k": 2, "warmup_steps": 1,
                             "val_windows": 8},
                      gbnd_net={"d_effect": 16, "d_hidden": 16, "n_prop": 2}, pf_net={"d_model": 16, "n_heads": 2})
    result = run_sweep(data, tmp_path / "sweep", cfg, progress=False)
    rows = result["rows"]
    assert [(r["top_k"], r["max_dist"]) for r in rows] == [(2, 0.03), (2, 0.3), (8, 0.03), (8, 0.3), (None, None)]
    for r in rows:
        assert r["config"].get("top_k", r["top_k"]) == r["top_k"]
        assert r["metrics"]["windows"] > 0 and r["profile"]["step_ms"] > 0 and r["profile"]["saved_mb"] > 0
    gb = {(r["top_k"], r["max_dist"]): r["profile"] for r in rows[:4]}
    for key, p in gb.items():
        assert 0 < p["edges_per_receiver"] <= key[0]
    # A wider radius or a larger top_k gives more edges, and more edges need more autograd memory.
    assert gb[(2, 0.3)]["edges_per_receiver"] >= gb[(2, 0.03)]["edges_per_receiver"]
    assert gb[(8, 0.3)]["edges_per_receiver"] > gb[(2, 0.3)]["edges_per_receiver"]
    assert gb[(8, 0.3)]["saved_mb"] > gb[(2, 0.3)]["saved_mb"]
    table = (tmp_path / "sweep" / "sweep.md").read_text()
    assert table.count("| GBND top_k=") == 4 and "| ParticleFormer |" in table
    assert (tmp_path / "sweep" / "sweep.png").stat().st_size > 0
    saved = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert saved["rows"][0]["metrics"] == rows[0]["metrics"]


def test_saved_memory_grows_with_top_k_at_fixed_scene(tmp_path):
    torch.set_num_threads(1)
    data = toy.write_dataset(tmp_path / "toy", episodes=4, frames=6, mode="push", per_side=4, tool_points=8)
    w = load_split(data, "train", 2)
    mem = []
    for k in (5, 10, 15):
        torch.manual_seed(0)
        net = GBND(GBNDConfig(materials=(1,), d_effect=16, d_hidden=16, top_k=k, max_dist=1.0))
        net.norm.set(**w.normalization())
        mem.append(profile_train_step(net, w, batch_size=2, alpha=0.5, temperature=0.01, steps=1)["saved_mb"])
    assert mem[0] < mem[1] < mem[2]


@pytest.mark.slow
def test_pf_eval_all_regenerates_trains_evaluates_and_reuses_finished_models(tmp_path):
    argv = [sys.executable, "-m", "services.cli", "eval", "all", "--out", str(tmp_path / "res"), "--data-dir",
            str(tmp_path / "data"), "--models-dir", str(tmp_path / "models"), "--tasks", "box_pushing", "--kinds",
            "gbnd", "particleformer", "--episodes", "3", "--frames", "8", "--k", "2",
            "--seeds", "1",  # two training steps learn nothing: the plateau rule (test_plateau.py) is off here
            "--train-args", "--epochs",
            "1", "--steps-per-epoch", "2", "--batch-size", "2", "--k", "2", "--threads", "1"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| MSE (m²) ↓ |" in proc.stdout and "box_pushing" in proc.stdout
    record = json.loads((tmp_path / "res" / "all.json").read_text())
    cmds = [c["command"].split()[1] for c in record["commands"]]
    assert cmds == ["datagen", "data", "train", "train", "eval", "eval"]
    card = json.loads((tmp_path / "models" / "box_pushing" / "gbnd" / "card.json").read_text())
    assert card["data_manifest_sha256"] == card["trained_on_manifest_sha256"] == record["tasks"]["box_pushing"][
        "manifest_sha256"]
    assert card["datagen_command"] == f"pf datagen --task box_pushing --episodes 3 --frames 8 --seed 0 --out {tmp_path / 'data' / 'box_pushing'}"
    assert card["command"].startswith(card["datagen_command"] + " && pf train --task box_pushing")
    assert " --preset cpu-small " in card["command"]  # the pipeline's own schedule, not pf train's default
    assert card["test_metrics"]["windows"] > 0
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((tmp_path / "res" / "all.json").read_text())
    assert [c["command"].split()[1] for c in again["commands"]] == ["datagen", "data", "eval", "eval"]


def test_a_model_stopped_by_its_time_budget_counts_as_unfinished_until_continued(tmp_path):
    from services.worldmodel import toy
    from services.worldmodel.evaluation.pipeline import _unfinished
    from services.worldmodel.train import TrainConfig, train

    data = toy.write_dataset(tmp_path / "toy", episodes=4, frames=6, mode="push", per_side=3, tool_points=4)
    cfg = dict(kind="particleformer", epochs=3, steps_per_epoch=2, batch_size=2, k=2, val_windows=4, threads=1,
               net={"d_model": 16, "n_heads": 2})
    out = tmp_path / "m"
    train(data, out, TrainConfig(**cfg, max_minutes=1e-6), progress=False)  # stops after its first epoch
    assert (out / "model.pt").exists() and _unfinished(out)
    train(data, out, TrainConfig(**cfg), progress=False)  # the same schedule, no budget: continues to the end
    assert not _unfinished(out)
    assert not _unfinished(tmp_path / "nothing-here")
