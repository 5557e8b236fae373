"""Data-parallel training: two real gloo processes on loopback take the optimizer steps one process
takes on the same global batch; `pf train` under torchrun writes checkpoints that one process
evaluates and resumes, with the figures of an uninterrupted one-process run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from services.sim.datagen import DatagenConfig, generate
from services.worldmodel import distributed
from services.worldmodel.checkpoint import read_checkpoint
from services.worldmodel.data import load_split
from services.worldmodel.distributed import Replicas
from services.worldmodel.registry import get_arch
from services.worldmodel.train import TrainConfig, make_optimizer, train, train_step
from tests.conftest import REPO, free_port

NET = {"d_model": 32, "n_heads": 2}
K, BATCH, STEPS = 2, 8, 2


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    """Five real simulated box-pushing episodes of 8 frames (3 train, 1 val, 1 test)."""
    out = tmp_path_factory.mktemp("box_pushing")
    generate(DatagenConfig("box_pushing", episodes=5, out=str(out), frames=8), progress=False)
    return out


def _steps(data: str, replicas: Replicas) -> dict:
    """Seeded network, ``STEPS`` optimizer steps of ``train_step`` on this process's shards."""
    torch.set_num_threads(1)
    windows = load_split(data, "train", K)
    torch.manual_seed(0)
    arch = get_arch("particleformer")
    net = arch.net_cls(arch.config_cls(**NET, materials=tuple(windows.materials), action_dim=windows.action_dim))
    net.norm.set(**windows.normalization())
    cfg = TrainConfig(k=K, batch_size=BATCH, net=NET, warmup_steps=0, lr=3e-3)
    model = distributed.replicate(net, replicas, torch.device("cpu"))
    opt, sched = make_optimizer(net, cfg)
    gen = torch.Generator().manual_seed(0)
    losses = [train_step(model, opt, sched, windows, cfg, gen, replicas) for _ in range(STEPS)]
    return {"losses": losses, "grads": {n: p.grad.clone() for n, p in net.named_parameters()},
            "params": {n: p.detach().clone() for n, p in net.named_parameters()}}


