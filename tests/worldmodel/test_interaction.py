"""Interaction metrics (issue 39): captured motion and error below "nothing moves" per material."""

import json

import numpy as np
import pytest
import torch

from services.sim import dataset as ds
from services.worldmodel import checkpoint as ckpt_io
from services.worldmodel.data import load_split
from services.worldmodel.evaluation.interaction import (
    MOVE_THRESHOLD_M, material_summary, summarize_interaction, window_motion)
from services.worldmodel.evaluation.metrics import EvalConfig, NoMotion, evaluate_episodes, window_starts
from services.worldmodel.evaluation.runner import run_eval, write_table
from services.worldmodel.evaluation.table import interaction_table, results_table
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig

K = 5
FRAMES = 16
N_ROPE, N_GRAIN = 10, 8


def two_material_episode(seed: int) -> ds.Episode:
    """A rope that follows arm 0's commands and grains that follow arm 1's: both know their motion.

    The grains move 3 mm per step for the first 7 steps (windows that start there move > 5 mm) and
    0.4 mm per step after (2 mm per window: below the threshold)."""
    rng = np.random.default_rng(seed)
    T = FRAMES
    act = np.zeros((T - 1, 6), np.float32)
    act[:, 0:3] = rng.normal(0.0, 0.01, (T - 1, 3))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    speed = np.where(np.arange(T - 1) < 7, 0.003, 0.0004)
    act[:, 3:6] = speed[:, None] * direction
    rope0 = rng.uniform(-0.1, 0.1, (N_ROPE, 3)).astype(np.float32)
    grain0 = rng.uniform(-0.05, 0.05, (N_GRAIN, 3)).astype(np.float32) + 0.2
    cum = np.concatenate([np.zeros((1, 6), np.float32), np.cumsum(act, 0)])  # (T, 6)
    points = np.concatenate([rope0[None] + cum[:, None, 0:3], grain0[None] + cum[:, None, 3:6]], 1)
    tool = np.stack([cum[:, 0:3], cum[:, 3:6]], 1).astype(np.float32)  # (T, 2, 3): one point per arm
    ee = np.zeros((T, 2, 7), np.float32)
    ee[:, :, :3], ee[:, :, 3] = tool, 1.0
    material = np.array([ds.ROPE] * N_ROPE + [ds.GRANULAR] * N_GRAIN, np.uint8)
    return ds.Episode(task="toy_sweep", seed=seed, points=points.astype(np.float32), material=material,
                      object_id=np.array([1] * N_ROPE + [2] * N_GRAIN, np.uint16),
                      objects=[{"id": 1, "name": "rope", "material": ds.ROPE},
                               {"id": 2, "name": "grains", "material": ds.GRANULAR}],
                      tool_points=tool, tool_arm=np.array([0, 1], np.uint8), actions=act, ee_pose=ee)


def write_two_material_dataset(folder, episodes: int = 10):
    folder.mkdir(parents=True, exist_ok=True)
    manifest = ds.new_manifest("toy_sweep", [ds.ROPE, ds.GRANULAR], {"frames": FRAMES}, generator_version="toy")
    for i in range(episodes):
        ep = two_material_episode(100 + i)
        name = ds.episode_filename(i)
        ds.write_episode(folder / name, ep)
        ds.upsert_entry(manifest, ds.manifest_entry(folder, name, ep.seed, ds.assign_split(i, episodes), FRAMES))
    ds.write_manifest(folder, manifest)
    return folder


class Follower:
    """A model that moves each material by ``gain`` times its arm's commanded motion (gain 1 = the truth)."""

    def __init__(self, gain: float):
        self.gain, self.name = gain, f"follower-{gain}"

    def rollout(self, points, material, ee_points, ee_arm, actions):
        points = torch.as_tensor(points, dtype=torch.float32)  # (B, N, 3)
        cum = torch.cumsum(torch.as_tensor(actions), 1)  # (B, k, 6)
        arm = torch.from_numpy((np.asarray(material) == ds.GRANULAR).astype(np.int64))  # (N,) rope 0, grains 1
        shift = torch.stack([cum[..., 0:3], cum[..., 3:6]], 2)[:, :, arm]  # (B, k, N, 3)
        return points[:, None] + self.gain * shift


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_two_material_dataset(tmp_path_factory.mktemp("ia") / "toy_sweep")


