"""The DINO-WM baseline: frames replayed from a generated dataset, a real small training, the lifting
of rendered images to particles, and its rows of `pf eval`."""

import json
import os

import cv2
import numpy as np
import pytest
import torch

from services.common.geometry import chamfer
from services.sim import dataset as ds
from services.sim.datagen import DatagenConfig, episode_seed, generate
from services.worldmodel.checkpoint import load_world_model, read_checkpoint
from services.worldmodel.dinowm import frames as fr
from services.worldmodel.dinowm.lift import Lifter
from services.worldmodel.dinowm.model import DinoWM, DinoWMConfig, frame_causal_mask
from services.worldmodel.dinowm.train import FrameEpisodes, encode_all, frame_spec, train
from services.worldmodel.evaluation.metrics import EvalConfig
from services.worldmodel.evaluation.runner import run_eval
from services.worldmodel.train import TrainConfig

os.environ.setdefault("MUJOCO_GL", "egl")

SMALL = {"width": 64, "height": 32, "patch": 8, "enc_dim": 32, "enc_heads": 2, "enc_layers": 2, "dec_layers": 1,
         "pred_dim": 64, "pred_heads": 2, "pred_layers": 2, "history": 2, "action_emb": 8, "proprio_emb": 8}
SPEC = fr.FrameSpec(width=64, height=32)


@pytest.fixture(scope="module")
def box_data(tmp_path_factory):
    """24 generated box_pushing episodes of 12 frames (20 train, 2 val, 2 test)."""
    out = tmp_path_factory.mktemp("dinowm") / "box"
    generate(DatagenConfig(task="box_pushing", episodes=24, frames=12, out=str(out)), progress=False)
    return out