def _rank(rank: int, world: int, port: int, data: str, out: str) -> None:
    """One spawned process: join the gloo group on loopback, take the steps, save the figures."""
    torch.distributed.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                                         world_size=world)
    try:
        torch.save(_steps(data, Replicas(rank, world, rank, world)), Path(out) / f"rank{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()


def test_two_gloo_processes_take_the_steps_one_process_takes(data_dir, tmp_path):
    one = _steps(str(data_dir), Replicas())
    torch.multiprocessing.spawn(_rank, args=(2, free_port(), str(data_dir), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    for r in ranks:
        assert r["losses"] == pytest.approx(one["losses"], rel=1e-5)
        for name, g in one["grads"].items():
            torch.testing.assert_close(r["grads"][name], g, rtol=1e-4, atol=1e-7, msg=name)
        for name, p in one["params"].items():
            torch.testing.assert_close(r["params"][name], p, rtol=1e-5, atol=1e-6, msg=name)
    # the replicas are one network (DDP averaged the gradients), and the steps moved it
    for name, p in ranks[0]["params"].items():
        assert torch.equal(p, ranks[1]["params"][name]), name
    assert one["losses"][0] != one["losses"][1]


def test_shards_split_the_one_process_batch(data_dir):
    windows = load_split(data_dir, "train", K)
    full = windows.sample(BATCH, torch.Generator().manual_seed(3))
    parts = [windows.sample(BATCH, torch.Generator().manual_seed(3), (r, 2)) for r in range(2)]
    assert all(p.obj_x.shape[0] == BATCH // 2 for p in parts)
    assert torch.equal(torch.cat([p.obj_x for p in parts]), full.obj_x)
    assert torch.equal(torch.cat([p.target for p in parts]), full.target)
    assert not torch.equal(parts[0].target, parts[1].target)
    with pytest.raises(ValueError, match="split"):
        windows.sample(7, torch.Generator(), (0, 2))


def test_replicas_from_torchrun_environment():
    assert not distributed.from_env({}).enabled
    assert not distributed.from_env({"WORLD_SIZE": "1", "RANK": "0"}).enabled
    r = distributed.from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"})
    assert (r.rank, r.world_size, r.local_rank, r.local_world_size, r.is_main) == (3, 4, 1, 2, False)
    assert r.shard == (3, 4) and r.local_batch(32) == 8
    assert r.default_threads() == max(1, distributed.available_cores() // 2)
    with pytest.raises(ValueError, match="multiple of 4"):
        r.local_batch(30)
    with pytest.raises(ValueError, match="RANK"):
        distributed.from_env({"WORLD_SIZE": "2"})
    with pytest.raises(ValueError, match="rank"):
        Replicas(rank=2, world_size=2)
    assert distributed.resolve_device("cpu", r) == torch.device("cpu")


def _torchrun(*args: str) -> subprocess.CompletedProcess:
    pf = Path(sys.executable).with_name("pf")  # the console script, as `torchrun ... $(which pf) train`
    assert pf.is_file(), pf
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(free_port()), str(pf), *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)


def _log(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "log.jsonl").read_text().splitlines()]


def test_torchrun_pf_train_writes_checkpoints_one_process_evaluates_and_resumes(data_dir, tmp_path):
    from services.worldmodel.evaluation.metrics import EvalConfig
    from services.worldmodel.evaluation.runner import run_eval

    out = tmp_path / "two"
    args = ("train", "--task", "box_pushing", "--data", str(data_dir), "--out", str(out), "--epochs", "2",
            "--steps-per-epoch", "3", "--batch-size", str(BATCH), "--k", str(K), "--d-model", "32", "--n-heads", "2",
            "--no-progress")
    # interrupted: the time budget runs out after epoch 1 (rank 0 decides, both processes stop)
    first = _torchrun(*args, "--max-minutes", "0.0001")
    assert first.returncode == 0, first.stderr[-3000:]
    assert "time budget" in first.stderr and "2 processes, 4 windows each" in first.stderr
    assert read_checkpoint(out / "last.pt")["training_state"]["epoch"] == 1 and len(_log(out)) == 1
    second = _torchrun(*args)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resuming particleformer from epoch 1" in second.stderr
    printed = [line for line in second.stdout.splitlines() if "model.pt" in line]
    assert len(printed) == 1 and "epochs 2" in printed[0]  # rank 1 prints nothing

    # the uninterrupted one-process run of the same configuration gives the same figures
    last = read_checkpoint(out / "last.pt")
    cfg = TrainConfig(**{**last["train_config"], "max_minutes": 0.0})
    ref = train(data_dir, tmp_path / "one", cfg, progress=False, replicas=Replicas())
    two_log = _log(out)
    assert [h["epoch"] for h in two_log] == [1, 2]
    for a, b in zip(two_log, ref.history):
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-5)
        assert a["val_loss"] == pytest.approx(b["val_loss"], rel=1e-5)
    # same checkpoint format: same keys, bare parameter names, same training state layout
    mine = read_checkpoint(tmp_path / "one" / "last.pt")
    assert set(last) == set(mine) and set(last["training_state"]) == set(mine["training_state"])
    assert list(last["state_dict"]) == list(mine["state_dict"])
    assert not any(k.startswith("module.") for k in last["state_dict"])
    for name, v in mine["state_dict"].items():
        torch.testing.assert_close(last["state_dict"][name], v, rtol=1e-5, atol=1e-6, msg=name)

    # one process evaluates the 2-process model and resumes the 2-process run (and vice versa agree)
    results = run_eval("box_pushing", data_dir, [out / "model.pt"], tmp_path / "eval", EvalConfig(k=K),
                       figures=False, progress=False)
    assert results["models"][0]["metrics"]["windows"] > 0
    assert results["models"][0]["metrics"]["step1"]["cd"] > 0
    more = TrainConfig(**{**cfg.__dict__, "epochs": 3})
    resumed = train(data_dir, out, more, progress=False, replicas=Replicas())
    continued = train(data_dir, tmp_path / "one", more, progress=False, replicas=Replicas())
    assert resumed.resumed_from_epoch == 2 and [h["epoch"] for h in resumed.history] == [1, 2, 3]
    assert resumed.history[-1]["train_loss"] == pytest.approx(continued.history[-1]["train_loss"], rel=1e-5)
