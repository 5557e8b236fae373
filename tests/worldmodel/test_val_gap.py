"""bench/val_gap.py: the per-epoch validation gap between the hybrid loss and its ablation."""

import importlib.util
import json
from pathlib import Path

import pytest

SPEC = importlib.util.spec_from_file_location("val_gap", Path(__file__).parents[2] / "bench" / "val_gap.py")
val_gap = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(val_gap)


def _log(path: Path, rows: list[dict]) -> None:
    path.mkdir(parents=True)
    lines = [json.dumps({"epoch": 0, "step": 0, "train_loss": 1.0})]  # a row without validation
    lines += [json.dumps(r) for r in rows]
    (path / "log.jsonl").write_text("\n".join(lines) + "\n")


def test_gap_is_the_hybrid_over_the_ablation_on_epochs_both_reached(tmp_path, capsys):
    _log(tmp_path / "t" / "particleformer", [{"epoch": 1, "val_cd": 0.01, "val_hd": 0.03},
                                             {"epoch": 2, "val_cd": 0.01, "val_hd": 0.02},
                                             {"epoch": 3, "val_cd": 0.01, "val_hd": 0.01}])
    _log(tmp_path / "t" / "particleformer-cd", [{"epoch": 1, "val_cd": 0.02, "val_hd": 0.02},
                                                {"epoch": 2, "val_cd": 0.01, "val_hd": 0.01}])
    gap = val_gap.gap_percent(tmp_path, "t")
    assert list(gap) == [1, 2]
    assert gap[1] == pytest.approx(0.0)
    assert gap[2] == pytest.approx(50.0)
    assert val_gap.main(["t", "--models-dir", str(tmp_path), "--from-epoch", "1"]) == 0
    assert "| t | 1:+0.0 2:+50.0 | +0.0 | +50.0 | +50.0 |" in capsys.readouterr().out


def test_a_missing_log_is_reported_not_raised(tmp_path, capsys):
    assert val_gap.main(["nothing", "--models-dir", str(tmp_path)]) == 0
    assert "missing log" in capsys.readouterr().out


def test_a_preset_compares_a_presets_pair_and_not_the_default_folders(tmp_path, capsys):
    _log(tmp_path / "t" / "particleformer", [{"epoch": 1, "val_cd": 0.01, "val_hd": 0.01}])
    _log(tmp_path / "t" / "particleformer-cd", [{"epoch": 1, "val_cd": 0.01, "val_hd": 0.01}])
    _log(tmp_path / "t" / "particleformer-cpu", [{"epoch": 1, "val_cd": 0.01, "val_hd": 0.02}])
    _log(tmp_path / "t" / "particleformer-cd-cpu", [{"epoch": 1, "val_cd": 0.01, "val_hd": 0.03}])
    assert val_gap.gap_percent(tmp_path, "t") == {1: pytest.approx(0.0)}
    assert val_gap.gap_percent(tmp_path, "t", "cpu") == {1: pytest.approx(-25.0)}
    assert val_gap.main(["t", "--models-dir", str(tmp_path), "--from-epoch", "1", "--preset", "cpu"]) == 0
    assert "| t | 1:-25.0 | -25.0 | -25.0 | -25.0 |" in capsys.readouterr().out