@pytest.fixture(scope="module")
def trained(box_data, tmp_path_factory):
    """A small DINO-WM trained in two calls: the first stops after the autoencoder stage, the
    second resumes from last.pt into the predictor stage (about 25 s on one loaded thread)."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("dinowm-run")
    cfg = TrainConfig(kind="dinowm", k=3, epochs=6, steps_per_epoch=40, batch_size=16, lr=2e-3, warmup_steps=5,
                      val_windows=32, net={**SMALL, "ae_share": 0.5}, threads=1)
    first = train(box_data, out, cfg, task="box_pushing", progress=False, stop_after_epochs=3)
    second = train(box_data, out, cfg, task="box_pushing", progress=False)
    return out, first, second


def test_frames_replay_the_episodes_and_show_the_particles_where_the_camera_puts_them(box_data):
    folder = fr.ensure_frames(box_data, SPEC, split="test")
    index = json.loads((folder / fr.INDEX).read_text())
    assert sorted(index["episodes"]) == [p.name for p in ds.episode_paths(box_data, "test")]
    folder = fr.ensure_frames(box_data, SPEC)  # the rest: a second call renders only what is missing
    index = json.loads((folder / fr.INDEX).read_text())
    names = [p.name for p in ds.episode_paths(box_data)][:3]
    assert sorted(index["episodes"]) == [p.name for p in ds.episode_paths(box_data)] and index["spec"]["width"] == 64
    left, right = fr.read_frames(folder, names[0])
    assert left.shape == right.shape == (12, 32, 64, 3) and left.dtype == np.uint8
    assert not np.array_equal(left, right)  # two viewpoints
    # the true box particles, projected through the recorded camera, land on box-coloured pixels
    ep = ds.read_episode(ds.episode_paths(box_data)[0], render=False)
    cam = fr.read_camera(folder)
    T = cam.T_base_cam
    pc = (ep.points[0].astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    uv = np.round(pc[:, :2] / pc[:, 2:] * np.diag(cam.K)[:2] + cam.K[:2, 2]).astype(int)
    hsv = cv2.cvtColor(left[0], cv2.COLOR_RGB2HSV)[uv[:, 1], uv[:, 0]]
    boxy = (hsv[:, 0] <= 32) & (hsv[:, 1] > 120)  # the box's red/yellow checker
    assert boxy.mean() > 0.6, boxy.mean()
    before = {n: (folder / n).stat().st_mtime_ns for n in names}
    fr.ensure_frames(box_data, SPEC)  # nothing left to render
    assert {n: (folder / n).stat().st_mtime_ns for n in names} == before


def test_an_episode_that_does_not_replay_is_refused(box_data):
    ep = ds.read_episode(ds.episode_paths(box_data)[0], render=False)
    ep.points = ep.points.copy()
    ep.points[5] += 0.002  # 2 mm off from what the simulator does
    with pytest.raises(fr.ReplayError, match="frame 5"):
        fr.replay_frames(ep, fr.FrameRenderer(SPEC))


def test_frame_spec_and_config_refuse_bad_values():
    with pytest.raises(ValueError, match="aspect"):
        fr.FrameSpec(width=64, height=64)
    with pytest.raises(ValueError, match="multiples of patch"):
        DinoWMConfig(width=60, height=30, patch=8)
    with pytest.raises(ValueError, match="ae_share"):
        DinoWMConfig(ae_share=1.0)


def test_the_predictor_is_causal_over_frames():
    mask = frame_causal_mask(frames=3, tokens=2, history=2)
    assert mask[4].tolist() == [False, False, True, True, True, True]  # frame 2 sees frames 1 and 2
    assert mask[0].tolist() == [True, True, False, False, False, False]
    torch.manual_seed(0)
    net = DinoWM(DinoWMConfig(**{**SMALL, "history": 3}, action_dim=3))
    torch.nn.init.normal_(net.predictor.out.weight, std=0.1)  # not the zero start
    S = 2 * net.cfg.patches
    z, a = torch.randn(1, 3, S, 32), torch.randn(1, 3, 3)
    out = net.predictor(z, a, a)
    z2 = z.clone()
    z2[:, 2] += 1.0  # change the last frame only
    out2 = net.predictor(z2, a, a)
    assert torch.allclose(out[:, :2], out2[:, :2], atol=1e-6) and not torch.allclose(out[:, 2], out2[:, 2])


def test_dinowm_trains_and_beats_nothing_moves_in_feature_space(trained, box_data):
    out, first, second = trained
    assert first.metrics == {}  # the first call stopped before the predictor: nothing to deliver yet
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["stage"] for x in log] == ["autoencoder"] * 3 + ["predictor"] * 3
    assert [x["epoch"] for x in log] == [1, 2, 3, 4, 5, 6]
    m = second.metrics
    # k-step autoregressive latent rollouts on the validation windows against the start features kept
    assert m["val_loss"] < 0.9 * m["val_no_motion_loss"], m
    assert m["val_step1"] < m["val_no_motion_step1"], m
    ck = read_checkpoint(out / "model.pt")
    assert ck["kind"] == ck["arch"] == "dinowm" and ck["training_state"] is None
    wm = load_world_model(out / "model.pt")
    with pytest.raises(ValueError, match="image world model"):
        wm.rollout(np.zeros((1, 4, 3)), np.ones(4, np.uint8), np.zeros((1, 2, 3)), np.zeros(2, np.uint8),
                   np.zeros((1, 2, 3)))
    # the frozen autoencoder reconstructs frames far better than their mean image
    data = FrameEpisodes.load(box_data, "val", frame_spec(wm.net.cfg))
    with torch.no_grad():
        z = encode_all(wm.net, data)[0]  # (T, S, D)
        rec, _ = wm.net.decode(z)
    img, recf = data.left[0].float(), rec.float()
    err = (recf - img).pow(2).mean()
    base = (img - img.mean(0, keepdim=True).mean((1, 2), keepdim=True)).pow(2).mean()
    assert err < 0.5 * base, (float(err), float(base))


# Sparse Chamfer perception reports at the rig's 640 x 360 (services/perception/README.md, "Accuracy
# on rendered simulator episodes", episodes of seed 1), per object; the lift reads frames with 2.5x
# fewer pixels per side, which costs up to about a third of that (box 1.03x, grains 1.17x, rope 1.29x
# measured on those episodes), so each is allowed 1.4x.
REPORTED_MM = {"box_pushing": {1: 12.87}, "rope_sweeping": {1: 6.26, 2: 10.95}}


@pytest.mark.parametrize("task", ["box_pushing", "rope_sweeping"])
def test_lifting_rendered_frames_recovers_the_known_cloud_within_perception_accuracy(task):
    from services.sim.episode import EpisodeConfig, run_episode

    spec = fr.FrameSpec()  # the model's default frames, 256 x 128
    lifter = Lifter(task, fr.camera(spec), (spec.width, spec.height))
    renderer = fr.FrameRenderer(spec)
    per: dict[int, list[float]] = {}
    for i in range(2):  # the two episodes perception's accuracy was reported on
        ep, _ = run_episode(task, episode_seed(1, i), EpisodeConfig(frames=30, check=False))
        left, right = fr.replay_frames(ep, renderer)
        for t in range(0, 30, 3):
            cloud = lifter(left[t], right[t])
            assert not cloud.absent, (i, t, cloud.absent)
            for oid in REPORTED_MM[task]:
                got = cloud.points[(cloud.object_id == oid) & cloud.valid]
                truth = ep.points[t][ep.object_id == oid]
                per.setdefault(oid, []).append(float(chamfer(torch.from_numpy(got[None]),
                                                             torch.from_numpy(truth[None]))[0]))
    for oid, reported in REPORTED_MM[task].items():
        median_mm = 1000 * float(np.median(per[oid]))
        assert median_mm < 1.4 * reported, (task, oid, median_mm, reported)


def test_pf_eval_scores_dinowm_on_the_test_windows_with_cd_and_no_mse(trained, box_data, tmp_path):
    out, _, _ = trained
    res = run_eval("box_pushing", box_data, [out / "model.pt"], tmp_path / "eval", EvalConfig(k=3), progress=False)
    m = res["models"][0]
    windows = 2 * (12 - 3)  # two test episodes, every start frame: the windows of every other row
    assert m["kind"] == "dinowm" and m["metrics"]["windows"] == res["reference"]["metrics"]["windows"] == windows
    assert "mse" not in m["metrics"]["step1"] and m["metrics"]["rollout"]["cd"] > 0
    assert m["lifted_truth"]["windows"] == windows and m["lift"]["frames_lifted"] == windows * 3
    # the interaction section from the lifted clouds, on the windows "nothing moves" counts too
    box, still = m["interaction"]["materials"]["rigid"], res["reference"]["interaction"]["materials"]["rigid"]
    assert box["total"] == windows and box["windows"] == still["windows"]
    assert box["windows"] == 0 or box["captured"] is not None
    # the lifting floor: the true future frames, lifted, are closer to the truth than a start frame kept
    assert m["lifted_truth"]["rollout"]["cd"] < m["lifted_no_motion"]["rollout"]["cd"]
    assert (tmp_path / "eval" / res["figures"][f"frames:{m['name']}"]).stat().st_size > 0
    table = (tmp_path / "eval" / "table.md").read_text()
    row = next(ln for ln in table.splitlines() if "MSE" in ln and "DINO-WM design, encoder trained here" in ln)
    assert row.rstrip().endswith("| – |")


def test_pf_eval_all_trains_dinowm_on_the_multi_material_tasks_by_default():
    from services.worldmodel.evaluation.pipeline import PipelineConfig, kinds_for

    assert kinds_for("rope_sweeping", None) == ("particleformer", "particleformer-cd", "gbnd", "dinowm")
    assert "dinowm" not in kinds_for("box_pushing", None)
    assert kinds_for("box_pushing", ("dinowm",)) == ("dinowm",)  # asked for: trained anywhere
    with pytest.raises(ValueError, match="kinds must be among"):
        PipelineConfig(out="o", data_dir="d", kinds=("mlp",))


def test_pf_train_flags_build_a_dinowm_config():
    import argparse

    from services.cli import build_parser
    from services.worldmodel.cli import build_config

    parser = build_parser()
    args = parser.parse_args(["train", "--task", "rope_sweeping", "--data", "d", "--model", "dinowm", "--out", "o",
                              "--preset", "cpu-small", "--net", "history=2"])
    assert isinstance(args, argparse.Namespace)
    cfg = build_config(args)
    assert cfg.kind == "dinowm" and cfg.net == {"history": 2} and cfg.batch_size == 8
    paper = build_config(parser.parse_args(["train", "--task", "t", "--data", "d", "--model", "dinowm", "--out", "o",
                                            "--preset", "paper"]))
    assert DinoWMConfig(**paper.net).enc_dim == 384
    with pytest.raises(ValueError, match="not a setting of dinowm"):
        build_config(parser.parse_args(["train", "--task", "t", "--data", "d", "--model", "dinowm", "--out", "o",
                                        "--net", "d_model=64"]))