def _interaction(wm, data):
    errors = evaluate_episodes(wm, ds.episode_paths(data, "test"), EvalConfig(k=K), interaction=True)
    return summarize_interaction(errors)["materials"]


def _moving_windows(data, code):
    n = total = 0
    for p in ds.episode_paths(data, "test"):
        ep = ds.read_episode(p, render=False)
        c = ep.points[:, ep.material == code].astype(np.float64).mean(1)
        for t in window_starts(ep.n_frames, K):
            total += 1
            n += np.linalg.norm(c[t + K] - c[t]) > MOVE_THRESHOLD_M
    return n, total


def test_no_motion_captures_nothing_and_the_truth_everything(data):
    still, truth = _interaction(NoMotion(), data), _interaction(Follower(1.0), data)
    for name in ("rope", "granular"):
        assert still[name]["windows"] == truth[name]["windows"] > 0
        assert still[name]["captured"] == 0.0 and still[name]["captured_median"] == 0.0
        assert still[name]["below_no_motion"] == pytest.approx(0.0, abs=1e-12)
        assert truth[name]["captured"] == pytest.approx(1.0, abs=1e-4)
        assert truth[name]["captured_median"] == pytest.approx(1.0, abs=1e-4)
        assert truth[name]["below_no_motion"] == pytest.approx(1.0, abs=1e-3)


def test_half_the_motion_is_half_captured_and_between_the_two_on_error(data):
    half = _interaction(Follower(0.5), data)
    for name in ("rope", "granular"):
        assert half[name]["captured"] == pytest.approx(0.5, abs=1e-3)
        assert half[name]["captured_median"] == pytest.approx(0.5, abs=1e-3)
        assert 0.2 < half[name]["below_no_motion"] < 0.8
    over = _interaction(Follower(2.0), data)  # twice the motion: captured 2, as far off as nothing moving
    assert over["granular"]["captured"] == pytest.approx(2.0, abs=1e-3)


def test_the_windows_are_counted_against_a_direct_computation(data):
    got = _interaction(NoMotion(), data)
    for name, code in (("rope", ds.ROPE), ("granular", ds.GRANULAR)):
        n, total = _moving_windows(data, code)
        assert (got[name]["windows"], got[name]["total"]) == (n, total)
    # the grains stop after step 7: windows starting at t >= 7 move 2 mm and are not counted
    assert 0 < got["granular"]["windows"] < got["granular"]["total"]
    # one test episode; windows t = 0..5 move 15, 15, 15, 12.4, 9.8, 7.2 mm, t = 6 only 4.6 mm
    assert (got["granular"]["windows"], got["granular"]["total"]) == (6, FRAMES - K)


def test_windows_below_the_threshold_do_not_count_whatever_is_predicted_there():
    true = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.004, 0, 0], [0.0, 0.001, 0]])  # the last two below 5 mm
    pred = np.array([[0.005, 0.3, 0], [0.01, 0, 0], [1.0, 0, 0], [0.0, -1.0, 0]])
    err, still = np.array([1.0, 1.0, 50.0, 50.0]), np.array([2.0, 2.0, 1.0, 1.0])
    s = material_summary(true, pred, err, still)
    assert (s["windows"], s["total"]) == (2, 4)
    assert s["captured"] == pytest.approx((0.005 + 0.01) / (0.01 + 0.02))  # ratio of sums: 0.5
    assert s["captured_median"] == pytest.approx(0.5)
    assert s["below_no_motion"] == pytest.approx(0.5)
    none = material_summary(true[2:], pred[2:], err[2:], still[2:])
    assert none["windows"] == 0 and none["captured"] is None and none["below_no_motion"] is None


def test_ratio_of_sums_weighs_long_moves_more_than_the_median():
    true = np.array([[0.1, 0, 0], [0.01, 0, 0], [0.01, 0, 0]])
    pred = np.array([[0.1, 0, 0], [0.0, 0, 0], [0.0, 0, 0]])
    s = material_summary(true, pred, np.ones(3), np.ones(3))
    assert s["captured"] == pytest.approx(0.1 / 0.12) and s["captured_median"] == 0.0


