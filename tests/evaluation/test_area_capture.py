"""bench/area_capture.py: the share of the grains' motion a model predicts along the planner's area sweeps.

MuJoCo as the model captures all of it, a model that moves nothing none, and one that moves the grains
half as far as they go half: the figure that ties the model's gap to the area sweep's closed loop.
"""

import importlib.util
from pathlib import Path

from services.planner.dynamics import LocalDynamics
from services.sim.area import AREA_LAYOUT
from services.sim.oracle import SimOracle
from services.sim.simulator import Simulator

SPEC = importlib.util.spec_from_file_location("area_capture", Path(__file__).parents[2] / "bench" / "area_capture.py")
area_capture = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(area_capture)

SEED = 200  # the first choice seed; its world has a reachable disc


def test_mujoco_captures_all_of_the_motion_a_still_model_none_and_a_half_model_half():
    sim = Simulator("rope_sweeping", SEED, layout=AREA_LAYOUT)
    truth = LocalDynamics(SimOracle(sim.world, max_step=sim.max_step))

    def still(state, actions):
        return state.points.expand(actions.shape[0], actions.shape[1], -1, -1).clone()

    def half(state, actions):
        full = truth(state, actions)
        return state.points + 0.5 * (full - state.points)

    rows = []
    got = area_capture.capture({"truth": truth, "still": still, "half": half}, [SEED], out=rows.append)
    assert abs(got["truth"] - 1.0) < 1e-3, got
    assert got["still"] == 0.0
    assert abs(got["half"] - 0.5) < 1e-3, got
    assert len(rows) == 3 and rows[2].startswith(f"| {SEED} |")  # header, rule, one seed
    assert float(rows[2].split("|")[2]) > 0.1  # MuJoCo moved the grains (cm): the sweeps touch them
