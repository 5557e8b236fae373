"""rope_sweeping's two layouts, its sweeping policy, and a rope that cannot fling the grains.

The train layout puts the rope among the grains (the paper's training scenes), the test layout puts the
grains in a patch on one side (the unseen scene of the closed loop, and every rope_sweeping world before
layouts existed). A held rope pulled apart past its length used to fight the grasps and throw grains a
metre in one control period; the simulated arms now keep the grippers within the rope's length.
"""

import dataclasses

import numpy as np
import pytest

from services.sim.dataset import GRANULAR, ROPE
from services.sim.episode import EpisodeConfig, make_world, off_table, run_episode
from services.sim.simulator import Simulator
from services.sim.tasks import ROPE_MAX_SPREAD, get_task
from services.sim.world import TABLE_CENTER, TABLE_HALF

SEEDS = (3, 11, 27)
#: the planner's largest step per axis (`pf planner --max-step`, 2 cm a period)
PLANNER_MAX_STEP = 0.02


def _sides(world) -> tuple[int, int]:
    """How many grains lie on each side of the line through the two grippers."""
    pos = world.tool_pos()
    axis = (pos[0] - pos[1])[:2] / np.linalg.norm((pos[0] - pos[1])[:2])
    normal = np.array([-axis[1], axis[0]])
    ahead = (world.particles()[world.material == GRANULAR][:, :2] - pos.mean(0)[:2]) @ normal
    return int((ahead > 0).sum()), int((ahead < 0).sum())


@pytest.mark.parametrize("seed", SEEDS)
def test_train_layout_has_grains_on_both_sides_of_the_rope(seed):
    world, _, _ = make_world("rope_sweeping", seed, layout="train")
    front, back = _sides(world)
    assert front >= 25 and back >= 25, (front, back)
    # and none under the rope: every grain clears the rope's centreline by more than a grain's radius
    rope = world.particles()[world.material == ROPE]
    grains = world.particles()[world.material == GRANULAR]
    gap = np.linalg.norm(grains[:, None, :2] - rope[None, :, :2], axis=2).min()
    assert gap > 0.006, gap


@pytest.mark.parametrize("seed", SEEDS)
def test_test_layout_has_the_grains_on_one_side(seed):
    world, _, _ = make_world("rope_sweeping", seed, layout="test")
    assert min(_sides(world)) == 0


def test_test_layout_is_the_world_the_simulator_and_old_files_use():
    sim = Simulator("rope_sweeping", 5)
    test, _, _ = make_world("rope_sweeping", 5, layout="test")
    np.testing.assert_array_equal(sim.world.particles(), test.particles())
    train, _, _ = make_world("rope_sweeping", 5, layout="train")
    assert not np.allclose(train.particles(), test.particles())


def test_a_task_with_one_layout_builds_the_same_scene_for_both():
    a, _, _ = make_world("box_pushing", 4, layout="train")
    b, _, _ = make_world("box_pushing", 4, layout="test")
    np.testing.assert_array_equal(a.particles(), b.particles())
    with pytest.raises(ValueError, match="train, test"):
        get_task("box_pushing").scene(np.random.default_rng(0), "sideways")


def test_train_episodes_move_the_grains_and_record_their_layout(tmp_path):
    ep, health = run_episode("rope_sweeping", seed=8, config=EpisodeConfig(frames=16, layout="train"))
    assert ep.layout == "train" and health.off_table == 0
    centroid = ep.points[:, ep.material == GRANULAR].mean(1)
    assert np.linalg.norm(centroid[-1] - centroid[0]) > 0.005  # the sweep moved the pile, not only the rope
    from services.sim.dataset import read_episode, write_episode
    assert read_episode(write_episode(tmp_path / "e.h5", ep)).layout == "train"
    box, _ = run_episode("box_pushing", seed=8, config=EpisodeConfig(frames=3, layout="train"))
    assert read_episode(write_episode(tmp_path / "b.h5", box)).layout == "test"  # one layout: the files as before


def _drive(sim: Simulator, actions) -> tuple[float, float, int, float]:
    """Apply per-arm ``actions(t, pos)`` -> (2, 3); returns (largest grain step, largest rope step, most
    particles off the table, widest gripper spread), metres."""
    w = sim.world
    g, r = w.material == GRANULAR, w.material == ROPE
    prev = w.particles()
    grain = rope = spread = 0.0
    off = 0
    for t in range(25):
        for arm, a in zip(sim.arms, actions(t, w.tool_pos())):
            sim.command(arm, "ee_delta", a)
        sim.step()
        now = w.particles()
        grain = max(grain, float(np.linalg.norm(now[g] - prev[g], axis=1).max()))
        rope = max(rope, float(np.linalg.norm(now[r] - prev[r], axis=1).max()))
        off = max(off, off_table(now[g]))
        spread = max(spread, float(np.linalg.norm(np.diff(w.tool_pos()[:, :2], axis=0))))
        prev = now
    return grain, rope, off, spread


