"""Dense ground-truth surfaces (`World.surface_points`): on the objects, moving with them, stored with renders."""

import numpy as np
import pytest

from services.sim import dataset as ds
from services.sim.episode import EpisodeConfig, make_world, run_episode
from services.sim.world import box_face_grid


def test_box_face_grid_tiles_every_face_evenly():
    half = np.array([0.04, 0.03, 0.02])
    pts = box_face_grid(half, 0.005)
    on_face = np.isclose(np.abs(pts), half).any(axis=1)
    assert on_face.all() and (np.abs(pts) <= half + 1e-12).all()
    # every point of a fine random sample of the surface has a grid point within one cell diagonal
    rng = np.random.default_rng(0)
    probe = ds_box_surface(half, 2000, rng)
    d = np.linalg.norm(probe[:, None] - pts[None], axis=2).min(axis=1)
    assert d.max() < 0.005 * np.sqrt(2) / 2 + 1e-9
    # all six faces, about area / spacing^2 points
    area = 8 * (half[0] * half[1] + half[0] * half[2] + half[1] * half[2])
    assert abs(len(pts) - area / 0.005**2) < 0.25 * area / 0.005**2


def ds_box_surface(half, n, rng):
    from services.sim.mjcf import box_surface_points

    return box_surface_points(half, n, rng)


def test_box_surface_moves_with_the_box_and_contains_the_particles():
    ep, _ = run_episode("box_pushing", seed=3, config=EpisodeConfig(frames=12))
    world, _, _ = make_world("box_pushing", 3)
    for t in range(ep.actions.shape[0]):
        world.step(ep.actions[t])
    dense, ids = world.surface_points()
    assert (ids == 1).all() and len(dense) > 1000
    parts = world.particles()
    np.testing.assert_allclose(parts, ep.points[-1], atol=1e-5)  # the replay is the episode
    # every tracked particle lies on the dense surface (within a grid cell), and vice versa
    d_pd = np.linalg.norm(parts[:, None] - dense[None], axis=2).min(axis=1)
    assert d_pd.max() < 0.003
    assert np.abs(dense.mean(0) - parts.mean(0)).max() < 0.01


@pytest.mark.parametrize("task,material", [("cloth", ds.CLOTH), ("rope", ds.ROPE)])
def test_flex_surface_spans_the_flex_vertices(task, material):
    world, _, _ = make_world(task, 2)
    dense, ids = world.surface_points()
    tr = next(t for t in world.spec.trackers if t.material == material)
    import mujoco

    fid = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_FLEX, tr.name)
    adr = world._flex_adr[tr.name]
    verts = world.data.flexvert_xpos[adr:adr + int(world.model.flex_vertnum[fid])]
    # the grid reaches the sheet's corners / the rope's ends, and passes within a few mm of every vertex
    d = np.linalg.norm(verts[:, None] - dense[None], axis=2).min(axis=1)
    assert d[0] < 1e-6 and d[-1] < 1e-6 and d.max() < 0.003
    parts = world.particles()
    assert np.linalg.norm(parts[:, None] - dense[None], axis=2).min(axis=1).max() < 0.006


def test_grains_surface_is_the_grain_centres():
    world, _, _ = make_world("granular", 1)
    dense, ids = world.surface_points()
    np.testing.assert_array_equal(dense, world.particles())
    np.testing.assert_array_equal(ids, world.object_id)


def test_surface_round_trips_with_the_render(tmp_path):
    rng = np.random.default_rng(0)
    T, D = 3, 11
    r = ds.Render(left=rng.integers(0, 255, (T, 6, 8, 3)), right=rng.integers(0, 255, (T, 6, 8, 3)),
                  depth=rng.random((T, 6, 8)), segmentation=rng.integers(-1, 2, (T, 6, 8)), K=np.eye(3),
                  baseline=0.12, T_base_cam=np.eye(4), surface=rng.random((T, D, 3)),
                  surface_object_id=np.ones(D))
    ep = ds.Episode(task="box_pushing", seed=0, points=rng.random((T, 5, 3)), material=np.full(5, ds.RIGID),
                    object_id=np.ones(5), objects=[{"id": 1, "name": "box", "material": ds.RIGID}],
                    tool_points=rng.random((T, 2, 3)), tool_arm=np.zeros(2), actions=rng.random((T - 1, 3)),
                    ee_pose=rng.random((T, 1, 7)), render=r)
    back = ds.read_episode(ds.write_episode(tmp_path / "e.h5", ep)).render
    np.testing.assert_array_equal(back.surface, r.surface)
    assert back.surface_object_id.dtype == np.uint16 and (back.surface_object_id == 1).all()
    with pytest.raises(ValueError, match="surface"):
        ds.Render(left=r.left, right=r.right, depth=r.depth, segmentation=r.segmentation, K=r.K, baseline=0.12,
                  T_base_cam=r.T_base_cam, surface=rng.random((T + 1, D, 3)), surface_object_id=np.ones(D))
    with pytest.raises(ValueError, match="together"):
        ds.Render(left=r.left, right=r.right, depth=r.depth, segmentation=r.segmentation, K=r.K, baseline=0.12,
                  T_base_cam=r.T_base_cam, surface=r.surface)
