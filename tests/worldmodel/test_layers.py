"""services/worldmodel/layers.py: what every architecture shares (the io checks, the normalizer, the
material one-hot, the tool's motion and the autoregressive rollout), checked on a step whose output
is known, so that a fault here is not hidden behind a network's.

The architectures' own rules (ParticleFormer's permutation equivariance over particles, padding,
rollouts in chunks) are in tests/worldmodel/test_model.py.

Legend: B samples, H horizon, N object particles, M tool points, C materials, A action width.
"""

from types import SimpleNamespace

import pytest
import torch

from services.worldmodel.layers import MaterialOneHot, Normalizer, StepModel, check_io, tool_motion, unroll


class Follow(StepModel):
    """Every object particle moves by ``gain`` times the mean motion of the tool points: a step
    whose rollout is known in closed form, and that records what it was fed."""

    def __init__(self, materials=(1, 3), action_dim=6, gain=0.5):
        super().__init__(SimpleNamespace(action_dim=action_dim, materials=materials))
        self.gain = gain
        self.fed: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def step(self, x, onehot, tool_x, tool_u, obj_mask, tool_mask):
        self.fed.append((x.clone(), tool_x.clone(), onehot))
        return x + self.gain * tool_u.mean(1, keepdim=True)  # (B, N, 3)


def _scene(B=2, N=5, M=4, H=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, N, 3, generator=g)
    mat = torch.tensor([1, 3, 1, 3, 1][:N], dtype=torch.uint8)
    tool = torch.rand(B, M, 3, generator=g)
    arm = torch.tensor([0, 0, 1, 1][:M], dtype=torch.uint8)
    act = torch.rand(B, H, 6, generator=g) - 0.5
    return x, mat, tool, arm, act


@pytest.mark.parametrize("materials,action_dim,match", [((), 3, "materials"), ((0, 1), 3, "materials"),
                                                        ((1, 256), 3, "materials"), ((2, 2), 3, "distinct"),
                                                        ((1,), 4, "action_dim"), ((1,), 0, "action_dim")])
def test_check_io_refuses_bad_materials_and_action_widths(materials, action_dim, match):
    with pytest.raises(ValueError, match=match):
        check_io(materials, action_dim)


def test_check_io_returns_the_codes_as_ints():
    assert check_io([torch.tensor(3), 1], 6) == (3, 1)


def test_normalizer_keeps_its_statistics_and_refuses_a_scale_that_is_not_positive():
    norm = Normalizer()
    norm.set([0.3, -0.1, 0.05], 0.2, 0.01, 0.02)
    stats = norm.as_dict()
    assert stats["pos_center"] == pytest.approx([0.3, -0.1, 0.05])
    assert (stats["pos_scale"], stats["motion_scale"], stats["delta_scale"]) == pytest.approx((0.2, 0.01, 0.02))
    restored = Normalizer()
    restored.load_state_dict(norm.state_dict())  # what a checkpoint carries
    assert restored.as_dict() == norm.as_dict()
    for bad in ((0.0, 0.01, 0.01), (0.2, -1.0, 0.01), (0.2, 0.01, float("nan"))):
        with pytest.raises(ValueError, match="must be > 0"):
            norm.set([0, 0, 0], *bad)
    assert norm.as_dict()["pos_scale"] == pytest.approx(0.2)  # a refused set changes nothing


def test_material_one_hot_rows_each_code_and_refuses_codes_outside_the_model():
    onehot = MaterialOneHot((1, 3))
    out = onehot(torch.tensor([[3, 1, 1]], dtype=torch.uint8))
    assert out.shape == (1, 3, 2)
    torch.testing.assert_close(out[0], torch.tensor([[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]]))
    for codes, bad in (([1, 2], r"\[2\]"), ([0, 3], r"\[0\]"), ([255], r"\[255\]")):  # 0: the tool's, not looked up
        with pytest.raises(ValueError, match=bad + " unknown"):
            onehot(torch.tensor(codes))
    assert "lut" not in onehot.state_dict()  # rebuilt from the config, never saved


def test_tool_motion_gives_each_point_its_own_arms_columns():
    B, H = 2, 3
    actions = torch.arange(B * H * 6, dtype=torch.float32).reshape(B, H, 6)
    arm = torch.tensor([1, 0, 1], dtype=torch.uint8)
    u = tool_motion(actions, arm)
    assert u.shape == (B, H, 3, 3)
    torch.testing.assert_close(u[:, :, 0], actions[:, :, 3:6])
    torch.testing.assert_close(u[:, :, 1], actions[:, :, 0:3])
    per_sample = tool_motion(actions, torch.tensor([[0, 0, 0], [1, 1, 1]]))  # (B, M) arms
    torch.testing.assert_close(per_sample[0], actions[0, :, None, 0:3].expand(H, 3, 3))
    torch.testing.assert_close(per_sample[1], actions[1, :, None, 3:6].expand(H, 3, 3))


def test_unroll_feeds_the_model_its_own_prediction_and_moves_the_tool_by_its_command():
    model = Follow()
    x, mat, tool, arm, act = _scene()
    u = tool_motion(act, arm)  # (B, H, M, 3)
    traj = unroll(model.step, x, model.material_onehot(mat), tool, u)
    assert traj.shape == (2, 3, 5, 3)
    expected = x[:, None] + model.gain * u.mean(2).cumsum(1)[:, :, None]  # (B, H, N, 3)
    torch.testing.assert_close(traj, expected.expand_as(traj))
    for t, (fed_x, fed_tool, _) in enumerate(model.fed):
        torch.testing.assert_close(fed_x, x if t == 0 else traj[:, t - 1])
        torch.testing.assert_close(fed_tool, tool + u[:, :t].sum(1))


def test_rollout_checks_the_action_width_and_steps_in_chunks_without_autograd():
    model = Follow()
    x, mat, tool, arm, act = _scene(B=7)
    with pytest.raises(ValueError, match="action_dim=6"):
        model.rollout(x, mat, tool, arm, act[..., :3])
    whole = model.rollout(x, mat, tool, arm, act)  # autograd on: one chunk
    assert len(model.fed) == 3 and model.chunk_samples(x, tool) == 7
    model.fed.clear()
    model.inference_chunk_tokens = 2 * (5 + 4)  # two samples a chunk
    with torch.no_grad():
        assert model.chunk_samples(x, tool) == 2
        chunked = model.rollout(x, mat, tool, arm, act)
    assert [f[0].shape[0] for f in model.fed] == [2] * 3 + [2] * 3 + [2] * 3 + [1] * 3
    torch.testing.assert_close(chunked, whole)


def test_a_rollout_is_differentiable_through_every_step():
    model = Follow()
    x, mat, tool, arm, act = _scene()
    act = act.clone().requires_grad_(True)
    model.rollout(x, mat, tool, arm, act)[:, -1].sum().backward()
    # the last step's particles moved by gain x the tool's mean motion of every step: each action
    # column pulls them by gain x (its arm's share of the tool points, 2 of 4) x N particles
    assert torch.isfinite(act.grad).all()
    torch.testing.assert_close(act.grad, torch.full_like(act, 0.5 * 2 / 4 * 5))
