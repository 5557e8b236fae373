"""Geometry against an independent brute-force reference and scipy's directed Hausdorff."""

import numpy as np
import pytest
import torch
from scipy.spatial.distance import directed_hausdorff

from services.common import geometry as g


def _random_batch(rng, b=4, n=37, k=23, pad=True):
    a = rng.normal(size=(b, n, 3)).astype(np.float32) * 0.1 + 0.4
    c = rng.normal(size=(b, k, 3)).astype(np.float32) * 0.1 + 0.4
    ma = np.ones((b, n), bool)
    mb = np.ones((b, k), bool)
    if pad:
        for i in range(b):
            ma[i, rng.integers(1, n) :] = False
            mb[i, rng.integers(1, k) :] = False
        a[~ma] = 0.0  # padded slots hold junk-but-finite values
        c[~mb] = 7.0
    return a, c, ma, mb


def _brute(a, c):
    """Nearest-neighbour distances by explicit loops over float64 pairs."""
    d = np.sqrt(((a[:, None, :].astype(np.float64) - c[None, :, :]) ** 2).sum(-1))
    return d.min(1), d.min(0)


@pytest.mark.parametrize("pad", [False, True])
def test_chamfer_hausdorff_match_brute_force_and_scipy(pad):
    rng = np.random.default_rng(0)
    a, c, ma, mb = _random_batch(rng, pad=pad)
    ta, tc, tma, tmb = map(torch.from_numpy, (a, c, ma, mb))
    cd = g.chamfer(ta, tc, tma, tmb).numpy()
    hd = g.hausdorff(ta, tc, tma, tmb).numpy()
    cd2, hd2 = g.chamfer_hausdorff(ta, tc, tma, tmb)
    for i in range(a.shape[0]):
        ai, ci = a[i][ma[i]], c[i][mb[i]]
        d_ab, d_ba = _brute(ai, ci)
        assert cd[i] == pytest.approx(d_ab.mean() + d_ba.mean(), rel=1e-5, abs=1e-6)
        ref_hd = directed_hausdorff(ai, ci)[0] + directed_hausdorff(ci, ai)[0]
        assert hd[i] == pytest.approx(ref_hd, rel=1e-5, abs=1e-6)
    np.testing.assert_allclose(cd2.numpy(), cd, rtol=1e-6)
    np.testing.assert_allclose(hd2.numpy(), hd, rtol=1e-6)


def test_identical_clouds_give_zero_and_far_clouds_match_reference():
    rng = np.random.default_rng(1)
    a = torch.from_numpy(rng.uniform(size=(3, 50, 3)).astype(np.float32))
    assert torch.allclose(g.chamfer(a, a), torch.zeros(3), atol=1e-6)
    assert torch.allclose(g.hausdorff(a, a), torch.zeros(3), atol=1e-6)
    # Far apart (centring keeps the matmul form accurate): compare with float64 brute force.
    far = a + torch.tensor([5.0, -3.0, 0.0])
    for i in range(3):
        d_ab, d_ba = _brute(a[i].numpy(), far[i].numpy())
        assert float(g.chamfer(a, far)[i]) == pytest.approx(d_ab.mean() + d_ba.mean(), rel=1e-5)
        assert float(g.hausdorff(a, far)[i]) == pytest.approx(d_ab.max() + d_ba.max(), rel=1e-5)


def test_single_target_cloud_broadcasts_over_batch():
    rng = np.random.default_rng(2)
    a = torch.from_numpy(rng.normal(size=(5, 20, 3)).astype(np.float32))
    goal = torch.from_numpy(rng.normal(size=(1, 30, 3)).astype(np.float32))
    cd = g.chamfer(a, goal)
    ref = torch.stack([g.chamfer(a[i : i + 1], goal)[0] for i in range(5)])
    assert torch.allclose(cd, ref)


def test_soft_hausdorff_approaches_exact_from_below_as_temperature_falls():
    rng = np.random.default_rng(3)
    a, c, ma, mb = map(torch.from_numpy, _random_batch(rng))
    exact = g.hausdorff(a, c, ma, mb)
    gaps = []
    for t in (1.0, 0.1, 0.01, 0.001, 0.0001):
        soft = g.soft_hausdorff(a, c, ma, mb, temperature=t)
        assert torch.all(soft <= exact + 1e-6)
        n = ma.sum(1).double().log() + mb.sum(1).double().log()
        assert torch.all(soft.double() >= exact.double() - t * n - 1e-6)
        gaps.append(float((exact - soft).abs().max()))
    assert all(x >= y - 1e-7 for x, y in zip(gaps, gaps[1:]))
    assert gaps[-1] < 1e-3 and gaps[0] > 10 * gaps[-1]


def test_soft_hausdorff_large_temperature_tends_to_chamfer():
    rng = np.random.default_rng(4)
    a, c, ma, mb = map(torch.from_numpy, _random_batch(rng))
    soft = g.soft_hausdorff(a, c, ma, mb, temperature=100.0)
    assert torch.allclose(soft, g.chamfer(a, c, ma, mb), rtol=1e-3)


@pytest.mark.parametrize("offset", [0.0, 1e-7, 100.0])
def test_gradients_finite_for_coincident_near_and_far_clouds(offset):
    rng = np.random.default_rng(5)
    base = torch.from_numpy(rng.uniform(size=(2, 40, 3)).astype(np.float32))
    a = base.clone().requires_grad_(True)
    b = (base + offset).clone().requires_grad_(True)
    loss = (g.chamfer(a, b) + g.soft_hausdorff(a, b, temperature=0.01) + g.hausdorff(a, b)).sum()
    loss.backward()
    assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()
    if offset == 100.0:
        assert a.grad.abs().sum() > 0


def test_chamfer_gradient_matches_finite_difference():
    torch.manual_seed(0)
    a = torch.rand(1, 15, 3, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 12, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: g.chamfer(x, b), (a,), eps=1e-7, atol=1e-5)
    assert torch.autograd.gradcheck(
        lambda x: g.soft_hausdorff(x, b, temperature=0.05), (a,), eps=1e-7, atol=1e-5
    )


def test_mse_with_mask():
    a = torch.zeros(2, 4, 3)
    b = torch.zeros(2, 4, 3)
    b[0, :, 0] = 1.0  # every error 1
    b[1, 0, :] = 2.0  # error 12 on the first point only
    mask = torch.tensor([[True] * 4, [True, True, False, False]])
    np.testing.assert_allclose(g.mse(a, b, mask).numpy(), [1.0, 6.0])
    np.testing.assert_allclose(g.mse(a, b).numpy(), [1.0, 3.0])


def test_bad_inputs_raise_value_error():
    a = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match="batch sizes"):
        g.chamfer(a, torch.zeros(3, 5, 3))
    with pytest.raises(ValueError, match="mask_a"):
        g.chamfer(a, a, mask_a=torch.zeros(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="temperature"):
        g.soft_hausdorff(a, a, temperature=0.0)
    with pytest.raises(ValueError, match="shape"):
        g.mse(a, torch.zeros(2, 4, 3))