def test_window_motion_is_per_material_and_the_error_uses_that_material_only():
    start = torch.zeros(1, 3, 3)
    start[0, 2] = 1.0  # particle 2 is the other material, far away
    truth = start[:, None].repeat(1, 2, 1, 1)
    truth[:, :, :2, 0] += 0.01  # material 3 moves 1 cm along x
    pred = start[:, None].repeat(1, 2, 1, 1)
    pred[:, :, 2, 1] += 0.5  # the prediction moves only the other material
    out = window_motion(start, pred, truth, np.array([3, 3, 2], np.uint8))
    assert out["motion/3/true_shift"][0] == pytest.approx([0.01, 0, 0], abs=1e-7)
    assert out["motion/3/pred_shift"][0] == pytest.approx([0, 0, 0])
    assert out["motion/3/err"][0] == pytest.approx(out["motion/3/err_still"][0])
    assert out["motion/2/true_shift"][0] == pytest.approx([0, 0, 0])


def _checkpoint(folder, data):
    norm = load_split(data, "train", 1).normalization()
    net = ParticleFormer(ParticleFormerConfig(materials=(ds.GRANULAR, ds.ROPE), action_dim=6, d_model=16, n_heads=2))
    net.norm.set(**norm)
    torch.nn.init.normal_(net.f_pred[-1].weight, std=0.3)
    ck = ckpt_io.make_checkpoint(net, name="pf-toy", kind="particleformer", arch=net.kind, task="toy_sweep",
                                 dataset={"manifest_sha256": ckpt_io.manifest_sha256(data)})
    return ckpt_io.save_checkpoint(folder / "particleformer.pt", ck)


def test_pf_eval_reports_interaction_per_material_in_json_and_table(data, tmp_path):
    ck = _checkpoint(tmp_path, data)
    res = run_eval("toy_sweep", data, [ck], tmp_path / "eval", EvalConfig(k=K), figures=False, progress=False)
    saved = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert saved["models"][0]["interaction"] == res["models"][0]["interaction"]
    mats = res["models"][0]["interaction"]["materials"]
    assert set(mats) == {"rope", "granular"} and res["models"][0]["interaction"]["threshold_m"] == MOVE_THRESHOLD_M
    n, total = _moving_windows(data, ds.GRANULAR)
    assert (mats["granular"]["windows"], mats["granular"]["total"]) == (n, total)
    assert res["reference"]["interaction"]["materials"]["granular"]["captured"] == 0.0
    table = (tmp_path / "eval" / "table.md").read_text()
    head, section = table.split("## Interaction")
    assert head == ("## One-step prediction\n\n" + results_table([res], "step1")
                    + "\n## k-step rollout (mean over steps 1..k)\n\n" + results_table([res], "rollout") + "\n")
    assert "| toy_sweep: granular | toy_sweep: rope |" in section
    assert f"| _moving windows_ | {n} of {total} |" in section
    row = next(ln for ln in section.splitlines() if ln.startswith("| captured"))
    assert f"{mats['granular']['captured']:.3f}" in row


def test_the_merged_table_is_unchanged_without_interaction_figures_and_gains_the_section_with_them(tmp_path):
    shipped = json.loads(open("results/results_all.json").read())
    before = ("## One-step prediction\n\n" + results_table(shipped, "step1")
              + "\n## k-step rollout (mean over steps 1..k)\n\n" + results_table(shipped, "rollout"))
    assert write_table(tmp_path, shipped, ("cloth_gathering",)).read_text() == before
    # the same results with interaction figures on two tasks: the old sections stay byte for byte
    fig = {"threshold_m": MOVE_THRESHOLD_M, "error": "cd_hd", "materials": {"granular": {
        "code": 2, "windows": 3, "total": 10, "captured": 0.5, "captured_median": 0.4, "below_no_motion": 0.25}}}
    for r in shipped:
        if r["task"] in ("cloth_gathering", "rope"):
            for m in r["models"]:
                m["interaction"] = fig
    text = write_table(tmp_path, shipped, ("cloth_gathering", "rope_sweeping")).read_text()
    assert text.startswith(before + "\n## Interaction")
    section = interaction_table(shipped, ("cloth_gathering", "rope_sweeping"))
    assert "cloth_gathering: granular" in section and "rope:" not in section  # rope is not multi-material
    assert "| _moving windows_ | 3 of 10 |" in section and "25.0 %" in section
    dino = next(ln for ln in section.splitlines() if "DINO-WM" in ln)
    assert "0.500" in dino


