"""Every task builds, settles and runs a short episode with sane physics; episodes are deterministic."""

import numpy as np
import pytest

from services.sim import episode as episode_mod
from services.sim.dataset import CLOTH, END_EFFECTOR, ROPE
from services.sim.episode import EpisodeConfig, run_episode
from services.sim.tasks import TASKS, get_task

FRAMES = 8
STRAIN_LIMIT = {ROPE: 0.02, CLOTH: 0.06}   # largest edge strain allowed per flex material


@pytest.mark.parametrize("task", sorted(TASKS))
def test_task_episode_is_physically_sane(task):
    ep, health = run_episode(task, seed=11, config=EpisodeConfig(frames=FRAMES))
    T, N, _ = ep.points.shape
    assert T == FRAMES and 100 <= N <= 600
    assert np.isfinite(ep.points).all() and np.isfinite(ep.tool_points).all()
    assert health.max_penetration < 0.003, f"penetration {health.max_penetration * 1000:.2f} mm"
    flex = [m for m in (ROPE, CLOTH) if m in get_task(task).materials]
    limit = min([STRAIN_LIMIT[m] for m in flex], default=1e-6)
    assert health.max_strain <= limit, f"edge strain {health.max_strain:.4f}"
    assert health.off_table == 0
    assert END_EFFECTOR not in ep.material and set(ep.material.tolist()) == set(get_task(task).materials)
    for obj in ep.objects:  # 100-300 particles per object
        assert 80 <= (ep.object_id == obj["id"]).sum() <= 300, obj
    # tool points move by their arm's action (translation only)
    for j, arm in enumerate(ep.tool_arm):
        moved = ep.tool_points[1:, j] - ep.tool_points[:-1, j]
        np.testing.assert_allclose(moved, ep.actions[:, 3 * arm:3 * arm + 3], atol=2e-4)
    np.testing.assert_allclose(ep.ee_pose[1:, :, :3] - ep.ee_pose[:-1, :, :3],
                               ep.actions.reshape(FRAMES - 1, -1, 3), atol=2e-4)
    # the tool interacts: some object particle moves
    assert np.linalg.norm(ep.points[-1] - ep.points[0], axis=1).max() > 0.003


def test_same_seed_same_episode_different_seed_differs():
    a, _ = run_episode("rope", seed=5, config=EpisodeConfig(frames=6))
    b, _ = run_episode("rope", seed=5, config=EpisodeConfig(frames=6))
    c, _ = run_episode("rope", seed=6, config=EpisodeConfig(frames=6))
    assert np.array_equal(a.points, b.points) and np.array_equal(a.actions, b.actions)
    assert not np.allclose(a.points[0], c.points[0])


def test_settled_cache_does_not_change_episodes():
    cfg = EpisodeConfig(frames=4)
    episode_mod._SETTLED.clear()
    fresh, _ = run_episode("granular", seed=3, config=cfg)
    assert episode_mod._SETTLED   # the pile was cached
    again, _ = run_episode("granular", seed=3, config=cfg)
    assert np.array_equal(fresh.points, again.points)


def test_unknown_task_names_the_known_ones():
    with pytest.raises(ValueError, match="box_pushing"):
        get_task("juggling")
