"""GBND baseline: graph construction against brute force, set semantics, padding, toy learning."""

import dataclasses

import pytest
import torch

from services.worldmodel.gbnd import GBND, GBNDConfig, build_graph
from services.worldmodel.registry import build_network, model_kind


def _edges(graph, b):
    """Set of (receiver, sender) pairs of sample b."""
    s, m = graph.senders[b], graph.mask[b]
    return {(i, int(s[i, e])) for i in range(s.shape[0]) for e in range(s.shape[1]) if m[i, e]}


def _brute_edges(obj, tool, om, tm, top_k, max_dist, tool_edges="knn"):
    """Edges of one sample by the published rule, written as plain loops."""
    x = torch.cat([obj, tool]).double()
    valid = torch.cat([om, tm]).tolist()
    N, S = obj.shape[0], obj.shape[0] + tool.shape[0]
    edges = set()
    for i in range(S):
        if not valid[i]:
            continue
        if tool_edges == "all" and i >= N:
            continue
        cands = []
        for j in range(S):
            if not valid[j] or (i >= N and j >= N):
                continue
            if tool_edges == "all" and j >= N:
                continue
            cands.append((float((x[i] - x[j]).norm()), j))
        cands.sort()
        edges |= {(i, j) for d, j in cands[:top_k] if d < max_dist}
        if tool_edges == "all":
            edges |= {(i, j) for j in range(N, S) if valid[j]}
    return edges


def _cloud(B, N, M, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, N, 3, generator=g) * 0.2, torch.rand(B, M, 3, generator=g) * 0.2


@pytest.mark.parametrize("top_k,max_dist", [(1, 0.1), (5, 0.05), (10, 0.08), (15, 0.3), (40, 1.0)])
@pytest.mark.parametrize("tool_edges", ["knn", "all"])
def test_graph_matches_brute_force_radius_and_topk_with_padding(top_k, max_dist, tool_edges):
    B, N, M = 3, 24, 5
    obj, tool = _cloud(B, N, M, seed=top_k)
    om = torch.ones(B, N, dtype=torch.bool)
    om[1, 17:] = False
    om[2, ::3] = False
    tm = torch.ones(B, M, dtype=torch.bool)
    tm[1, 3:] = False
    obj[1, 17:] = 0.1  # padded slots sit among real particles: they must still get no edges
    g = build_graph(obj, tool, om, tm, top_k, max_dist, tool_edges)
    for b in range(B):
        want = _brute_edges(obj[b], tool[b], om[b], tm[b], top_k, max_dist, tool_edges)
        assert _edges(g, b) == want
    counts = g.mask.sum(-1)
    if tool_edges == "knn":
        assert int(counts.max()) <= top_k  # never more than top_k incoming edges


def test_graph_radius_and_topk_each_bind():
    # A line of particles 1 cm apart: the radius alone and top-k alone each cut the neighbourhood.
    obj = torch.stack([torch.arange(10.0) * 0.01, torch.zeros(10), torch.zeros(10)], 1)[None]
    tool = torch.tensor([[[0.5, 0.0, 0.0]]])
    g = build_graph(obj, tool, None, None, top_k=10, max_dist=0.015, tool_edges="knn")
    assert _edges(g, 0) >= {(4, 3), (4, 4), (4, 5)} and (4, 6) not in _edges(g, 0)
    assert int(g.mask[0, 4].sum()) == 3 and int(g.mask[0, 10].sum()) == 0  # far tool point: no edges
    g = build_graph(obj, tool, None, None, top_k=2, max_dist=1.0, tool_edges="knn")
    assert {j for i, j in _edges(g, 0) if i == 4} in ({4, 3}, {4, 5})
    assert (10, 9) in _edges(g, 0) and not any(i >= 10 and j >= 10 for i, j in _edges(g, 0))


