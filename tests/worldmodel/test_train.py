"""Real (small) training runs on toy episodes written in the simulator's dataset format."""

import json

import numpy as np
import pytest
import torch

from services.sim import dataset as ds
from services.worldmodel import toy
from services.worldmodel.checkpoint import load_world_model, read_checkpoint
from services.worldmodel.data import load_split
from services.worldmodel.losses import hybrid_loss
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig
from services.worldmodel.train import TrainConfig, evaluate, lr_factor, train

SMALL = {"d_model": 32, "n_heads": 2}


def test_windows_line_up_states_actions_and_targets(toy_dir):
    w = load_split(toy_dir, "train", k=3)
    ep = ds.read_episode(ds.episode_paths(toy_dir, "train")[0])
    b = w.batch(torch.tensor([2]))  # episode 0, start frame 2
    np.testing.assert_array_equal(b.obj_x[0].numpy(), ep.points[2])
    np.testing.assert_array_equal(b.tool_x[0].numpy(), ep.tool_points[2])
    np.testing.assert_array_equal(b.actions[0].numpy(), ep.actions[2:5])
    np.testing.assert_array_equal(b.target[0].numpy(), ep.points[3:6])
    assert len(w) == 8 * (16 - 3) and w.materials == [ds.RIGID] and w.action_dim == 3
    norm = w.normalization()
    assert 0.005 < norm["delta_scale"] < 0.02 and 0.005 < norm["motion_scale"] < 0.02


def test_lr_schedule_warms_up_then_decays():
    cfg = TrainConfig(epochs=2, steps_per_epoch=50, warmup_steps=10, min_lr_ratio=0.1)
    f = [lr_factor(s, cfg) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[10:], f[11:])) and f[-1] == pytest.approx(0.1, abs=0.01)


def test_small_model_learns_toy_dynamics_and_untrained_does_not(toy_dir, tmp_path):
    torch.set_num_threads(1)
    cfg = TrainConfig(k=3, epochs=3, steps_per_epoch=30, batch_size=16, warmup_steps=10, lr=3e-3, net=SMALL)
    res = train(toy_dir, tmp_path / "run", cfg, task=toy.TASK, progress=False)
    for name in ("model.pt", "best.pt", "last.pt", "log.jsonl", "loss.png"):
        assert (tmp_path / "run" / name).stat().st_size > 0, name
    log_lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in log_lines] == [1, 2, 3] and all("val_cd" in x for x in log_lines)
    ck = read_checkpoint(res.model_path)
    assert ck["training_state"] is None and ck["kind"] == "particleformer" and ck["task"] == toy.TASK
    assert len(ck["dataset"]["manifest_sha256"]) == 64 and ck["normalization"]["delta_scale"] > 0

    val = load_split(toy_dir, "val", k=3)
    idx = torch.arange(len(val))
    trained = evaluate(load_world_model(res.model_path).net, val, idx, 0.5, 0.01)
    untrained_net = ParticleFormer(ParticleFormerConfig(materials=(1,), **SMALL))
    untrained_net.norm.set(**load_split(toy_dir, "train", k=3).normalization())
    untrained = evaluate(untrained_net, val, idx, 0.5, 0.01)
    assert trained["mse"] < 0.2 * untrained["mse"], (trained, untrained)
    assert trained["cd"] < 0.6 * untrained["cd"], (trained, untrained)