@pytest.mark.parametrize("layout", ["train", "test"])
def test_the_planners_largest_steps_sweep_grains_no_faster_than_the_rope(layout):
    """Both grippers at the planner's largest step (2 cm per axis) straight through the grains."""
    sim = Simulator("rope_sweeping", 12, layout=layout)
    grains = sim.world.particles()[sim.world.material == GRANULAR]
    d = grains.mean(0) - sim.world.tool_pos().mean(0)
    d[2] = 0.0
    step = np.clip(d / np.abs(d).max() * PLANNER_MAX_STEP, -PLANNER_MAX_STEP, PLANNER_MAX_STEP)
    grain, rope, off, _ = _drive(sim, lambda t, pos: [step, step])
    assert off == 0
    assert grain > 0.003  # it did sweep them
    assert grain <= 1.1 * rope, (grain, rope)


def test_grippers_pulled_apart_keep_the_rope_whole_and_the_grains_in_place():
    """Each gripper 2 cm a period away from the other: before the limit this flung grains 0.7-1.4 m in
    one period (every seed of 100-105); now the spread stops at the rope's length."""
    sim = Simulator("rope_sweeping", 101, layout="test")
    length = sim.world.spec.meta["length"]

    def apart(t, pos):
        d = pos[0] - pos[1]
        d[2] = 0.0
        d *= PLANNER_MAX_STEP / np.linalg.norm(d)
        return [d, -d]

    grain, rope, off, spread = _drive(sim, apart)
    assert spread <= max(ROPE_MAX_SPREAD, 1.0) * length + 1e-3
    assert off == 0 and grain < 0.005 and rope < 0.03, (grain, rope)
    assert sim.spread_limited > 0


def test_random_planner_steps_never_fling_a_grain():
    rng = np.random.default_rng(0)
    sim = Simulator("rope_sweeping", 102, layout="train")

    def random(t, pos):
        a = rng.uniform(-PLANNER_MAX_STEP, PLANNER_MAX_STEP, (2, 3))
        a[:, 2] = 0.0
        return list(a)

    grain, rope, off, _ = _drive(sim, random)
    assert off == 0 and grain <= 1.1 * rope + 1e-3, (grain, rope)
    assert np.all(np.abs(sim.world.particles()[:, :2] - TABLE_CENTER) < TABLE_HALF)


def _spreads(ep) -> np.ndarray:
    """The grippers' spread in each frame, fractions of the rope's length (T,)."""
    length = (ep.points[0, ep.material == ROPE][1:] - ep.points[0, ep.material == ROPE][:-1])
    rope = np.linalg.norm(length, axis=1).sum()
    return np.linalg.norm(ep.ee_pose[:, 0, :2] - ep.ee_pose[:, 1, :2], axis=1) / rope


def test_the_scoop_policy_bends_the_rope_as_it_drives_and_the_default_does_not():
    """rope_sweeping's `--policy scoop` closes the grippers to 55-80 % of the rope in about half its
    sweeps (the planner's area sweeps carry the grains in the bent rope); the default never closes them
    past 85 %, so the shipped data stays as it was."""
    cfg = EpisodeConfig(frames=30, layout="train")
    scoop, default = [], []
    for seed in (8, 9, 10):
        ep, health = run_episode("rope_sweeping", seed, dataclasses.replace(cfg, policy="scoop"))
        assert health.off_table == 0
        scoop.append(_spreads(ep))
        default.append(_spreads(run_episode("rope_sweeping", seed, cfg)[0]))
    assert min(s.min() for s in default) > 0.8, [s.min() for s in default]
    assert min(s.min() for s in scoop) < 0.7, [s.min() for s in scoop]
    bent = np.concatenate(scoop) < 0.8
    assert 0.1 < bent.mean() < 0.9, bent.mean()


def test_an_unknown_policy_variant_is_refused_with_the_known_ones():
    from services.sim.datagen import DatagenConfig
    with pytest.raises(ValueError, match="scoop"):
        DatagenConfig(task="rope_sweeping", episodes=1, out="x", policy="sideways")
    with pytest.raises(ValueError, match="none"):
        DatagenConfig(task="box_pushing", episodes=1, out="x", policy="scoop")
