"""ParticleFormer network: set semantics, padding, attention weights, tool motion, config checks."""

import pytest
import torch

from services.worldmodel.model import ParticleFormer, ParticleFormerConfig


def _net(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = ParticleFormerConfig(materials=(1, 3), action_dim=6, d_model=32, n_heads=4, **kw)
    net = ParticleFormer(cfg).eval()
    # Non-zero output layer (it starts at zero = identity dynamics) so the tests see real outputs.
    torch.nn.init.normal_(net.f_pred[-1].weight, std=0.5)
    net.norm.set([0.3, 0.0, 0.05], 0.2, 0.01, 0.01)
    return net


def _scene(B=3, N=20, M=6, H=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, N, 3, generator=g) * 0.3
    mat = torch.tensor([1, 3] * (N // 2), dtype=torch.uint8)
    tool = torch.rand(B, M, 3, generator=g) * 0.3
    arm = torch.tensor([0, 1] * (M // 2), dtype=torch.uint8)
    act = (torch.rand(B, H, 6, generator=g) - 0.5) * 0.02
    return x, mat, tool, arm, act


def test_rollout_shape_and_object_permutation_equivariance():
    net = _net()
    x, mat, tool, arm, act = _scene()
    with torch.no_grad():
        out = net.rollout(x, mat, tool, arm, act)
        assert out.shape == (3, 4, 20, 3)
        perm = torch.randperm(20, generator=torch.Generator().manual_seed(3))
        out_p = net.rollout(x[:, perm], mat[perm], tool, arm, act)
        torch.testing.assert_close(out_p, out[:, :, perm], rtol=1e-5, atol=1e-6)
        tperm = torch.randperm(6, generator=torch.Generator().manual_seed(4))
        out_t = net.rollout(x, mat, tool[:, tperm], arm[tperm], act)
        torch.testing.assert_close(out_t, out, rtol=1e-5, atol=1e-6)


def test_padding_masks_give_the_same_result_as_unpadded_scenes():
    net = _net()
    x, mat, tool, arm, act = _scene(B=2)
    with torch.no_grad():
        small = net.rollout(x[:1, :12], mat[:12], tool[:1, :4], arm[:4], act[:1])
        xp = x.clone()
        xp[0, 12:] = 5.0  # junk in padded slots must not leak into real particles
        tp = tool.clone()
        tp[0, 4:] = -3.0
        om = torch.ones(2, 20, dtype=torch.bool)
        om[0, 12:] = False
        tm = torch.ones(2, 6, dtype=torch.bool)
        tm[0, 4:] = False
        mat_b = mat.expand(2, -1)
        padded = net.rollout(xp, mat_b, tp, arm.expand(2, -1), act, obj_mask=om, tool_mask=tm)
        torch.testing.assert_close(padded[0, :, :12], small[0], rtol=1e-5, atol=1e-6)
        full = net.rollout(x[1:], mat, tool[1:], arm, act[1:])
        torch.testing.assert_close(padded[1], full[0], rtol=1e-5, atol=1e-6)


def test_attention_weights_path_matches_fused_path_and_respects_mask():
    net = _net()
    x, mat, tool, arm, act = _scene(B=2)
    onehot = net.material_onehot(mat)
    u = act[:, 0, :3].unsqueeze(1).expand(-1, 6, -1)
    om = torch.ones(2, 20, dtype=torch.bool)
    om[1, 15:] = False
    with torch.no_grad():
        fused = net.step(x, onehot, tool, u, obj_mask=om)
        explicit, weights = net.step(x, onehot, tool, u, obj_mask=om, need_weights=True)
    torch.testing.assert_close(explicit, fused, rtol=1e-5, atol=1e-6)
    assert len(weights) == 3 and weights[0].shape == (2, 4, 26, 26)
    torch.testing.assert_close(weights[0].sum(-1), torch.ones(2, 4, 26))
    assert float(weights[2][1, :, :, 15:20].abs().max()) == 0.0


def test_untrained_network_predicts_no_motion_and_tool_moves_by_its_arm():
    torch.manual_seed(0)
    net = ParticleFormer(ParticleFormerConfig(materials=(1,), action_dim=3, d_model=16, n_heads=2)).eval()
    x = torch.rand(2, 10, 3)
    with torch.no_grad():
        out = net.rollout(x, torch.ones(10, dtype=torch.uint8), torch.rand(2, 3, 3),
                          torch.zeros(3, dtype=torch.uint8), torch.full((2, 5, 3), 0.01))
    torch.testing.assert_close(out, x.unsqueeze(1).expand(-1, 5, -1, -1))


def test_tool_motion_reaches_objects():
    net = _net()
    x, mat, tool, arm, act = _scene(B=1, H=1)
    with torch.no_grad():
        a = net.rollout(x, mat, tool, arm, act)
        b = net.rollout(x, mat, tool, arm, act * 3)
    assert float((a - b).abs().max()) > 1e-5


def test_unknown_material_and_bad_action_width_raise():
    net = _net()
    x, mat, tool, arm, act = _scene()
    bad = mat.clone()
    bad[0] = 2
    with pytest.raises(ValueError, match=r"material codes \[2\]"):
        net.rollout(x, bad, tool, arm, act)
    with pytest.raises(ValueError, match="action_dim"):
        net.rollout(x, mat, tool, arm, act[..., :3])


@pytest.mark.parametrize("field,value", [("d_model", 30), ("action_dim", 4), ("materials", ()), ("dropout", 1.0),
                                          ("materials", (0, 1)), ("n_layers", 0)])
def test_config_validation_names_field(field, value):
    kw = {"materials": (1,), "d_model": 32, "n_heads": 4, field: value}
    with pytest.raises(ValueError, match=field if field != "d_model" else "d_model"):
        ParticleFormerConfig(**kw)


def test_training_through_the_fused_kernel_gives_the_plain_attention_loss_and_gradients():
    from services.worldmodel.layers import tool_motion, unroll
    from services.worldmodel.losses import hybrid_loss

    x, mat, tool, arm, act = _scene(B=4, H=5)
    target = x.unsqueeze(1) + 0.01 * torch.randn(4, 5, 20, 3, generator=torch.Generator().manual_seed(7))
    results = []
    for plain in (False, True):
        net = _net().train()

        def step(xx, oh, tx, tu, om, tm, net=net, plain=plain):
            return net.step(xx, oh, tx, tu, obj_mask=om, tool_mask=tm, need_weights=True)[0] if plain else \
                net.step(xx, oh, tx, tu, obj_mask=om, tool_mask=tm)

        pred = unroll(step, x, net.material_onehot(mat), tool, tool_motion(act, arm))
        loss = hybrid_loss(pred, target, None, None, 0.5, 0.01, smooth=0.003)
        loss.backward()
        results.append((float(loss), {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}))
    (fused_loss, fused_grads), (plain_loss, plain_grads) = results
    assert fused_loss == pytest.approx(plain_loss, rel=1e-5)
    assert fused_grads.keys() == plain_grads.keys() and len(fused_grads) > 10
    for name in fused_grads:
        torch.testing.assert_close(fused_grads[name], plain_grads[name], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("arch", ["particleformer", "gbnd", "rigid"])
def test_an_inference_rollout_in_chunks_gives_the_whole_batch_result(arch):
    """Chunks of 2 samples (11 windows: the last chunk short) with per-sample materials, arms and padding
    masks give the one-chunk rollout; while autograd records, the batch is never split."""
    from services.sim import dataset as ds
    from services.worldmodel.gbnd import GBND, GBNDConfig

    if arch == "gbnd":
        torch.manual_seed(0)
        net = GBND(GBNDConfig(materials=(1, 3), action_dim=6, d_effect=16, d_hidden=16, top_k=4, max_dist=0.2)).eval()
        torch.nn.init.normal_(net.predictor[-1].weight, std=0.5)
        net.norm.set([0.3, 0.0, 0.05], 0.2, 0.01, 0.01)
    else:
        net = _net(rigid_points=4 if arch == "rigid" else 0)
    x, mat, tool, arm, act = _scene(B=11)
    if arch == "rigid":
        mat = torch.tensor([ds.RIGID] * 12 + [3] * 8, dtype=torch.uint8)
    om = torch.ones(11, 20, dtype=torch.bool)
    om[3, 15:] = False
    tm = torch.ones(11, 6, dtype=torch.bool)
    tm[7, 4:] = False
    mat_b, arm_b = mat.expand(11, -1).clone(), arm.expand(11, -1).clone()
    mat_b[5, :2] = 3  # another mix of materials in one sample
    with torch.no_grad():
        net.inference_chunk_tokens = 0
        whole = net.rollout(x, mat_b, tool, arm_b, act, om, tm)
        net.inference_chunk_tokens = 2 * (20 + 6)  # two samples a chunk
        assert net.chunk_samples(x, tool) == 2
        chunked = net.rollout(x, mat_b, tool, arm_b, act, om, tm)
        one_material = net.rollout(x, mat, tool, arm, act)  # (N,) and (M,) codes shared by every sample
        net.inference_chunk_tokens = 0
        torch.testing.assert_close(one_material, net.rollout(x, mat, tool, arm, act), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(chunked, whole, rtol=1e-5, atol=1e-6)
    net.inference_chunk_tokens = 2 * (20 + 6)
    assert net.chunk_samples(x, tool) == 11  # autograd on: one chunk, the graph stays whole
    with torch.no_grad():
        assert net.chunk_samples(x, tool) == 2
        net.inference_chunk_tokens = 1  # fewer tokens than one sample has: one sample a chunk
        assert net.chunk_samples(x, tool) == 1


def test_an_inference_rollout_splits_the_batch_into_chunks_of_equal_size():
    """64 samples of 67 tokens (64 particles and 3 tool points, the planner's subset) under 4096 tokens a chunk:
    two chunks of 32, not 61 and a 3-sample chunk that costs nearly a full one's per-op overhead."""
    net = _net()
    x, tool = torch.zeros(64, 64, 3), torch.zeros(64, 3, 3)
    net.inference_chunk_tokens = 4096
    with torch.no_grad():
        assert net.chunk_samples(x, tool) == 32
        assert net.chunk_samples(x[:61], tool[:61]) == 61  # one chunk when it fits
        assert net.chunk_samples(torch.zeros(130, 64, 3), torch.zeros(130, 3, 3)) == 44  # 3 chunks: 44, 44, 42
