"""`pf datagen` / `pf data`: generation, resume after a killed run, checksums, the contact sheet."""

import signal
import subprocess
import time

import numpy as np
import pytest

from services.sim import dataset as ds
from services.sim.datagen import DatagenConfig, episode_seed, generate
from services.sim.episode import EpisodeConfig, run_episode
from tests.conftest import pf_command, spawn, wait_until, REPO


def test_generate_in_process_with_two_workers(tmp_path):
    man = generate(DatagenConfig("box_pushing", episodes=4, out=str(tmp_path), workers=2, frames=5), progress=False)
    assert [e["file"] for e in man["episodes"]] == [ds.episode_filename(i) for i in range(4)]
    assert [e["split"] for e in man["episodes"]] == ["train", "train", "val", "test"]
    assert ds.verify_dataset(tmp_path) == []
    # the file equals a direct run with the recorded seed: same seed, same episode
    e = man["episodes"][2]
    assert e["seed"] == episode_seed(0, 2)
    direct, _ = run_episode("box_pushing", e["seed"], EpisodeConfig(frames=5))
    assert np.array_equal(ds.read_episode(tmp_path / e["file"]).points, direct.points)


def test_resume_refuses_a_different_dataset(tmp_path):
    generate(DatagenConfig("box_pushing", episodes=1, out=str(tmp_path), frames=3), progress=False)
    with pytest.raises(ValueError, match="different dataset"):
        generate(DatagenConfig("box_pushing", episodes=1, out=str(tmp_path), frames=4), progress=False)


def test_config_validation():
    with pytest.raises(ValueError, match="episodes"):
        DatagenConfig("rope", episodes=0, out="x")
    with pytest.raises(ValueError, match="unknown task"):
        DatagenConfig("juggling", episodes=1, out="x")


def test_killed_datagen_resumes_without_partial_episodes(tmp_path):
    out = tmp_path / "ds"
    args = ("datagen", "--task", "rope", "--episodes", "6", "--out", str(out), "--frames", "12",
            "--workers", "2", "--no-progress")
    proc = spawn(*args)
    try:
        # kill it hard once some, but not all, episodes are done (mid-episode for the others); "done" is what the
        # manifest lists: on a loaded machine the parent can record an episode well after its file is in place
        def recorded() -> int:
            return len(ds.load_manifest(out)["episodes"]) if (out / "manifest.json").exists() else 0
        assert wait_until(lambda: recorded() >= 1, 120), proc.stdout.read()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    # its workers follow it (forked children share its command line)
    assert wait_until(lambda: subprocess.run(["pgrep", "-f", str(out)], capture_output=True).returncode == 1, 10)
    done_before = {e["file"] for e in ds.load_manifest(out)["episodes"]}
    assert 1 <= len(done_before) < 6
    rerun = subprocess.run(pf_command(*args), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    man = ds.load_manifest(out)
    assert [e["file"] for e in man["episodes"]] == [ds.episode_filename(i) for i in range(6)]
    assert not list(out.glob(".*.tmp"))
    assert ds.verify_dataset(out) == []
    # an episode finished after the kill equals a clean run of its seed
    late = next(e for e in man["episodes"] if e["file"] not in done_before)
    direct, _ = run_episode("rope", late["seed"], EpisodeConfig(frames=12))
    assert np.array_equal(ds.read_episode(out / late["file"]).points, direct.points)
    check = subprocess.run(pf_command("data", "check", str(out)), cwd=REPO, capture_output=True, text=True)
    assert check.returncode == 0 and "ok: 6 episodes" in check.stdout


def test_data_check_fails_on_corruption_and_show_draws(tmp_path):
    generate(DatagenConfig("cloth", episodes=2, out=str(tmp_path), frames=3), progress=False)
    sheet = tmp_path / "sheet.png"
    shown = subprocess.run(pf_command("data", "show", str(tmp_path), "--out", str(sheet), "--frames", "3"),
                           cwd=REPO, capture_output=True, text=True)
    assert shown.returncode == 0, shown.stderr
    assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and sheet.stat().st_size > 10_000
    f = tmp_path / ds.episode_filename(1)
    f.write_bytes(f.read_bytes()[:-100])
    check = subprocess.run(pf_command("data", "check", str(tmp_path)), cwd=REPO, capture_output=True, text=True)
    assert check.returncode == 1 and "episode_000001.h5: sha256 mismatch" in check.stdout


def test_generate_with_rendering_stores_the_calibrated_pair(tmp_path):
    man = generate(DatagenConfig("box_pushing", episodes=1, out=str(tmp_path), frames=2, render=True,
                                 width=96, height=64), progress=False)
    ep = ds.read_episode(tmp_path / man["episodes"][0]["file"])
    assert ep.render.left.shape == (2, 64, 96, 3) and ep.render.segmentation.dtype == np.int32
    assert ep.render.K[0, 2] == pytest.approx(47.5) and ep.render.baseline == pytest.approx(0.12)
    assert 1 in np.unique(ep.render.segmentation)   # the box is in view
    assert ds.read_episode(tmp_path / man["episodes"][0]["file"], render=False).render is None


def test_a_failing_episode_is_reported_and_the_rest_written(tmp_path, monkeypatch):
    from services.sim import datagen as dg
    import services.sim.episode as episode_mod
    real = episode_mod.run_episode
    bad_seed = episode_seed(0, 1)

    def flaky(task, seed, *a, **k):
        if seed == bad_seed:
            raise FloatingPointError("diverged")
        return real(task, seed, *a, **k)

    monkeypatch.setattr(episode_mod, "run_episode", flaky)
    with pytest.raises(dg.EpisodeFailures, match="seed .*diverged"):
        generate(DatagenConfig("box_pushing", episodes=3, out=str(tmp_path), frames=3), progress=False)
    assert [e["file"] for e in ds.load_manifest(tmp_path)["episodes"]] == ["episode_000000.h5", "episode_000002.h5"]


def test_rendering_workers_after_rendering_in_this_process(tmp_path):
    """Rendering here first, then with two workers: forked workers would deadlock in OpenGL."""
    generate(DatagenConfig("box_pushing", episodes=1, out=str(tmp_path / "a"), frames=2, render=True,
                           width=48, height=32), progress=False)
    man = generate(DatagenConfig("box_pushing", episodes=2, out=str(tmp_path / "b"), frames=2, render=True,
                                 width=48, height=32, workers=2), progress=False)
    assert len(man["episodes"]) == 2 and ds.verify_dataset(tmp_path / "b") == []


def test_a_held_out_evaluation_set_puts_its_episodes_in_the_test_split(tmp_path):
    """`pf eval` reads only the test split: --val-fraction 0 --test-fraction 0.7 makes a set that is nearly all test."""
    out = tmp_path / "held"
    proc = subprocess.run(pf_command("datagen", "--task", "rope", "--episodes", "4", "--out", str(out), "--frames", "3",
                                     "--val-fraction", "0", "--test-fraction", "0.7", "--no-progress"),
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    man = ds.load_manifest(out)
    assert [e["split"] for e in man["episodes"]] == ["train", "test", "test", "test"]
    assert man["settings"]["test_fraction"] == 0.7 and man["settings"]["val_fraction"] == 0.0
    bad = subprocess.run(pf_command("datagen", "--task", "rope", "--episodes", "4", "--out", str(tmp_path / "bad"),
                                    "--val-fraction", "0.5", "--test-fraction", "0.5", "--no-progress"),
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "val_fraction + test_fraction" in bad.stderr