def test_the_interaction_section_can_come_from_held_out_runs_and_names_their_data(tmp_path):
    shipped = json.loads(open("results/results_all.json").read())
    before = ("## One-step prediction\n\n" + results_table(shipped, "step1")
              + "\n## k-step rollout (mean over steps 1..k)\n\n" + results_table(shipped, "rollout"))
    held = [json.loads(json.dumps(r)) for r in shipped if r["task"] == "rope_maneuver"]
    fig = {"threshold_m": MOVE_THRESHOLD_M, "error": "cd_hd", "materials": {"rigid": {
        "code": 1, "windows": 7, "total": 20, "captured": 0.7, "captured_median": 0.6, "below_no_motion": 0.5}}}
    for r in held:
        r["data"] = "data/heldout-rope_maneuver"
        for m in r["models"]:
            m["interaction"] = fig
    text = write_table(tmp_path, shipped, ("rope_maneuver",), held).read_text()
    head, section = text.split("\n## Interaction")
    assert head == before  # the metric tables are the merged runs', byte for byte
    assert "rope_maneuver: rigid" in section and "| _moving windows_ | 7 of 20 |" in section
    assert "held-out evaluation sets that no model trained on (rope_maneuver: `data/heldout-rope_maneuver`)" in section


def test_the_windows_where_every_material_moves_match_a_direct_computation(data):
    w = load_split(data, "train", K)
    got = w.all_materials_move()
    want = []
    for p in ds.episode_paths(data, "train"):
        ep = ds.read_episode(p, render=False)
        c = {code: ep.points[:, ep.material == code].astype(np.float64).mean(1) for code in (ds.ROPE, ds.GRANULAR)}
        want += [all(np.linalg.norm(c[m][t + K] - c[m][t]) > MOVE_THRESHOLD_M for m in c)
                 for t in window_starts(ep.n_frames, K)]
    assert got.tolist() == want
    # the grains move in the first windows of each episode only: some windows are flagged, not all
    assert 0 < int(got.sum()) < len(w)


def test_favoured_sampling_draws_its_share_from_the_moving_windows(data):
    w = load_split(data, "train", K)
    moving = w.all_materials_move()
    share_of = lambda: float(moving[_drawn(w)].float().mean())  # noqa: E731
    uniform = share_of()
    w.favour(moving, 0.75)
    assert share_of() >= 0.75 > uniform + 0.2
    w.favour(moving, 1.0)
    assert share_of() == 1.0
    w.favour(moving, 0.0)
    assert share_of() == pytest.approx(uniform)
    with pytest.raises(ValueError, match="share"):
        w.favour(moving, 1.5)
    with pytest.raises(ValueError, match="no window"):
        w.favour(torch.zeros_like(moving), 0.5)


def _drawn(w) -> torch.Tensor:
    """The window numbers of 64 sampled batches of 32 (seed 0), found from the batches' first frames."""
    gen = torch.Generator().manual_seed(0)
    firsts = w.points[w.starts[:, 0], w.starts[:, 1]]  # (W, N, 3)
    found = []
    for _ in range(64):
        batch = w.sample(32, gen)
        match = (batch.obj_x[:, None] == firsts[None]).flatten(2).all(-1)  # (B, W)
        found.append(match.float().argmax(1))
    return torch.cat(found)


def test_training_with_favoured_windows_runs_records_it_and_refuses_perceived_clouds(data, tmp_path):
    from services.worldmodel.checkpoint import read_checkpoint
    from services.worldmodel.train import TrainConfig, train

    torch.set_num_threads(1)
    cfg = TrainConfig(k=K, epochs=1, steps_per_epoch=3, batch_size=8, warmup_steps=0, val_windows=8,
                      net={"d_model": 16, "n_heads": 2, "n_layers": 1}, favour_motion=0.5)
    result = train(data, tmp_path / "favoured", cfg, progress=False)
    assert read_checkpoint(result.model_path)["train_config"]["favour_motion"] == 0.5
    with pytest.raises(ValueError, match="favour_motion"):
        TrainConfig(favour_motion=0.5, source="perceived")
    with pytest.raises(ValueError, match="favour_motion"):
        TrainConfig(favour_motion=-0.1)
