"""Fewer particles on rigid bodies: the subsample, the rigid fit, reduced training data and rollouts."""

import argparse
import math

import numpy as np
import pytest
import torch

from services.sim import dataset as ds
from services.worldmodel import toy
from services.worldmodel.checkpoint import load_world_model, read_checkpoint
from services.worldmodel.cli import build_config, register
from services.worldmodel.data import EpisodeWindows, load_split
from services.worldmodel.layers import tool_motion, unroll
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig
from services.worldmodel.rigid import RigidReduction, farthest_points, rigid_fit
from services.worldmodel.train import TrainConfig, evaluate, train

SMALL = {"d_model": 32, "n_heads": 2, "n_layers": 2, "ffn_ratio": 2}


def _rotation_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_rigid_fit_recovers_a_motion_and_ignores_points_of_zero_weight():
    g = torch.Generator().manual_seed(0)
    p = torch.rand(2, 40, 3, generator=g) * 0.1
    R = torch.stack([_rotation_z(0.7), _rotation_z(-2.5)])
    t = torch.tensor([[0.1, -0.2, 0.05], [0.0, 0.3, -0.1]])
    q = p @ R.transpose(1, 2) + t[:, None]
    w = torch.ones(2, 40)
    q[:, 30:] += 1.0  # outliers, left out by their weight
    w[:, 30:] = 0.0
    R_fit, t_fit = rigid_fit(p, q, w)
    assert torch.allclose(R_fit, R, atol=1e-5) and torch.allclose(t_fit, t, atol=1e-5)
    assert torch.allclose(torch.linalg.det(R_fit), torch.ones(2), atol=1e-5)
    R_all, _ = rigid_fit(p, q, torch.ones(2, 40))
    assert not torch.allclose(R_all, R, atol=1e-3)  # the weights matter


def test_farthest_points_spread_over_members_only():
    line = torch.linspace(0.0, 1.0, 21)
    x = torch.stack([line, torch.zeros(21), torch.zeros(21)], -1).unsqueeze(0).repeat(2, 1, 1)  # (2, 21, 3)
    member = torch.ones(2, 21, dtype=torch.bool)
    member[1, 15:] = False  # the second sample's members end at x = 0.7
    chosen = farthest_points(x, member, 3)
    assert chosen.sum(1).tolist() == [3, 3] and not bool((chosen & ~member).any())
    assert x[0, chosen[0], 0].tolist() == pytest.approx([0.0, 0.5, 1.0])  # the centre, then both ends
    assert x[1, chosen[1], 0].tolist() == pytest.approx([0.0, 0.35, 0.7])
    few = torch.zeros(2, 21, dtype=torch.bool)
    few[:, :2] = True
    assert farthest_points(x, few, 5).sum(1).tolist() == [2, 2]  # fewer members than k: all of them


def _two_material_scene(n_box: int = 60, n_rope: int = 10, batch: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    box = torch.rand(batch, n_box, 3, generator=g) * 0.08 + torch.tensor([0.4, 0.0, 0.0])
    rope = torch.rand(batch, n_rope, 3, generator=g) * 0.2 + torch.tensor([0.2, 0.2, 0.0])
    x = torch.cat([box, rope], 1)  # (B, N, 3)
    material = torch.tensor([ds.RIGID] * n_box + [ds.ROPE] * n_rope)
    tool = torch.rand(batch, 4, 3, generator=g) * 0.05 + torch.tensor([0.35, 0.0, 0.0])
    actions = torch.randn(batch, 4, 3, generator=g) * 0.01
    return x, material, tool, torch.zeros(4, dtype=torch.long), actions


def _net(rigid_points: int) -> ParticleFormer:
    torch.manual_seed(0)
    net = ParticleFormer(ParticleFormerConfig(materials=(ds.RIGID, ds.ROPE), rigid_points=rigid_points, **SMALL))
    torch.nn.init.normal_(net.f_pred[-1].weight, std=0.5)  # the zero init would predict no motion at all
    net.norm.set([0.3, 0.1, 0.0], 0.2, 0.01, 0.01)
    return net.eval()


def test_a_reduced_rollout_moves_each_full_body_rigidly_and_other_materials_as_the_network_says():
    x, material, tool, arm, actions = _two_material_scene()
    net = _net(rigid_points=8)
    with torch.no_grad():
        out = net.rollout(x, material, tool, arm, actions)  # (B, H, N, 3)
    assert out.shape == (3, 4, 70, 3) and torch.isfinite(out).all()
    box0, box = x[:, :60], out[:, :, :60]

    def pairwise(p):
        return (p.unsqueeze(-2) - p.unsqueeze(-3)).norm(dim=-1)

    assert torch.allclose(pairwise(box), pairwise(box0).unsqueeze(1).expand_as(pairwise(box)), atol=1e-5)
    assert float((box - box0.unsqueeze(1)).norm(dim=-1).mean()) > 1e-3  # the box did move

    # The network stepped the reduced scene: 8 box particles and the whole rope.
    red = RigidReduction(x, material.expand(3, -1), torch.ones(3, 70, dtype=torch.bool), 8)
    assert red.index.shape == (3, 18) and red.mask.all()
    with torch.no_grad():
        traj = unroll(net.step, red.reduce(x), net.material_onehot(red.material), tool, tool_motion(actions, arm))
    assert torch.allclose(out[:, :, 60:], traj[:, :, 8:], atol=1e-6)  # the rope: the network's own output
    kept = red.index[:, :8]  # (B, 8) the box's kept slots
    R, t = rigid_fit(x.gather(1, kept[..., None].expand(-1, -1, 3)), traj[:, -1, :8], torch.ones(3, 8))
    assert torch.allclose(box[:, -1], box0 @ R.transpose(1, 2) + t[:, None], atol=1e-5)

    # With rigid_points off, the same weights step all 70 particles: another rollout.
    full = _net(rigid_points=0)
    with torch.no_grad():
        other = full.rollout(x, material, tool, arm, actions)
    assert not torch.allclose(other[:, :, 60:], out[:, :, 60:], atol=1e-4)


def test_a_scene_with_few_rigid_particles_is_stepped_whole():
    x, material, tool, arm, actions = _two_material_scene(n_box=6)
    with torch.no_grad():
        a = _net(rigid_points=8).rollout(x, material, tool, arm, actions)
        b = _net(rigid_points=0).rollout(x, material, tool, arm, actions)
    assert torch.equal(a, b)


def _train_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["train", "--task", "t", "--data", "d", "--out", "o", *argv])


