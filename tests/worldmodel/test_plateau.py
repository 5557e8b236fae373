"""The no-motion plateau rule of `pf eval all`: judged on validation, a stuck run is set aside and
the next seed trained."""

import json

import pytest
import torch

from services.worldmodel import toy
from services.worldmodel.checkpoint import read_checkpoint, save_checkpoint
from services.worldmodel.data import load_split
from services.worldmodel.evaluation.pipeline import PipelineConfig, _train_kind, plateau_check
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig
from services.worldmodel.train import TrainConfig, evaluate, evaluate_no_motion, train

SMALL = {"d_model": 32, "n_heads": 2}


def test_an_untrained_model_scores_exactly_nothing_moves(toy_dir):
    val = load_split(toy_dir, "val", k=3)
    idx = torch.arange(len(val))
    net = ParticleFormer(ParticleFormerConfig(materials=(1,), **SMALL))  # zero-initialised output
    net.norm.set(**load_split(toy_dir, "train", k=3).normalization())
    model, still = evaluate(net, val, idx, 0.5, 0.01), evaluate_no_motion(val, idx, 0.5, 0.01)
    for key in ("loss", "cd", "hd", "mse"):
        assert model[key] == pytest.approx(still[key], rel=1e-5), key
    assert still["mse"] > 0  # the toy particles do move


def test_the_check_tells_a_model_that_learned_from_one_that_did_not(toy_dir, tmp_path):
    torch.set_num_threads(1)
    common = dict(k=3, epochs=3, steps_per_epoch=30, batch_size=16, warmup_steps=10, net=SMALL)
    learned = train(toy_dir, tmp_path / "learned", TrainConfig(lr=3e-3, **common), progress=False)
    frozen = train(toy_dir, tmp_path / "frozen", TrainConfig(lr=1e-9, **common), progress=False)
    ok, stuck = plateau_check(learned.model_path, toy_dir, 0.02), plateau_check(frozen.model_path, toy_dir, 0.02)
    assert not ok["stuck"] and ok["gain"] > 0.2, ok
    assert stuck["stuck"] and abs(stuck["gain"]) < 0.01, stuck
    # the same windows as training's validation: the figure pf train recorded is the one recomputed
    recorded = read_checkpoint(learned.model_path)["metrics"]["val_no_motion_loss"]
    ck = read_checkpoint(learned.model_path)
    del ck["metrics"]["val_no_motion_loss"]  # as in checkpoints from before it was recorded
    save_checkpoint(tmp_path / "old.pt", ck)
    assert plateau_check(tmp_path / "old.pt", toy_dir, 0.02)["no_motion_val_loss"] == pytest.approx(recorded)


def test_a_stuck_run_is_set_aside_and_the_next_seed_trained_once(toy_dir, tmp_path):
    # lr 1e-9: every run stays where it started, on the plateau
    cfg = PipelineConfig(out=str(tmp_path / "res"), data_dir=str(tmp_path), models_dir=str(tmp_path / "models"),
                         seeds=2, train_args=("--epochs", "1", "--steps-per-epoch", "2", "--batch-size", "4", "--k",
                                              "2", "--threads", "1", "--lr", "1e-9", "--net", "d_model=16"))
    mdir = tmp_path / "models" / "toy" / "particleformer"
    cmds: list[dict] = []
    command, record = _train_kind(cfg, toy.TASK, "particleformer", toy_dir, mdir, cmds)
    trains = [c["command"] for c in cmds]
    assert len(trains) == 2 and "--seed" not in trains[0] and trains[1].endswith("--seed 1 --restart")
    assert command == trains[1].removesuffix(" --restart")
    assert read_checkpoint(mdir / "model.pt")["train_config"]["seed"] == 1
    aside = mdir / "plateau" / "seed0"
    assert read_checkpoint(aside / "model.pt")["train_config"]["seed"] == 0
    assert (aside / "log.jsonl").exists() and not (mdir / "plateau" / "seed1").exists()
    assert record["kept_seed"] == 1 and [r["seed"] for r in record["runs"]] == [0, 1]
    assert [r["dir"] for r in record["runs"]] == ["plateau/seed0", "."] and all(r["stuck"] for r in record["runs"])
    json.dumps(record)  # goes into the card as it is

    again: list[dict] = []
    command2, record2 = _train_kind(cfg, toy.TASK, "particleformer", toy_dir, mdir, again)
    assert again == [] and command2 == command and record2 == record  # the kept seed is reused, not retrained
