"""`pf rerun`'s entities without a bus: a snapshot, a plan, a goal and a robot state logged into an .rrd and
read back with the Rerun SDK (points, the plan's tool path from the tool's centre, the end-effector pose)."""

from __future__ import annotations

import numpy as np

from services.common import keys, samples
from services.common import messages as m
from services.interop.rerun_live import RerunConfig, RerunLogger, open_stream

SCENE = "demo"


def _read(path) -> dict[str, dict[str, list]]:
    import rerun as rr

    out: dict[str, dict[str, list]] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def test_snapshot_plan_goal_and_pose_are_in_the_recording(tmp_path):
    path = tmp_path / "view.rrd"
    stream = open_stream(RerunConfig(save=str(path)))
    logger = RerunLogger(stream)
    snap = samples.snapshot(n=40, m_ee=4, seed=0, scene=SCENE)
    snap.stamp = 1000.0
    actions = np.full((5, 3), 0.01, np.float32)
    plan = m.Plan(seq=1, scene=SCENE, model="pf", state="planning", actions=actions, cost=0.5,
                  predicted=snap.points[:10].copy(), stamp=1000.05)
    goal = m.Goal(scene=SCENE, points=snap.points[:7].copy(), stamp=1000.06)
    state = m.RobotState(arm="left", joints=np.zeros(6, np.float32),
                         ee_pose=np.array([0.3, 0.1, 0.2, 1, 0, 0, 0], np.float32), stamp=1000.07)
    for key, msg in ((keys.particles(SCENE), snap), (keys.planner_plan(SCENE), plan),
                     (keys.planner_goal(SCENE), goal), (keys.robot_state("left"), state)):
        logger.forward(key, msg.encode(), type(msg).NAME, 0)
    stream.flush()
    stream.disconnect()
    assert logger.logged == 4 and logger.undecodable == 0
    got = _read(path)
    (points,) = got[f"/world/{SCENE}/particles"]["Points3D:positions"]
    np.testing.assert_array_equal(np.asarray(points, np.float32), snap.points)
    assert got[f"/world/{SCENE}/particles"]["stamp"] and got[f"/world/{SCENE}/particles"]["seq"]
    (predicted,) = got[f"/world/{SCENE}/predicted"]["Points3D:positions"]
    assert len(predicted) == 10
    ((strip,),) = got[f"/world/{SCENE}/plan"]["LineStrips3D:strips"]
    centre = snap.ee_points.mean(axis=0)
    np.testing.assert_allclose(strip[0], centre, atol=1e-6)  # the tool path starts at the tool
    np.testing.assert_allclose(strip[-1], centre + actions.sum(axis=0), atol=1e-6)
    (goal_points,) = got[f"/world/{SCENE}/goal"]["Points3D:positions"]
    assert len(goal_points) == 7
    (translation,) = got["/world/ee_left"]["Transform3D:translation"]
    np.testing.assert_allclose(np.reshape(translation, 3), [0.3, 0.1, 0.2], atol=1e-6)


def test_a_payload_that_does_not_decode_is_counted(tmp_path):
    stream = open_stream(RerunConfig(save=str(tmp_path / "bad.rrd")))
    logger = RerunLogger(stream)
    logger.forward(keys.particles(SCENE), b"\x81\xa1v\x01", "ParticleSnapshot", 0)
    stream.flush()
    stream.disconnect()
    assert (logger.logged, logger.undecodable) == (0, 1)
