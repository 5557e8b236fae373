"""One box_pushing episode step by step: where the box and the tool are, and what MPPI weighed.

    python bench/box_trace.py [--seeds 201] [--goal far] [--models oracle|particleformer-cpu]
                              [--max-steps 60] [--truth] [--terms] [--planner-flags "..."]

The episode is ``bench/closed_loop.py``'s (``services.evaluation.closed_loop.run_box_episode``: the
same world seed, goal draw, judge, settle periods and planner flags, the far goals' ``FAR_BOX_PLANNER``
included), planning on perception's clouds unless ``--truth`` (the oracle always plans on the truth).
After each command it prints the box's ground-truth error, the box's and the tool's positions and
the command; before it, the cost MPPI gave standing still (sample 0), the previous plan (sample 1),
each proposal of the pushing heuristics (``Pushing.proposals``), the best random sample, and the
weight of the heaviest sample. ``--terms`` also prints each proposal's cost terms (task, shaping and
penalties, before weighting) and where the model predicts the box at the end of the horizon: what
tells a stall of the shaping from one of the model. On perception each step also prints what the plan
saw of the box (its centre's and its footprint yaw's error against the truth). Slow: ``--terms`` runs the dynamics once more on
the proposals.
"""

from __future__ import annotations

import argparse
import logging
import math
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import closed_loop as bench  # noqa: E402
import services.evaluation.closed_loop as loop  # noqa: E402
import services.planner.mppi as mppi  # noqa: E402
from services.common.geometry import footprint_yaw, wrap_angle  # noqa: E402
from services.common.messages import RIGID  # noqa: E402
from services.evaluation.perceived import TruthView, make_observer  # noqa: E402


def _numbers(values) -> str:
    return "[" + ", ".join(f"{float(v):.3f}" for v in values) + "]"


def traced_command(terms: bool):
    """``MPPI.command`` that prints what it weighed (module docstring)."""
    command = mppi.MPPI.command

    def traced(self, state, shift=True, *, cost=None, proposals=None):
        result = command(self, state, shift, cost=cost, proposals=proposals)
        e = 0 if proposals is None else int(proposals.shape[0])
        c = result.costs
        rest = f"{float(c[2 + e:].min()):.3f}" if c.shape[0] > 2 + e else "-"
        print(f"    cost: still {float(c[0]):.3f}, previous plan {float(c[1]):.3f}, proposals {_numbers(c[2:2 + e])}, "
              f"best random {rest}; heaviest weight {float(result.weights.max()):.2f}", flush=True)
        if terms and e and cost is not None:
            extra = result.samples[2:2 + e]
            predicted = self.dynamics(state, extra)
            for name, value in cost.terms(state, extra, predicted).items():
                print(f"      {name}: {_numbers(value)}", flush=True)
            if torch.is_tensor(predicted) and predicted.dim() == 4:
                xy, yaw = cost.goal.object_pose(state, predicted[:, -1])
                print(f"      box at the horizon's end: {[_numbers(p) for p in xy]}, yaw {_numbers(yaw)}", flush=True)
        return result

    return traced


def traced_setup(setup):
    """``_box_setup`` whose link prints the box's error and where box and tool are after each command."""

    def traced(*args, **kwargs):
        sim, link, goal_msg, target, start_pts, errors = setup(*args, **kwargs)
        send, rigid = link.send, int(goal_msg.object_ids[0])

        def send_traced(action):
            acks = send(action)
            pos, yaw = errors()
            w = sim.world
            box = w.particles()[w.object_id == rigid][:, :2].mean(0)
            tool = w.tool_pos().reshape(-1)[:2]
            print(f"  step {link.commands:3d}: {pos * 100:5.1f} cm {yaw:5.1f} deg off; box ({box[0]:.3f}, {box[1]:.3f}) "
                  f"tool ({tool[0]:.3f}, {tool[1]:.3f}); command ({action[0] * 100:+.1f}, {action[1] * 100:+.1f}) cm",
                  flush=True)
            return acks

        link.send = send_traced
        print(f"goal {goal_msg.name}: box to ({target.x:.3f}, {target.y:.3f}), turned {target.yaw:+.3f} rad", flush=True)
        return sim, link, goal_msg, target, start_pts, errors

    return traced


class TracedView:
    """The perceived view, printing what the plan about to be made sees of the box: its centre's error
    against the truth and its footprint yaw's signed error (deg, modulo a half turn)."""

    def __init__(self, observe) -> None:
        self._observe = observe

    def __getattr__(self, name: str):
        return getattr(self._observe, name)

    def __call__(self, sim):
        snap = self._observe(sim)
        w = sim.world
        for obj in self._observe.last.objects:
            if obj.present and obj.material == RIGID:
                gt = torch.from_numpy(np.ascontiguousarray(w.particles()[w.object_id == obj.id], np.float32))
                seen = torch.from_numpy(np.ascontiguousarray(obj.points, np.float32))
                centre = float(torch.linalg.norm(seen[:, :2].mean(0) - gt[:, :2].mean(0)))
                turn = float(wrap_angle(footprint_yaw(seen) - footprint_yaw(gt), math.pi))
                print(f"    seen: {obj.name} centre {centre * 1000:.1f} mm off, yaw {math.degrees(turn):+.1f} deg",
                      flush=True)
        return snap


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="201", help="comma-separated goal seeds")
    parser.add_argument("--goal", choices=("default", "far"), default="far")
    parser.add_argument("--models", default="oracle", help="one model, as bench/closed_loop.py names them")
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--truth", action="store_true")
    parser.add_argument("--terms", action="store_true", help="also print each proposal's cost terms")
    parser.add_argument("--planner-flags", default=None)
    own, rest = parser.parse_known_args(argv)
    passed = ["--task", "box_pushing", "--goal", own.goal, "--models", own.models, *rest]
    if own.max_steps is not None:
        passed += ["--max-steps", str(own.max_steps)]
    if own.planner_flags is not None:
        passed += ["--planner-flags", own.planner_flags]
    args = bench.parse_args(passed)
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)
    factory, note = bench.dynamics_factory(own.models, args)
    if factory is None:
        raise SystemExit(f"{own.models}: {note}")
    settings = bench.planner_settings(shlex.split(args.planner_flags), own.models)
    observe = TruthView() if own.truth or own.models == "oracle" else make_observer("box_pushing", perceived=True)
    if not isinstance(observe, TruthView):
        observe = TracedView(observe)
    mppi.MPPI.command = traced_command(own.terms)
    loop._box_setup = traced_setup(loop._box_setup)
    print(f"`pf planner {args.planner_flags}`, at most {args.max_steps} steps", flush=True)
    reached = 0
    for seed in (int(s) for s in own.seeds.split(",")):
        r = loop.run_box_episode(settings, factory, seed, goal="far" if own.goal == "far" else "random",
                                 max_steps=args.max_steps, settle_periods=args.settle, observe=observe,
                                 steps_per_cm=args.steps_per_cm)
        reached += r.reached
        print(f"seed {seed} {r.goal}: {'reached' if r.reached else 'not reached'}, {r.position_error_m * 100:.1f} cm "
              f"{r.yaw_error_deg:.1f} deg after {r.steps} steps", flush=True)
    print(f"reached {reached} of {len(own.seeds.split(','))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
