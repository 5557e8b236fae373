"""services/worldmodel/losses.py: the hybrid loss (paper Eq. 6), the correspondence term and the
rollout metrics, on clouds whose distances are known in closed form.

Legend: B windows, k steps, N predicted particles, P target points.
"""

import math

import pytest
import torch

from services.worldmodel.losses import correspondence_loss, hybrid_loss, rollout_metrics


def _cloud(B=2, k=3, N=16, seed=0) -> torch.Tensor:
    """(B, k, N, 3) points a few centimetres apart, as a scene's particles are."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, k, N, 3, generator=g, dtype=torch.float64) * 0.1


def _shifted(cloud: torch.Tensor, shift: float) -> torch.Tensor:
    """The cloud moved ``shift`` metres along x."""
    out = cloud.clone()
    out[..., 0] += shift
    return out


def _flat_cloud(B=2, k=3, N=16) -> torch.Tensor:
    """(B, k, N, 3) points on a line along y, 1 cm apart: a copy moved along x by s < 1 cm is nearest,
    point for point, to its own original at distance s, so CD = 2 s and HD = 2 s exactly."""
    y = torch.arange(N, dtype=torch.float64) * 0.01
    line = torch.stack([torch.zeros(N, dtype=torch.float64), y, torch.zeros(N, dtype=torch.float64)], dim=-1)
    return line.expand(B, k, N, 3).clone()


def test_identical_clouds_cost_nothing_and_pull_with_finite_gradients():
    cloud = _cloud()
    pred = cloud.clone().requires_grad_(True)
    loss = hybrid_loss(pred, cloud, None, None, alpha=0.5, temperature=0.01)
    # within the nearest-neighbour search's guard of sqrt (1e-6 m a distance); log-mean-exp of equal
    # distances is that distance
    assert float(loss.detach()) == pytest.approx(0.0, abs=1e-8)
    loss.backward()
    assert torch.isfinite(pred.grad).all()  # a zero distance must not make sqrt's gradient inf or nan


@pytest.mark.parametrize("shift", [0.001, 0.004])
def test_chamfer_of_a_shifted_cloud_is_the_shift_both_ways(shift):
    target = _flat_cloud()
    pred = _shifted(target, shift)
    assert float(hybrid_loss(pred, target, None, None, alpha=1.0, temperature=0.01)) == pytest.approx(2 * shift)
    metrics = rollout_metrics(pred, target, None, None, corresponds=True)
    assert metrics["cd"].shape == (2,)
    torch.testing.assert_close(metrics["cd"], torch.full((2,), 2 * shift, dtype=torch.float64))
    torch.testing.assert_close(metrics["hd"], torch.full((2,), 2 * shift, dtype=torch.float64))
    torch.testing.assert_close(metrics["mse"], torch.full((2,), shift**2, dtype=torch.float64))


def test_soft_hausdorff_tends_to_the_hard_one_as_the_temperature_falls():
    """alpha = 0 leaves only the soft-Hausdorff term; its gap to the exact Hausdorff distance of
    ``rollout_metrics`` shrinks with T and stays within the bound T (log N + log P)."""
    target = _cloud(B=1, k=1, N=24, seed=1)
    pred = _cloud(B=1, k=1, N=24, seed=2)
    hard = float(rollout_metrics(pred, target, None, None, corresponds=False)["hd"])
    gaps = []
    for temperature in (0.05, 0.01, 0.002, 0.0004, 0.00008):
        soft = float(hybrid_loss(pred, target, None, None, alpha=0.0, temperature=temperature))
        assert soft <= hard + 1e-12
        assert hard - soft <= temperature * 2 * math.log(24) + 1e-12
        gaps.append(hard - soft)
    assert gaps == sorted(gaps, reverse=True) and gaps[-1] < 0.01 * hard


def test_the_hybrid_is_the_weighted_sum_of_its_two_terms():
    target, pred = _cloud(seed=3), _cloud(seed=4)
    cd = float(hybrid_loss(pred, target, None, None, alpha=1.0, temperature=0.01))
    hd = float(hybrid_loss(pred, target, None, None, alpha=0.0, temperature=0.01))
    mixed = float(hybrid_loss(pred, target, None, None, alpha=0.3, temperature=0.01))
    assert mixed == pytest.approx(0.3 * cd + 0.7 * hd)
    assert hd > cd  # a soft max of the nearest distances is above their mean: the terms differ


def test_padded_points_count_for_nothing():
    target = _flat_cloud(B=1, k=2, N=10)
    pred = _shifted(target, 0.002)
    padded_pred = torch.cat([pred, torch.full((1, 2, 3, 3), 9.0, dtype=torch.float64)], dim=2)
    padded_target = torch.cat([target, torch.full((1, 2, 5, 3), -9.0, dtype=torch.float64)], dim=2)
    pm = torch.tensor([[True] * 10 + [False] * 3])
    tm = torch.tensor([[True] * 10 + [False] * 5]).expand(1, 2, 15)
    for alpha in (1.0, 0.5):
        plain = hybrid_loss(pred, target, None, None, alpha, 0.01)
        masked = hybrid_loss(padded_pred, padded_target, pm, tm, alpha, 0.01)
        assert float(masked) == pytest.approx(float(plain))
    p = padded_pred.clone().requires_grad_(True)
    hybrid_loss(p, padded_target, pm, tm, 0.5, 0.01).backward()
    assert torch.isfinite(p.grad).all() and float(p.grad[:, :, 10:].abs().max()) == 0.0


def test_a_larger_error_costs_more_at_every_weight():
    target = _flat_cloud()
    for alpha in (0.0, 0.5, 1.0):
        costs = [float(hybrid_loss(_shifted(target, s), target, None, None, alpha, 0.01)) for s in (0.001, 0.003, 0.006)]
        assert costs == sorted(costs) and costs[0] < costs[-1]


def test_bad_weight_and_bad_groups_are_refused():
    cloud = _cloud()
    with pytest.raises(ValueError, match="alpha"):
        hybrid_loss(cloud, cloud, None, None, alpha=1.5, temperature=0.01)
    with pytest.raises(ValueError, match="groups"):
        hybrid_loss(cloud, cloud, None, None, 0.5, 0.01, groups=torch.zeros(2, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="correspondence"):
        correspondence_loss(cloud, cloud[:, :, :8], None, None)


def test_correspondence_loss_is_the_mean_distance_to_each_own_target():
    target = _cloud()
    pred = target.clone()
    pred[..., 2] += 0.003  # every particle 3 mm above its own target
    pred[0, :, 0, 2] += 1.0  # ... but one far off, masked out below
    mask = torch.ones(2, 16, dtype=torch.bool)
    mask[0, 0] = False
    assert float(correspondence_loss(pred, target, mask, None)) == pytest.approx(0.003, rel=1e-6)
    unmasked = float(correspondence_loss(pred, target, None, None))
    assert unmasked == pytest.approx((0.003 * 15 / 16 + 1.003 / 16 + 0.003) / 2, rel=1e-6)
    p = target.clone().requires_grad_(True)
    correspondence_loss(p, target, None, None).backward()  # all at distance 0
    assert torch.isfinite(p.grad).all()


def test_rollout_metrics_average_the_steps_and_leave_out_mse_without_correspondence():
    target = _flat_cloud(B=1, k=2, N=8)
    pred = target.clone()
    pred[0, 1, :, 0] += 0.004  # step 0 exact, step 1 off by 4 mm
    metrics = rollout_metrics(pred, target, None, None, corresponds=True)
    assert float(metrics["cd"][0]) == pytest.approx((0.0 + 2 * 0.004) / 2)
    assert float(metrics["mse"][0]) == pytest.approx((0.0 + 0.004**2) / 2)
    assert "mse" not in rollout_metrics(pred, target, None, None, corresponds=False)