def test_rigid_points_setting_is_checked():
    for bad in (1, 3, -2, 2.5):
        with pytest.raises(ValueError, match="rigid_points"):
            ParticleFormerConfig(rigid_points=bad)
    with pytest.raises(ValueError, match="ParticleFormer setting"):
        build_config(_train_args("--model", "gbnd", "--rigid-points", "16"))
    assert build_config(_train_args("--rigid-points", "16")).net["rigid_points"] == 16


def test_reduced_windows_keep_k_particles_of_the_box_with_their_correspondence(toy_dir):
    paths = ds.episode_paths(toy_dir, "train")
    full = EpisodeWindows(paths, k=3)
    red = EpisodeWindows(paths, k=3)
    red.reduce_rigid(6)
    E, T, N, _ = full.points.shape
    assert N == 18 and red.points.shape == (E, T, 6, 3) and bool(red.valid.all())
    assert len(red) == len(full) and torch.equal(red.actions, full.actions) and torch.equal(red.tool, full.tool)
    for e in range(E):  # every kept slot is one of the full episode's particles, in every frame
        same = (red.points[e].unsqueeze(2) - full.points[e].unsqueeze(1)).norm(dim=-1).amax(0)  # (6, N)
        match = (same < 1e-7).sum(1)
        assert match.tolist() == [1] * 6, e
    w = red.batch(torch.arange(5))
    assert w.obj_x.shape == (5, 6, 3) and w.target.shape == (5, 3, 6, 3)


def test_reduced_windows_refuse_perceived_clouds_and_two_rigid_objects(tmp_path):
    perceived = toy.write_dataset(tmp_path / "p", episodes=3, frames=8, per_side=3, tool_points=4, perceived=True)
    w = EpisodeWindows(ds.episode_paths(perceived, "train"), k=2, source="perceived")
    with pytest.raises(ValueError, match="source='truth'"):
        w.reduce_rigid(6)
    ep = toy.make_episode(1, frames=8, per_side=3, tool_points=4)
    ep.object_id = np.repeat(np.array([0, 1], np.uint16), ep.points.shape[1] // 2)
    ep.objects = [{"id": 0, "name": "a", "material": ds.RIGID}, {"id": 1, "name": "b", "material": ds.RIGID}]
    ds.write_episode(tmp_path / "two.h5", ep)
    two = EpisodeWindows([tmp_path / "two.h5"], k=2)
    with pytest.raises(ValueError, match="2 rigid objects"):
        two.reduce_rigid(6)


def test_training_with_rigid_points_learns_and_its_model_rolls_out_full_clouds(toy_dir, tmp_path):
    torch.set_num_threads(1)
    net_cfg = {**SMALL, "rigid_points": 6}
    cfg = TrainConfig(k=3, epochs=3, steps_per_epoch=30, batch_size=16, warmup_steps=10, lr=3e-3, net=net_cfg)
    res = train(toy_dir, tmp_path / "run", cfg, task=toy.TASK, progress=False)
    ck = read_checkpoint(res.model_path)
    assert ck["config"]["rigid_points"] == 6
    wm = load_world_model(res.model_path)
    assert wm.net.cfg.rigid_points == 6

    val = load_split(toy_dir, "val", k=3)  # whole clouds: 18 particles a box
    idx = torch.arange(len(val))
    trained = evaluate(wm.net, val, idx, 0.5, 0.01)
    untrained = ParticleFormer(ParticleFormerConfig(materials=(ds.RIGID,), **net_cfg))
    untrained.norm.set(**load_split(toy_dir, "train", k=3).normalization())
    before = evaluate(untrained, val, idx, 0.5, 0.01)
    assert trained["mse"] < 0.2 * before["mse"], (trained, before)
    w = val.batch(idx[:4])
    pred = wm.rollout(w.obj_x, w.material[0], w.tool_x, w.tool_arm[0], w.actions)
    assert pred.shape == (4, 3, 18, 3)
