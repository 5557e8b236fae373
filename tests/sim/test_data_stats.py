"""`pf data stats`: the share of k-step windows in which each material moves, against numpy."""

import json
import subprocess
import sys

import numpy as np
import pytest

from services.sim import dataset as ds
from services.sim.stats import MOVE_THRESHOLD_M, centroid_shifts, dataset_stats, stats_table


def _direct(folder, k):
    """{material name: {split: (moving, windows)}} from read_episode and a loop over windows."""
    out: dict = {}
    for e in ds.load_manifest(folder)["episodes"]:
        ep = ds.read_episode(folder / e["file"], render=False)
        for code in np.unique(ep.material):
            c = ep.points[:, ep.material == code].astype(np.float64).mean(1)
            for t in range(ep.n_frames - k):
                moved = int(np.linalg.norm(c[t + k] - c[t]) > MOVE_THRESHOLD_M)
                for split in ("all", e["split"]):
                    m, w = out.setdefault(ds.MATERIAL_NAMES[int(code)], {}).get(split, (0, 0))
                    out[ds.MATERIAL_NAMES[int(code)]][split] = (m + moved, w + 1)
    return out


def _check(stats, direct):
    assert set(stats["materials"]) == set(direct)
    for name, per in direct.items():
        for split, (moving, windows) in per.items():
            got = stats["materials"][name][split]
            assert (got["moving"], got["windows"]) == (moving, windows), (name, split)
            assert got["share"] == pytest.approx(moving / windows)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Five short rope_sweeping episodes from `pf datagen` (rope + grains; 3 train, 1 val, 1 test)."""
    out = tmp_path_factory.mktemp("stats") / "rope_sweeping"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "datagen", "--task", "rope_sweeping", "--episodes",
                           "5", "--frames", "14", "--seed", "3", "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out


def test_pf_data_stats_json_matches_a_direct_numpy_computation(generated):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "data", "stats", str(generated), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)
    assert stats["task"] == "rope_sweeping" and stats["k"] == 5 and stats["threshold_m"] == MOVE_THRESHOLD_M
    assert set(stats["materials"]) == {"rope", "granular"}
    assert stats["materials"]["rope"]["all"]["windows"] == 5 * (14 - 5)
    _check(stats, _direct(generated, 5))
    assert stats["materials"]["rope"]["all"]["moving"] > 0  # the grippers drive the rope


def test_pf_data_stats_prints_the_shares_per_material_and_split(generated):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "data", "stats", str(generated), "--k", "3"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    stats = dataset_stats(generated, k=3)
    assert proc.stdout == stats_table(stats)
    lines = proc.stdout.splitlines()
    assert "| material | all | train | val | test |" in lines
    rope = stats["materials"]["rope"]["test"]
    row = next(ln for ln in lines if ln.startswith("| rope |"))
    assert f"{100 * rope['share']:.1f} % ({rope['moving']} of {rope['windows']})" in row
    _check(stats, _direct(generated, 3))


def test_stats_count_windows_across_the_threshold(tmp_path):
    # one material that moves 2 mm per frame for 6 frames then stops: 5-step windows move 10, 8, 6, 4, 2 mm ...
    T, N = 12, 4
    step = np.r_[np.full(6, 0.002), np.zeros(T - 7)]
    x = np.r_[0.0, np.cumsum(step)]
    pts = np.zeros((T, N, 3), np.float32)
    pts[:, :, 0] = x[:, None]
    lengths = centroid_shifts(pts, np.full(N, ds.RIGID, np.uint8), 5)[ds.RIGID]
    assert lengths == pytest.approx([0.010, 0.010, 0.008, 0.006, 0.004, 0.002, 0.0], abs=1e-6)
    assert int((lengths > MOVE_THRESHOLD_M).sum()) == 4
    assert len(centroid_shifts(pts[:5], np.full(N, ds.RIGID, np.uint8), 5)[ds.RIGID]) == 0


def test_pf_data_stats_refuses_a_folder_without_manifest(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "data", "stats", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "pf data stats" in proc.stderr
