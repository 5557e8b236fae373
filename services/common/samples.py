"""One small, valid instance of every message type (for `pf bus check` and tests)."""

from __future__ import annotations

import numpy as np

from services.common import messages as m


def snapshot(n: int = 300, m_ee: int = 20, seed: int = 0, scene: str = "demo") -> m.ParticleSnapshot:
    """A two-object snapshot: a rigid box (first half) and a rope (second half). Points (N, 3)."""
    rng = np.random.default_rng(seed)
    half = n // 2
    return m.ParticleSnapshot(
        seq=seed,
        scene=scene,
        points=rng.uniform(-0.2, 0.2, (n, 3)).astype(np.float32),
        material=np.r_[np.full(half, 1), np.full(n - half, 3)].astype(np.uint8),
        object_id=np.r_[np.zeros(half), np.ones(n - half)].astype(np.uint16),
        objects=[m.ObjectInfo(id=0, name="box", material=1), m.ObjectInfo(id=1, name="rope", material=3)],
        ee_points=rng.uniform(-0.2, 0.2, (m_ee, 3)).astype(np.float32),
        source="sim-truth",
    )


def all_messages(seed: int = 0) -> list[m.Message]:
    """One instance of every registered message type."""
    rng = np.random.default_rng(seed)
    snap = snapshot(seed=seed)
    h, w = 36, 64
    cmd = m.RobotCommand(kind="ee_delta", value=np.array([0.01, 0.0, 0.0]), speed=0.1, seq=1)
    msgs: list[m.Message] = [
        m.ObjectInfo(id=3, name="grains", material=2),
        m.StereoFrame(
            seq=1, cam="zed", left=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
            right=rng.integers(0, 255, (h, w, 3), dtype=np.uint8), K=np.eye(3), baseline=0.12,
            T_base_cam=np.eye(4), depth=np.full((h, w), np.inf, np.float32),
            segmentation=np.full((h, w), -1, np.int32),
        ),
        snap,
        m.RolloutRequest(state=snap, actions=rng.normal(0, 0.01, (8, 5, 3)).astype(np.float32),
                         return_=m.RolloutReturn.COST.value, goal=snap.points[:50].copy(), cost_weights={"chamfer": 0.5}),
        m.RolloutReply(model="pf", states=rng.normal(size=(8, 300, 3)).astype(np.float32), compute_s=0.01),
        m.ModelCard(name="pf", kind="particleformer", materials=[0, 1, 3], action_dim=3, max_batch=256,
                    max_horizon=20, max_particles=1024, device="cpu"),
        m.Goal(scene="demo", points=snap.points[:40].copy()),
        m.Plan(seq=1, scene="demo", model="pf", state="planning",
               actions=np.zeros((5, 3), np.float32), cost=0.5, predicted=snap.points.copy()),
        m.RobotState(arm="left", joints=np.zeros(6, np.float32),
                     ee_pose=np.array([0.3, 0, 0.2, 1, 0, 0, 0], np.float32)),
        cmd,
        m.CommandAck(accepted=True, applied=cmd),
        m.SimControl(command="reset", seed=3),
        m.SimStatus(scene="demo", task="box_pushing", frame=0, sim_time=0.0, paused=False,
                    real_time_factor=1.0, arms=["left"]),
        m.Stats(service="perception", instance="x", counters={"frames": 3}, timings={"sgbm": 0.01}),
        m.ErrorReply(code="bad_request", message="example"),
    ]
    missing = set(m.message_types()) - {type(x).NAME for x in msgs}
    assert not missing, f"samples lack {missing}"
    return msgs
