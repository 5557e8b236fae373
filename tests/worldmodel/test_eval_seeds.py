"""`pf eval seeds`: runs grouped by recipe, mean and spread over seeds, comparisons, on real `pf eval` output."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from services.worldmodel import checkpoint as ckpt_io
from services.worldmodel import toy
from services.worldmodel.data import load_split
from services.worldmodel.evaluation.seeds import group_runs, locate, run_seeds
from services.worldmodel.evaluation.table import combine_by_task, load_results
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig

TASK = "toy_box"
K = 2


def _checkpoint(folder, data, kind, seed, lr=1e-3, threads=1):
    """An untrained ParticleFormer with a random output layer (drawn from ``seed``), saved with a train_config."""
    torch.manual_seed(100 * seed + int(lr * 1e4) + len(kind))
    net = ParticleFormer(ParticleFormerConfig(materials=(1,), d_model=16, n_heads=2))
    net.norm.set(**load_split(data, "train", 1).normalization())
    torch.nn.init.normal_(net.f_pred[-1].weight, std=0.3)
    train = {"kind": kind, "alpha": 0.5 if kind == "particleformer" else 1.0, "lr": lr, "seed": seed,
             "threads": threads, "max_minutes": 10.0 * (seed + 1)}
    ck = ckpt_io.make_checkpoint(net, name=f"{kind}-{TASK}", kind=kind, arch="particleformer", task=TASK,
                                 dataset={"manifest_sha256": ckpt_io.manifest_sha256(data)}, train_config=train)
    return ckpt_io.save_checkpoint(folder / f"{kind}-lr{lr}" / f"seed{seed}" / "model.pt", ck)


def _pf_eval(data, checkpoints, out):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--task", TASK, "--data", str(data),
                           "--checkpoints", *map(str, checkpoints), "--out", str(out), "--k", str(K), "--no-progress",
                           "--no-figures"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """Three seeds of the hybrid model (seed-to-seed threads and time caps differ), two of the CD-only one and
    one hybrid run with another learning rate, scored by two `pf eval` runs that share one checkpoint."""
    root = tmp_path_factory.mktemp("seeds")
    data = toy.write_dataset(root / "data", episodes=10, frames=7, mode="push", per_side=3, tool_points=6, task=TASK)
    hybrid = [_checkpoint(root, data, "particleformer", s, threads=1 + s % 2) for s in (0, 1, 2)]
    cd = [_checkpoint(root, data, "particleformer-cd", s) for s in (0, 1)]
    other = _checkpoint(root, data, "particleformer", 0, lr=3e-3)
    first = _pf_eval(data, [hybrid[0], hybrid[1], cd[0]], root / "eval_a")
    second = _pf_eval(data, [hybrid[0], hybrid[2], cd[1], other], root / "eval_b")
    return root, data, hybrid, cd, other, [first, second]


def _metric(folders, checkpoint, summary="rollout", metric="cd_hd"):
    for r in load_results(folders)[::-1]:  # the later run wins, as in the merged table
        for m in r["models"]:
            if m["checkpoint"] == str(checkpoint.resolve()):
                return m["metrics"][summary][metric]
    raise KeyError(checkpoint)


def test_pf_eval_seeds_groups_by_recipe_and_reports_mean_sd_and_the_difference(scored):
    root, _, hybrid, cd, other, folders = scored
    out = root / "report"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "seeds", "--results", *map(str, folders),
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (out / "seeds.png").stat().st_size > 5000
    report = json.loads((out / "seeds.json").read_text())["tasks"][TASK]
    groups = {g["label"]: g for g in report["groups"]}
    # Seed, threads and time cap do not split a recipe; the learning rate does, and the labels say so.
    assert sorted(groups) == ["ParticleFormer (lr=0.001)", "ParticleFormer (lr=0.003)",
                              "ParticleFormer w/o Hybrid (CD only)"]
    h, c = groups["ParticleFormer (lr=0.001)"], groups["ParticleFormer w/o Hybrid (CD only)"]
    assert [r["seed"] for r in h["runs"]] == [0, 1, 2]  # seed 0, scored twice, counted once
    assert [r["seed"] for r in c["runs"]] == [0, 1]
    assert [r["checkpoint"] for r in groups["ParticleFormer (lr=0.003)"]["runs"]] == [str(other.resolve())]

    hv = np.array([_metric(folders, p) for p in hybrid])
    cv = np.array([_metric(folders, p) for p in cd])
    assert len(set(hv.round(12))) == 3  # the seeds really differ, so the spread below is not trivially 0
    s = h["stats"]["rollout.cd_hd"]
    assert s["n"] == 3 and s["mean"] == pytest.approx(hv.mean()) and s["sd"] == pytest.approx(hv.std(ddof=1))
    assert s["min"] == pytest.approx(hv.min()) and s["max"] == pytest.approx(hv.max())
    assert h["stats"]["step1.cd_hd"]["mean"] == pytest.approx(
        np.mean([_metric(folders, p, "step1") for p in hybrid]))
    one = groups["ParticleFormer (lr=0.003)"]["stats"]["rollout.cd_hd"]
    assert one["n"] == 1 and one["sd"] is None

    comp = next(x for x in report["comparisons"] if x["a"] == "ParticleFormer (lr=0.001)" and x["b"] == c["label"])
    se = math.sqrt(hv.var(ddof=1) / 3 + cv.var(ddof=1) / 2)
    assert comp["diff"] == pytest.approx(cv.mean() - hv.mean())
    assert comp["se"] == pytest.approx(se) and comp["z"] == pytest.approx((cv.mean() - hv.mean()) / se)
    assert comp["ratio"] == pytest.approx(cv.mean() / hv.mean())
    single = next(x for x in report["comparisons"] if "lr=0.003" in x["b"] or "lr=0.003" in x["a"])
    assert single["se"] is None and single["ratio"] is not None  # one seed: a ratio, no standard error

    md = (out / "seeds.md").read_text()
    assert proc.stdout == md
    assert f"| ParticleFormer (lr=0.001) | 2 | {hv[2]:.4g} |" in md
    assert "**mean ± sd (n=3)**" in md and "**mean ± sd (n=2)**" in md
    assert "_nothing moves_" in md and 'below "nothing moves"' in md


def test_one_seed_twice_in_a_recipe_is_refused(scored, tmp_path):
    root, data, hybrid, *_ = scored
    twin = _checkpoint(tmp_path, data, "particleformer", 1, threads=4)  # seed 1 again, another run
    res = _pf_eval(data, [twin], tmp_path / "eval_twin")
    with pytest.raises(ValueError, match="same seed 1"):
        group_runs(combine_by_task(load_results([root / "eval_a", res])))
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "seeds", "--results", str(root / "eval_a"),
                           str(res), "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "same seed 1" in proc.stderr and not (tmp_path / "r" / "seeds.md").exists()


def test_results_without_train_config_read_it_from_the_checkpoint_even_moved(scored, tmp_path, monkeypatch):
    """Results of an older pf eval (no train_config), written in another checkout: the checkpoint is found
    under the working directory by its path's tail and the recipe read from it."""
    root, *_ , folders = scored
    res = json.loads((folders[0] / "results.json").read_text())
    for m in res["models"]:
        del m["train_config"]
        m["checkpoint"] = "/elsewhere/checkout/" + str(m["checkpoint"]).split(str(root) + "/", 1)[1]
    old = tmp_path / "old"
    old.mkdir()
    (old / "results.json").write_text(json.dumps(res))
    monkeypatch.chdir(root)
    assert locate(res["models"][0]["checkpoint"]) is not None
    report = run_seeds([old], tmp_path / "r", figures=False)["tasks"][TASK]
    assert {g["label"]: [r["seed"] for r in g["runs"]] for g in report["groups"]} == {
        "ParticleFormer": [0, 1], "ParticleFormer w/o Hybrid (CD only)": [0]}
    monkeypatch.chdir(tmp_path)  # now the checkpoints are nowhere to be found
    with pytest.raises(ValueError, match="no train_config and its checkpoint"):
        run_seeds([old], tmp_path / "r2", figures=False)


def test_results_of_one_task_on_different_test_windows_are_refused(scored, tmp_path):
    root, _, hybrid, *_ = scored
    other_data = toy.write_dataset(tmp_path / "d2", episodes=10, frames=7, mode="push", per_side=3, tool_points=6,
                                   task=TASK, seed=5)
    res = _pf_eval(other_data, [hybrid[1]], tmp_path / "eval_other")
    with pytest.raises(ValueError, match="scored different windows"):
        run_seeds([root / "eval_a", res], tmp_path / "r", figures=False)
