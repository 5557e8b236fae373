"""Checkpoint round trip (bit-exact) and the served WorldModel API."""

import numpy as np
import pytest
import torch

from services.worldmodel import registry
from services.worldmodel.checkpoint import (FORMAT, load_world_model, make_checkpoint, read_checkpoint,
                                            save_checkpoint)
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig


@pytest.fixture()
def ckpt_path(tmp_path):
    torch.manual_seed(0)
    net = ParticleFormer(ParticleFormerConfig(materials=(1, 2), action_dim=3, d_model=32, n_heads=2))
    torch.nn.init.normal_(net.f_pred[-1].weight, std=0.3)
    net.norm.set([0.1, 0.2, 0.0], 0.15, 0.012, 0.004)
    ck = make_checkpoint(net, name="pf-test", kind="particleformer", arch="particleformer", task="box_pushing",
                         dataset={"manifest_sha256": "ab" * 32}, metrics={"val_cd": 0.01})
    return save_checkpoint(tmp_path / "m.pt", ck), net


def test_round_trip_is_bit_exact(ckpt_path):
    path, net = ckpt_path
    ck = read_checkpoint(path)
    assert ck["format"] == FORMAT and ck["materials"] == {1: "rigid", 2: "granular"}
    assert ck["normalization"]["pos_scale"] == pytest.approx(0.15)
    assert ck["git_revision"] and ck["dataset"]["manifest_sha256"] == "ab" * 32
    for k, v in net.state_dict().items():
        assert torch.equal(ck["state_dict"][k], v), k
    wm = load_world_model(path)
    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(4, 30, 3)).astype(np.float32)
    mat = np.array([1, 2] * 15, np.uint8)
    ee = rng.uniform(size=(4, 5, 3)).astype(np.float32)
    arm = np.zeros(5, np.uint8)
    act = rng.normal(size=(4, 6, 3)).astype(np.float32) * 0.01
    out = wm.rollout(pts, mat, ee, arm, act)
    with torch.no_grad():
        ref = net.eval().rollout(torch.from_numpy(pts), torch.from_numpy(mat), torch.from_numpy(ee),
                                 torch.from_numpy(arm), torch.from_numpy(act))
    assert isinstance(out, torch.Tensor) and out.shape == (4, 6, 30, 3)
    assert torch.equal(out, ref)
    # Save the loaded model again: identical tensors again.
    ck2 = make_checkpoint(wm.net, name="pf-test", kind="particleformer", arch="particleformer")
    for k, v in ck["state_dict"].items():
        assert torch.equal(ck2["state_dict"][k], v)


def test_world_model_attributes_and_broadcast_state(ckpt_path):
    wm = load_world_model(ckpt_path[0], device="cpu")
    assert (wm.name, wm.kind, wm.materials, wm.action_dim) == ("pf-test", "particleformer", [1, 2], 3)
    assert wm.card()["metrics"] == {"val_cd": 0.01}
    pts = torch.rand(1, 10, 3)
    act = torch.randn(8, 3, 3) * 0.01
    out = wm.rollout(pts, torch.ones(10, dtype=torch.uint8), torch.rand(1, 2, 3), torch.zeros(2, dtype=torch.uint8), act)
    assert out.shape == (8, 3, 10, 3)
    one = wm.rollout(pts, torch.ones(10, dtype=torch.uint8), torch.zeros(2, 3),
                     torch.zeros(2, dtype=torch.uint8), act[:1])
    assert one.shape == (1, 3, 10, 3)


def test_world_model_rejects_bad_inputs(ckpt_path):
    wm = load_world_model(ckpt_path[0])
    pts, mat, ee, arm = torch.rand(2, 10, 3), torch.ones(10, dtype=torch.uint8), torch.rand(2, 2, 3), torch.zeros(2)
    act = torch.zeros(2, 3, 3)
    with pytest.raises(ValueError, match="width 6"):
        wm.rollout(pts, mat, ee, arm, torch.zeros(2, 3, 6))
    with pytest.raises(ValueError, match="material"):
        wm.rollout(pts, torch.full((10,), 4, dtype=torch.uint8), ee, arm, act)
    with pytest.raises(ValueError, match="ee_arm"):
        wm.rollout(pts, mat, ee, torch.ones(2), act)
    with pytest.raises(ValueError, match="batch"):
        wm.rollout(torch.rand(3, 10, 3), mat, ee, arm, act)
    with pytest.raises(ValueError, match="finite"):
        wm.rollout(pts * float("nan"), mat, ee, arm, act)


def test_foreign_or_missing_files_raise(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_world_model(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_world_model(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="format"):
        load_world_model(tmp_path / "other.pt")


def test_registry_knows_kinds_and_rejects_unknown():
    assert registry.model_kind("particleformer-cd").alpha == 1.0
    assert registry.model_kind("particleformer-cd").arch == "particleformer"
    with pytest.raises(ValueError, match="unknown model kind"):
        registry.model_kind("mlp")
    with pytest.raises(ValueError, match="unknown architecture"):
        registry.build_network("mlp", {})
    net = registry.build_network("particleformer", {"materials": [1], "action_dim": 3, "d_model": 16, "n_heads": 2})
    assert isinstance(net, ParticleFormer)
