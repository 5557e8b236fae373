"""`pf eval` end to end on a tiny dataset; its numbers against the geometry functions; attention maps."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from services.common import geometry
from services.sim import dataset as ds
from services.worldmodel import checkpoint as ckpt_io
from services.worldmodel import toy
from services.worldmodel.data import load_split
from services.worldmodel.evaluation.attention import attention_map, token_order
from services.worldmodel.evaluation.metrics import window_starts
from services.worldmodel.evaluation.table import REFERENCE_LABEL, parse_table
from services.worldmodel.gbnd import GBND, GBNDConfig
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig

K = 3


def _checkpoints(folder, data, task):
    """Three untrained models with random (non-zero) output layers, saved as checkpoints."""
    norm = load_split(data, "train", 1).normalization()
    paths = []
    for i, (kind, net) in enumerate([
            ("particleformer", ParticleFormer(ParticleFormerConfig(materials=(1,), d_model=16, n_heads=2))),
            ("particleformer-cd", ParticleFormer(ParticleFormerConfig(materials=(1,), d_model=16, n_heads=2))),
            ("gbnd", GBND(GBNDConfig(materials=(1,), d_effect=16, d_hidden=16, top_k=6, max_dist=0.1)))]):
        torch.manual_seed(i)
        net.norm.set(**norm)
        last = net.predictor[-1] if kind == "gbnd" else net.f_pred[-1]
        torch.nn.init.normal_(last.weight, std=0.3)
        ck = ckpt_io.make_checkpoint(net, name=f"{kind}-{task}", kind=kind, arch=net.kind, task=task,
                                     dataset={"manifest_sha256": ckpt_io.manifest_sha256(data)})
        paths.append(ckpt_io.save_checkpoint(folder / f"{kind}.pt", ck))
    return paths


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    out = {}
    for task, mode in (("toy_box", "push"), ("toy_carry", "attached")):
        data = toy.write_dataset(root / task, episodes=12, frames=9, mode=mode, per_side=3, tool_points=6, task=task,
                                 seed=len(task))
        cks = _checkpoints(root / f"{task}_ckpt", data, task)
        res = root / f"{task}_res"
        proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--task", task, "--data", str(data),
                               "--checkpoints", *map(str, cks), "--out", str(res), "--k", str(K), "--no-progress",
                               *(["--no-figures"] if task == "toy_carry" else [])],
                              capture_output=True, text=True, timeout=240)
        assert proc.returncode == 0, proc.stderr
        out[task] = (data, cks, res, proc.stdout)
    return root, out


def _reference(data, ckpt, k):
    """Test-split errors recomputed straight from WorldModel.rollout and services.common.geometry."""
    wm = ckpt_io.load_world_model(ckpt)
    per_step = {key: [[] for _ in range(k)] for key in ("mse", "cd", "cd_hd")}
    for path in ds.episode_paths(data, "test"):
        ep = ds.read_episode(path)
        for t in range(ep.n_frames - k):
            pred = wm.rollout(ep.points[t][None], ep.material, ep.tool_points[t][None], ep.tool_arm,
                              ep.actions[t:t + k][None])[0]
            for s in range(k):
                a, b = pred[s][None], torch.from_numpy(ep.points[t + s + 1])[None]
                per_step["mse"][s].append(float(geometry.mse(a, b)))
                per_step["cd"][s].append(float(geometry.chamfer(a, b)))
                per_step["cd_hd"][s].append(float(geometry.chamfer(a, b) + geometry.hausdorff(a, b)))
    return {key: (np.mean(v[0]), np.mean(v)) for key, v in per_step.items()}


def test_pf_eval_writes_every_artefact_and_only_reads_the_test_split(evaluated):
    _, runs = evaluated
    data, cks, res, stdout = runs["toy_box"]
    for name in ("results.json", "table.md", "rollout_error.png", "overlay.png", "attention.png"):
        assert (res / name).stat().st_size > 0, name
    r = json.loads((res / "results.json").read_text())
    test_files = {p.name for p in ds.episode_paths(data, "test")}
    assert r["split"] == "test" and r["episodes"] == len(test_files) > 0
    assert r["figures"]["window"]["episode"] in test_files
    assert [m["kind"] for m in r["models"]] == ["particleformer", "particleformer-cd", "gbnd"]
    assert all(m["metrics"]["windows"] == len(test_files) * (9 - K) for m in r["models"])
    assert "| MSE (m²) ↓ | ParticleFormer |" in stdout
    share = np.array(r["figures"]["attention_block"]["share"])
    np.testing.assert_allclose(share.sum(1), 1.0, atol=1e-3)


def test_table_numbers_equal_the_metric_functions_on_the_same_data(evaluated):
    _, runs = evaluated
    data, cks, res, _ = runs["toy_box"]
    r = json.loads((res / "results.json").read_text())
    text = (res / "table.md").read_text()
    one_step, rollout = text.split("## k-step")
    cells_1, cells_k = parse_table(one_step), parse_table(rollout)
    labels = {"particleformer": "ParticleFormer", "particleformer-cd": "ParticleFormer w/o Hybrid (CD only)",
              "gbnd": "GBND"}
    for ck, m in zip(cks, r["models"]):
        ref = _reference(data, ck, K)
        for key, (first, mean) in ref.items():
            assert m["metrics"]["step1"][key] == pytest.approx(first, rel=1e-5)
            assert m["metrics"]["rollout"][key] == pytest.approx(mean, rel=1e-5)
            label = labels[m["kind"]]
            assert cells_1[(key, label, "toy_box")] == pytest.approx(first, rel=1e-3)
            assert cells_k[(key, label, "toy_box")] == pytest.approx(mean, rel=1e-3)
        assert m["metrics"]["per_step"]["mse"][0] == pytest.approx(ref["mse"][0], rel=1e-5)
    # The "nothing moves" reference row: x_{t+1} = x_t.
    still = [float(geometry.mse(torch.from_numpy(e.points[t])[None], torch.from_numpy(e.points[t + 1])[None]))
             for e in map(ds.read_episode, ds.episode_paths(data, "test")) for t in range(e.n_frames - K)]
    assert r["reference"]["metrics"]["step1"]["mse"] == pytest.approx(np.mean(still), rel=1e-5)
    assert cells_1[("mse", REFERENCE_LABEL, "toy_box")] == pytest.approx(np.mean(still), rel=1e-3)


def test_several_result_folders_merge_into_one_table(evaluated):
    root, runs = evaluated
    merged = root / "merged"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--results", str(runs["toy_box"][2]),
                           str(runs["toy_carry"][2]), "--out", str(merged)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    cells = parse_table((merged / "table.md").read_text().split("## k-step")[0])
    for task in ("toy_box", "toy_carry"):
        r = json.loads((runs[task][2] / "results.json").read_text())
        assert cells[("cd_hd", "GBND", task)] == pytest.approx(r["models"][2]["metrics"]["step1"]["cd_hd"], rel=1e-3)


def test_two_runs_of_one_task_join_side_by_side_only_on_the_same_windows(evaluated, tmp_path):
    """A model scored later (a retrained one) joins the earlier run's rows; a run on other windows is refused."""
    import shutil

    root, runs = evaluated
    data, cks, res, _ = runs["toy_box"]
    retrained = tmp_path / "retrained" / "particleformer.pt"
    retrained.parent.mkdir()
    shutil.copy(cks[0], retrained)
    later = tmp_path / "later"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--task", "toy_box", "--data", str(data),
                           "--checkpoints", str(retrained), str(cks[2]), "--out", str(later), "--k", str(K),
                           "--no-progress", "--no-figures"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    merged = tmp_path / "merged"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--results", str(res), str(later),
                           "--out", str(merged)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    cells = parse_table((merged / "table.md").read_text().split("## k-step")[0])
    methods = {method for (key, method, task) in cells if key == "cd_hd" and task == "toy_box"}
    # GBND was scored by both runs: one row. The two ParticleFormers (the same weights at two paths) get a row each.
    assert methods == {"ParticleFormer (retrained/particleformer.pt)",
                       "ParticleFormer (toy_box_ckpt/particleformer.pt)",
                       "ParticleFormer w/o Hybrid (CD only)", "GBND", REFERENCE_LABEL}
    a = cells[("cd_hd", "ParticleFormer (retrained/particleformer.pt)", "toy_box")]
    assert a == cells[("cd_hd", "ParticleFormer (toy_box_ckpt/particleformer.pt)", "toy_box")]
    # A run with another rollout length scored other windows: refused, with the reason.
    other = tmp_path / "other_k"
    other.mkdir()
    r = json.loads((later / "results.json").read_text())
    (other / "results.json").write_text(json.dumps({**r, "k": K + 1}))
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--results", str(res), str(other),
                           "--out", str(tmp_path / "refused")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "scored different windows" in proc.stderr