def test_interrupted_training_resumes_to_the_uninterrupted_result(toy_dir, tmp_path):
    torch.set_num_threads(1)
    cfg = TrainConfig(k=2, epochs=2, steps_per_epoch=4, batch_size=4, warmup_steps=2, val_windows=8, net=SMALL)
    whole = train(toy_dir, tmp_path / "a", cfg, progress=False)
    first = train(toy_dir, tmp_path / "b", cfg, progress=False, stop_after_epochs=1)
    assert len(first.history) == 1
    rest = train(toy_dir, tmp_path / "b", cfg, progress=False)
    assert rest.resumed_from_epoch == 1 and len(rest.history) == 2
    a = read_checkpoint(tmp_path / "a" / "last.pt")["state_dict"]
    b = read_checkpoint(tmp_path / "b" / "last.pt")["state_dict"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [h["train_loss"] for h in whole.history] == [h["train_loss"] for h in rest.history]


def test_resume_refuses_another_kind_or_dataset(toy_dir, tmp_path):
    cfg = TrainConfig(k=2, epochs=1, steps_per_epoch=1, batch_size=2, val_windows=2, net=SMALL)
    train(toy_dir, tmp_path / "r", cfg, progress=False)
    with pytest.raises(ValueError, match="kind"):
        train(toy_dir, tmp_path / "r", TrainConfig(kind="particleformer-cd", k=2, epochs=2, steps_per_epoch=1,
                                                   batch_size=2, net=SMALL), progress=False)
    with pytest.raises(ValueError, match="task"):
        train(toy_dir, tmp_path / "r2", cfg, task="rope", progress=False)


def test_trains_on_perceived_clouds_without_correspondence(tmp_path):
    d = toy.write_dataset(tmp_path / "perc", episodes=4, frames=8, per_side=3, tool_points=4, perceived=True)
    cfg = TrainConfig(k=2, epochs=1, steps_per_epoch=3, batch_size=4, val_windows=8, source="perceived", net=SMALL)
    res = train(d, tmp_path / "run", cfg, progress=False)
    assert "val_cd" in res.metrics and "val_mse" not in res.metrics
    w = load_split(d, "train", k=2, source="perceived")
    assert not bool(w.valid.all())  # missing points are masked, not zero-filled into the loss


def test_hybrid_loss_cd_only_variant_ignores_hausdorff():
    pred = torch.zeros(1, 1, 4, 3)
    target = torch.zeros(1, 1, 4, 3)
    target[0, 0, 0, 0] = 1.0  # one outlier: HD grows much more than CD
    cd_only = hybrid_loss(pred, target, None, None, alpha=1.0, temperature=0.01)
    hybrid = hybrid_loss(pred, target, None, None, alpha=0.5, temperature=0.01)
    assert float(cd_only) == pytest.approx(0.25 + 0.0)
    assert float(hybrid) > float(cd_only)


def test_smoothed_loss_is_quadratic_near_zero_and_shifted_distance_far():
    pred = torch.zeros(1, 1, 1, 3)
    near = torch.zeros(1, 1, 1, 3)
    near[..., 0] = 1e-4
    far = torch.zeros(1, 1, 1, 3)
    far[..., 0] = 1.0
    eps = 0.003
    # Chamfer of one point pair counts the distance twice (both directions).
    assert float(hybrid_loss(pred, far, None, None, 1.0, 0.01, smooth=eps)) == pytest.approx(2 * (1.0 - eps), rel=1e-4)
    assert float(hybrid_loss(pred, near, None, None, 1.0, 0.01, smooth=eps)) == pytest.approx(2 * 1e-8 / (2 * eps), rel=1e-2)
    p = pred.clone().requires_grad_(True)
    hybrid_loss(p, near, None, None, 0.5, 0.01, smooth=eps).backward()
    plain = pred.clone().requires_grad_(True)
    hybrid_loss(plain, near, None, None, 0.5, 0.01).backward()
    assert float(p.grad.norm()) < 0.1 * float(plain.grad.norm())  # small errors pull gently


def test_per_material_loss_averages_each_materials_own_loss():
    torch.manual_seed(0)
    pred, target = torch.randn(2, 3, 10, 3), torch.randn(2, 3, 10, 3)
    groups = torch.zeros(2, 10, dtype=torch.long)
    groups[:, 6:] = 3
    per = hybrid_loss(pred, target, None, None, 0.5, 0.01, groups=groups)
    first = hybrid_loss(pred[:, :, :6], target[:, :, :6], None, None, 0.5, 0.01)
    second = hybrid_loss(pred[:, :, 6:], target[:, :, 6:], None, None, 0.5, 0.01)
    assert float(per) == pytest.approx(float(first + second) / 2, rel=1e-5)
    assert float(per) != pytest.approx(float(hybrid_loss(pred, target, None, None, 0.5, 0.01)), rel=1e-3)
    # a window without the second material averages over the one it has
    one = torch.zeros_like(groups)
    one[1, 6:] = 3
    mixed = hybrid_loss(pred, target, None, None, 0.5, 0.01, groups=one)
    alone = hybrid_loss(pred[:1], target[:1], None, None, 0.5, 0.01)
    assert float(mixed) == pytest.approx(float(alone + hybrid_loss(pred[1:], target[1:], None, None, 0.5, 0.01,
                                                                     groups=one[1:])) / 2, rel=1e-5)
    with pytest.raises(ValueError, match="groups"):
        hybrid_loss(pred, target[:, :, :8], None, None, 0.5, 0.01, groups=groups)


def test_per_material_loss_pulls_a_pushed_grain_that_the_whole_cloud_matches_to_the_rope():
    # the rope (x = 0 and 0.1 m) moved 3 cm in y; a grain beside its end was pushed to x = 5 cm.
    # Predicted: nothing moves. Over the whole cloud the pushed grain's nearest prediction is a rope
    # particle and the still grain's nearest target a rope particle: the grain is pulled after the rope.
    pred = torch.tensor([[[[0.0, 0.0, 0.0], [0.10, 0.0, 0.0], [0.102, 0.0, 0.0]]]], requires_grad=True)
    target = torch.tensor([[[[0.0, 0.03, 0.0], [0.10, 0.03, 0.0], [0.05, 0.0, 0.0]]]])
    groups = torch.tensor([[3, 3, 2]])  # rope, rope, grain
    hybrid_loss(pred, target, None, None, 0.5, 0.01, smooth=0.003).backward()
    whole = pred.grad[0, 0, 2].clone()
    pred.grad = None
    hybrid_loss(pred, target, None, None, 0.5, 0.01, smooth=0.003, groups=groups).backward()
    per = pred.grad[0, 0, 2]
    # a gradient step moves the grain towards where it was pushed (smaller x), and only that way
    assert per[0] > 0.9 * per.norm()
    assert whole[0] < 0.2 * per[0] and abs(whole[1]) > abs(whole[0]), (whole, per)


def test_training_from_a_checkpoint_starts_at_its_weights(toy_dir, tmp_path):
    torch.set_num_threads(1)
    cfg = TrainConfig(k=2, epochs=2, steps_per_epoch=20, batch_size=8, warmup_steps=2, val_windows=16, lr=3e-3,
                      net=SMALL)
    base = train(toy_dir, tmp_path / "base", cfg, progress=False)
    tuned_cfg = TrainConfig(k=2, epochs=1, steps_per_epoch=1, batch_size=8, warmup_steps=0, val_windows=16, lr=1e-9,
                            net=SMALL, init=str(base.model_path), loss_groups="material")
    tuned = train(toy_dir, tmp_path / "tuned", tuned_cfg, progress=False)
    # one step at a vanishing learning rate: the checkpoint's validation figures, not a fresh network's
    assert tuned.metrics["val_cd"] == pytest.approx(base.metrics["val_cd"], rel=1e-3)
    fresh = train(toy_dir, tmp_path / "fresh", TrainConfig(**{**tuned_cfg.__dict__, "init": None}), progress=False)
    assert fresh.metrics["val_cd"] > 1.5 * base.metrics["val_cd"]
    assert read_checkpoint(tuned.model_path)["train_config"]["init"] == str(base.model_path)
    with pytest.raises(ValueError, match="d_model"):
        train(toy_dir, tmp_path / "wide", TrainConfig(**{**tuned_cfg.__dict__, "net": {"d_model": 48}}),
              progress=False)


def test_correspondence_term_pulls_each_particle_to_its_own_target_and_needs_truth():
    from services.worldmodel.losses import correspondence_loss

    # two grains swapped: the clouds are the same (Chamfer 0), each particle is 4 cm from its own target
    pred = torch.tensor([[[[0.0, 0.0, 0.0], [0.04, 0.0, 0.0]]]], requires_grad=True)
    target = torch.tensor([[[[0.04, 0.0, 0.0], [0.0, 0.0, 0.0]]]])
    assert float(hybrid_loss(pred, target, None, None, 1.0, 0.01)) == pytest.approx(0.0, abs=1e-6)
    assert float(correspondence_loss(pred, target, None, None)) == pytest.approx(0.04, rel=1e-4)
    correspondence_loss(pred, target, None, None).backward()
    assert pred.grad[0, 0, 0, 0] < 0 < pred.grad[0, 0, 1, 0]  # each moves towards its own target
    masked = torch.tensor([[[True, False]]])
    assert float(correspondence_loss(pred, target, None, masked)) == pytest.approx(0.04, rel=1e-4)
    with pytest.raises(ValueError, match="truth"):
        TrainConfig(match_weight=1.0, source="perceived")