def _net(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = GBNDConfig(materials=(1, 3), action_dim=6, d_effect=32, d_hidden=32, top_k=6, max_dist=0.12, **kw)
    net = GBND(cfg).eval()
    torch.nn.init.normal_(net.predictor[-1].weight, std=0.5)  # it starts at zero (identity dynamics)
    net.norm.set([0.1, 0.1, 0.1], 0.1, 0.01, 0.01)
    return net


def _scene(B=3, N=20, M=6, H=4, seed=1):
    obj, tool = _cloud(B, N, M, seed)
    g = torch.Generator().manual_seed(seed + 7)
    mat = torch.tensor([1, 3] * (N // 2), dtype=torch.uint8)
    arm = torch.tensor([0, 1] * (M // 2), dtype=torch.uint8)
    act = (torch.rand(B, H, 6, generator=g) - 0.5) * 0.02
    return obj, mat, tool, arm, act


@pytest.mark.parametrize("tool_edges", ["knn", "all"])
def test_rollout_is_permutation_equivariant_over_objects_and_tools(tool_edges):
    net = _net(tool_edges=tool_edges)
    x, mat, tool, arm, act = _scene()
    with torch.no_grad():
        out = net.rollout(x, mat, tool, arm, act)
        assert out.shape == (3, 4, 20, 3)
        assert (out[:, -1] - x).abs().max() > 1e-4  # the net really moves particles
        perm = torch.randperm(20, generator=torch.Generator().manual_seed(3))
        torch.testing.assert_close(net.rollout(x[:, perm], mat[perm], tool, arm, act), out[:, :, perm],
                                   rtol=1e-5, atol=1e-6)
        tperm = torch.randperm(6, generator=torch.Generator().manual_seed(4))
        torch.testing.assert_close(net.rollout(x, mat, tool[:, tperm], arm[tperm], act), out, rtol=1e-5, atol=1e-6)


def test_padding_masks_give_the_same_result_as_unpadded_scenes():
    net = _net()
    x, mat, tool, arm, act = _scene(B=2)
    with torch.no_grad():
        small = net.rollout(x[:1, :12], mat[:12], tool[:1, :4], arm[:4], act[:1])
        xp, tp = x.clone(), tool.clone()
        xp[0, 12:] = x[0, :8] + 1e-3  # junk right next to real particles must not leak into them
        tp[0, 4:] = x[0, :2]
        om = torch.ones(2, 20, dtype=torch.bool)
        om[0, 12:] = False
        tm = torch.ones(2, 6, dtype=torch.bool)
        tm[0, 4:] = False
        padded = net.rollout(xp, mat.expand(2, -1), tp, arm.expand(2, -1), act, obj_mask=om, tool_mask=tm)
        torch.testing.assert_close(padded[0, :, :12], small[0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(padded[1], net.rollout(x[1:], mat, tool[1:], arm, act[1:])[0],
                                   rtol=1e-5, atol=1e-6)


def test_graph_is_rebuilt_every_step_and_tool_reaches_objects_only_through_edges():
    net = _net()
    x = torch.zeros(1, 2, 3)
    x[0, 1, 0] = 0.5  # particle 1 is far from everything
    tool = torch.tensor([[[0.2, 0.0, 0.0]]])
    act = torch.zeros(1, 3, 6)
    act[0, :, 0] = -0.07  # the tool walks to particle 0: no edge at step 1, an edge from step 2 on
    mat = torch.tensor([1, 1], dtype=torch.uint8)
    arm = torch.tensor([0], dtype=torch.uint8)
    with torch.no_grad():
        moved = net.rollout(x, mat, tool, arm, act)
        still = net.rollout(x, mat, tool, arm, torch.zeros_like(act))
    # Step 1 sees the same graph (tool 0.2 m away, beyond max_dist) and the same node inputs except
    # the tool's own motion, which cannot reach particle 0 without an edge.
    torch.testing.assert_close(moved[:, 0], still[:, 0])
    assert (moved[0, 2, 0] - still[0, 2, 0]).abs().max() > 1e-5  # in reach after two steps
    torch.testing.assert_close(moved[0, :, 1], still[0, :, 1])  # particle 1 never connects


def test_unknown_material_and_bad_action_width_raise():
    net = _net()
    x, mat, tool, arm, act = _scene()
    with pytest.raises(ValueError, match="unknown"):
        net.rollout(x, torch.full((20,), 4, dtype=torch.uint8), tool, arm, act)
    with pytest.raises(ValueError, match="width"):
        net.rollout(x, mat, tool, arm, act[..., :3])


@pytest.mark.parametrize("field,value", [("top_k", 0), ("max_dist", 0.0), ("max_dist", float("inf")),
                                         ("tool_edges", "some"), ("n_prop", 0), ("action_dim", 4),
                                         ("materials", ())])
def test_config_validation_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        GBNDConfig(**{field: value})


def test_registered_and_config_round_trips():
    cfg = GBNDConfig(materials=(2, 3), top_k=5, max_dist=0.03, tool_edges="all")
    net = build_network("gbnd", dataclasses.asdict(cfg))
    assert isinstance(net, GBND) and net.cfg == cfg
    assert model_kind("gbnd").arch == "gbnd"


def test_tiny_gbnd_learns_the_toy_dynamics(tmp_path):
    from services.worldmodel import toy
    from services.worldmodel.checkpoint import load_world_model
    from services.worldmodel.data import load_split
    from services.worldmodel.train import TrainConfig, evaluate, train

    torch.set_num_threads(1)
    data = toy.write_dataset(tmp_path / "toy", episodes=10, frames=12, mode="attached", per_side=3, tool_points=6)
    # Objects wired to every tool point (the published connect_tools_all): with CI-sized training the
    # k-NN graph needs many more steps, since the push reaches far particles only through others.
    cfg = TrainConfig(kind="gbnd", k=2, batch_size=8, epochs=3, steps_per_epoch=100, lr=3e-3, warmup_steps=10,
                      val_windows=32, device="cpu", net={"d_effect": 32, "d_hidden": 32, "n_prop": 2, "top_k": 8,
                                                         "max_dist": 0.2, "tool_edges": "all"})
    result = train(data, tmp_path / "run", cfg, progress=False)
    wm = load_world_model(result.model_path)
    assert wm.kind == "gbnd" and wm.net.cfg.top_k == 8
    val = load_split(data, "val", 2)
    idx = torch.arange(len(val))
    trained = evaluate(wm.net, val, idx, cfg.alpha, cfg.temperature)
    fresh = build_network("gbnd", dataclasses.asdict(wm.net.cfg))  # identity dynamics: nothing moves
    fresh.norm.load_state_dict(wm.net.norm.state_dict())
    baseline = evaluate(fresh, val, idx, cfg.alpha, cfg.temperature)
    # Observed ratio ~0.3 (identity = 1); ParticleFormer reaches ~0.01 on the same budget.
    assert trained["mse"] < 0.6 * baseline["mse"], (trained, baseline)
    assert trained["cd"] < baseline["cd"]