def test_pf_eval_refuses_a_checkpoint_of_another_task(evaluated, tmp_path, capsys):
    from services.cli import main

    _, runs = evaluated
    rc = main(["eval", "--task", "toy_carry", "--data", str(runs["toy_carry"][0]), "--checkpoints",
               str(runs["toy_box"][1][0]), "--out", str(tmp_path / "x"), "--no-figures"])
    assert rc == 2 and "trained on task 'toy_box'" in capsys.readouterr().err


def test_window_starts():
    assert window_starts(9, 3) == [0, 1, 2, 3, 4, 5]
    assert window_starts(9, 3, stride=4) == [0, 4]
    assert window_starts(3, 3) == []


def test_attention_tokens_are_grouped_by_material_then_arm_and_rows_sum_to_one():
    mat = np.array([3, 2, 3, 2, 2], np.uint8)
    arm = np.array([1, 0, 1], np.uint8)
    order, groups, bounds = token_order(mat, arm)
    assert order.tolist() == [1, 3, 4, 0, 2, 6, 5, 7]
    assert groups == ["granular", "rope", "end effector 0", "end effector 1"] and bounds.tolist() == [0, 3, 5, 6, 8]
    torch.manual_seed(0)
    net = ParticleFormer(ParticleFormerConfig(materials=(2, 3), action_dim=6, d_model=16, n_heads=2))
    from services.worldmodel.registry import WorldModel

    wm = WorldModel(net, "pf", "particleformer", "particleformer")
    g = np.random.default_rng(0)
    amap = attention_map(wm, g.random((5, 3)), mat, g.random((3, 3)), arm, g.random(6) * 0.01, layer=1)
    np.testing.assert_allclose(amap.weights.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(amap.block.sum(1), 1.0, atol=1e-5)
    gb = WorldModel(GBND(GBNDConfig(materials=(2, 3), action_dim=6)), "g", "gbnd", "gbnd")
    with pytest.raises(ValueError, match="no attention"):
        attention_map(gb, g.random((5, 3)), mat, g.random((3, 3)), arm, g.random(6))


def test_two_seeds_of_one_model_get_two_rows_not_one():
    from services.worldmodel.evaluation.table import method_labels, results_table

    def entry(ckpt, value):
        m = {"mse": value, "cd": value, "cd_hd": value}
        return {"name": "particleformer-rope", "kind": "particleformer", "checkpoint": ckpt,
                "metrics": {"step1": m, "rollout": m, "windows": 3}}

    models = [entry("/m/seed0/particleformer/best.pt", 1.0), entry("/m/seed1/particleformer/best.pt", 2.0),
              {**entry("/m/seed0/gbnd/best.pt", 3.0), "kind": "gbnd", "name": "gbnd-rope"}]
    labels = method_labels(models)
    assert labels == ["ParticleFormer (seed0/particleformer/best.pt)",
                      "ParticleFormer (seed1/particleformer/best.pt)", "GBND"]
    cells = parse_table(results_table([{"task": "rope", "k": 5, "models": models}]))
    assert cells[("mse", labels[0], "rope")] == 1.0
    assert cells[("mse", labels[1], "rope")] == 2.0
