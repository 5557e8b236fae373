"""How much of the grains' motion a model predicts along the planner's own area sweeps.

    python bench/area_capture.py [--first-seed 200] [--goals 12] [--horizon 5] CHECKPOINT [CHECKPOINT ...]

For each area goal of the rope_sweeping test layout (``services.sim.area``, the goals
``bench/closed_loop.py --goal area`` plans for; seeds without a reachable disc are skipped), from
the world's start: the goal's bend-and-carry proposals (``services.planner.sweeping``, the paths
MPPI is given beside its random samples) are rolled out by each model and by MuJoCo itself
(``SimOracle``). "captured" is the interaction metric of ``pf eval`` on those paths: the predicted
grains' centroid shift projected on MuJoCo's, summed over the paths, over the sum of MuJoCo's
shift lengths (0: the model moves no grain, 1: as far as they go). A model can capture the
grains in the training data's sweeps and not in these, which are what the planner ranks.
"""

from __future__ import annotations

import argparse
import logging

import torch

from services.common.messages import GRANULAR
from services.planner.config import CostConfig
from services.planner.costs import goal_cost
from services.planner.dynamics import LocalDynamics
from services.planner.state import PlanState
from services.sim.area import AREA_LAYOUT, area_goal
from services.sim.oracle import SimOracle
from services.sim.simulator import Simulator
from services.worldmodel.checkpoint import load_world_model

MAX_STEP = 0.02  # the planner's largest step per axis (m per period), as rope_sweeping plans


def centroid_shift(trajectory: torch.Tensor, state: PlanState, grains: torch.Tensor) -> torch.Tensor:
    """(E, 3) shift of the grains' centroid from ``state`` to the last step of ``trajectory`` (E, H, N, 3)."""
    return trajectory[:, -1][:, grains].mean(1) - state.points[grains].mean(0)


def capture(models: dict, seeds, horizon: int = 5, out=print) -> dict[str, float]:
    """The captured share per model over the area worlds ``seeds``.

    Args:
        models: name -> ``(state, actions) -> trajectory`` (a ``LocalDynamics``).
        seeds: area goal seeds; a world without a reachable disc is skipped.
        horizon: steps per path.
        out: where the per-seed rows go.

    Returns:
        name -> captured (projected shift over MuJoCo's shift length, summed over paths and seeds).
    """
    projected = dict.fromkeys(models, 0.0)
    true_total = 0.0
    out(f"| seed | MuJoCo's mean shift cm | {' | '.join(models)} |")
    out(f"|---|---|{'---|' * len(models)}")
    for seed in seeds:
        try:
            goal, _ = area_goal(seed, 0.005)
        except RuntimeError:
            continue  # no reachable disc in this world, as the closed-loop bench skips it
        sim = Simulator("rope_sweeping", seed, layout=AREA_LAYOUT)
        state = PlanState.from_snapshot(sim.snapshot("area_capture"))
        cost = goal_cost(CostConfig(task_materials=(GRANULAR,)), goal, state)
        paths = cost.goal.proposals(state, horizon, MAX_STEP, 0.01)
        grains = state.material == GRANULAR
        with torch.no_grad():
            true = centroid_shift(LocalDynamics(SimOracle(sim.world, max_step=sim.max_step))(state, paths), state, grains)
            length = true.norm(dim=-1)
            true_total += float(length.sum())
            row = []
            for name, model in models.items():
                shift = centroid_shift(model(state, paths), state, grains)
                along = (shift * true).sum(-1) / length.clamp_min(1e-9)
                projected[name] += float(along.sum())
                row.append(f"{float(along.sum() / length.sum()):.2f}")
        out(f"| {seed} | {float(length.mean()) * 100:.2f} | {' | '.join(row)} |")
    return {name: v / max(true_total, 1e-9) for name, v in projected.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="world-model checkpoints (model.pt)")
    parser.add_argument("--first-seed", type=int, default=200, help="first goal seed (default 200, the choice seeds)")
    parser.add_argument("--goals", type=int, default=12, help="seeds tried (default 12)")
    parser.add_argument("--horizon", type=int, default=5, help="steps per path (default 5, the planner's)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)
    models = {c: LocalDynamics(load_world_model(c)) for c in args.checkpoints}
    result = capture(models, range(args.first_seed, args.first_seed + args.goals), args.horizon,
                     out=lambda line: print(line, flush=True))
    print()
    for name, value in result.items():
        print(f"captured along the area proposals: {value:.3f}  {name}")


if __name__ == "__main__":
    main()
