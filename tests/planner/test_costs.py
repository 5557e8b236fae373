"""Planning costs: each term responds to what it should, and MPPI with them moves particles to a goal."""

from __future__ import annotations

import math

import pytest
import torch

from services.common.geometry import planar_yaw, wrap_angle
from services.planner.costs import PlanningCost
from services.planner.mppi import MPPI, MPPIConfig
from services.planner.state import PlanState, tool_path
from services.planner.toys import PushModel
from tests.planner.helpers import toy_cost


def box_cloud(cx: float = 0.0, cy: float = 0.0, yaw: float = 0.0, n: tuple[int, int] = (8, 4)) -> torch.Tensor:
    """(N, 3) particles of a 0.16 x 0.08 box at (cx, cy) rotated by yaw."""
    gx, gy = torch.meshgrid(torch.linspace(-0.08, 0.08, n[0]), torch.linspace(-0.04, 0.04, n[1]), indexing="ij")
    xy = torch.stack([gx.flatten(), gy.flatten()], 1)
    c, s = math.cos(yaw), math.sin(yaw)
    xy = xy @ torch.tensor([[c, s], [-s, c]]) + torch.tensor([cx, cy])
    return torch.cat([xy, torch.full((xy.shape[0], 1), 0.02)], 1)


def make_state(points: torch.Tensor, material: int = 1, ee=((-0.2, 0.0, 0.02),)) -> PlanState:
    n = points.shape[0]
    ee_points = torch.tensor(ee, dtype=torch.float32)
    return PlanState(
        points=points, material=torch.full((n,), material, dtype=torch.uint8),
        object_id=torch.zeros(n, dtype=torch.long), ee_points=ee_points,
        ee_arm=torch.zeros(len(ee_points), dtype=torch.long),
    )


def pose(x: float, y: float, yaw: float) -> torch.Tensor:
    m = torch.eye(4)
    m[:2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    m[0, 3], m[1, 3] = x, y
    return m


def test_cloud_task_is_one_at_the_reference_and_zero_at_the_goal() -> None:
    start = make_state(box_cloud())
    goal = box_cloud(0.1, 0.05, 0.3)
    cost = PlanningCost(toy_cost(), goal_points=goal, reference=start)
    zero = torch.zeros(3, 4, 3)
    clouds = torch.stack([start.points, 0.5 * (start.points + goal), goal])[:, None]  # (3, 1, N, 3)
    task = cost.terms(start, zero, clouds)["task"]
    assert task[0] == pytest.approx(1.0, abs=1e-5)
    assert task[2] == pytest.approx(0.0, abs=1e-5)
    assert 0.1 < task[1] < 0.9
    assert cost.reached(make_state(goal), tolerance=0.005, yaw_tolerance=0.1)[0]
    assert not cost.reached(start, tolerance=0.005, yaw_tolerance=0.1)[0]


def test_task_materials_restrict_the_compared_particles() -> None:
    pts = torch.cat([box_cloud(), box_cloud(0.5, 0.5)])
    state = make_state(pts)
    material = torch.cat([torch.full((32,), 1), torch.full((32,), 2)]).to(torch.uint8)
    state = PlanState(pts, material, state.object_id, state.ee_points, state.ee_arm)
    cost = PlanningCost(toy_cost(task_materials=(2,)), goal_points=box_cloud(0.5, 0.5), reference=state)
    assert cost.reached(state, tolerance=1e-4, yaw_tolerance=0.1)[0]


@pytest.mark.parametrize("yaw", [0.0, 0.4, -1.2, 2.5])
def test_pose_is_read_from_particles(yaw: float) -> None:
    start = make_state(box_cloud(0.1, -0.1, 0.2))
    cost = PlanningCost(toy_cost(), goal_pose=(0, pose(0.3, 0.2, yaw)))
    moved = box_cloud(0.3, 0.2, yaw)[None]
    xy, got = cost.goal.object_pose(start, moved)
    assert torch.allclose(xy[0], torch.tensor([0.3, 0.2]), atol=1e-5)
    assert abs(float(wrap_angle(got[0] - yaw, math.pi))) < 1e-4
    assert float(cost.terms(start, torch.zeros(1, 2, 3), moved[:, None])["task"][0]) < 1e-3
    off = box_cloud(0.35, 0.2, yaw + 0.3)[None, None]
    task = float(cost.terms(start, torch.zeros(1, 2, 3), off)["task"][0])
    assert task == pytest.approx(0.05 / 0.05 + 0.3 / math.radians(30), rel=1e-3)


def test_box_yaw_is_symmetric_under_half_turns() -> None:
    assert abs(float(planar_yaw(box_cloud(yaw=0.3))) - 0.3) < 1e-4
    assert abs(float(planar_yaw(box_cloud(yaw=0.3 + math.pi))) - 0.3) < 1e-4


def test_workspace_penalty_counts_only_outside_the_box() -> None:
    state = make_state(box_cloud(), ee=((0.45, 0.0, 0.02),))
    cfg = toy_cost(workspace_low=(-0.5, -0.5, 0.0), workspace_high=(0.5, 0.5, 0.5))
    cost = PlanningCost(cfg, goal_points=box_cloud(), reference=state)
    actions = torch.zeros(2, 3, 3)
    actions[1, :, 0] = 0.04  # 0.49, 0.53, 0.57: two steps outside by 0.03 and 0.07
    traj = state.points.expand(2, 1, -1, -1)
    ws = cost.terms(state, actions, traj)["workspace"]
    assert ws[0] == 0
    assert float(ws[1]) == pytest.approx((0.03 + 0.07) / 0.02 / 3, rel=1e-3)


def test_penetration_penalises_passing_through_not_touching() -> None:
    # particles about 1 cm apart, as the clearance assumes; the tool passes 5.7 mm from a row
    state = make_state(box_cloud(n=(16, 8)), ee=((-0.2, 0.0, 0.02),))
    cost = PlanningCost(toy_cost(), goal_points=box_cloud(), reference=state)
    actions = torch.zeros(3, 2, 3)
    actions[1, :, 0] = 0.055  # stops at x = -0.09, 1 cm before the face at -0.08
    actions[2, :, 0] = 0.2  # sweeps straight through the box
    traj = state.points.expand(3, 1, -1, -1)  # final-only: objects stay where they are
    pen = cost.terms(state, actions, traj)["penetration"]
    assert pen[0] == 0 and pen[1] == 0
    assert pen[2] > 0.3
    granular = make_state(box_cloud(n=(16, 8)), material=2)  # not a no-pass material
    pen_g = PlanningCost(toy_cost(), goal_points=box_cloud(), reference=granular).terms(granular, actions, traj)
    assert torch.all(pen_g["penetration"] == 0)


def test_action_penalty_and_tool_path() -> None:
    ee = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    arm = torch.tensor([0, 1])
    actions = torch.tensor([[[0.01, 0, 0, 0, 0.02, 0], [0.01, 0, 0, 0, 0.02, 0]]])  # (1, 2, 6)
    path = tool_path(ee, arm, actions)
    assert torch.allclose(path[0, 1], torch.tensor([[0.02, 0, 0], [1.0, 0.04, 0]]))
    state = make_state(box_cloud())
    cost = PlanningCost(toy_cost(action_scale=0.01), goal_points=box_cloud(), reference=state)
    one_arm = torch.full((1, 4, 3), 0.01)
    assert float(cost.terms(state, one_arm, state.points[None, None])["action"][0]) == pytest.approx(3.0)


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="clearance"):
        toy_cost(clearance=0.0)
    with pytest.raises(ValueError, match="workspace_low"):
        toy_cost(workspace_low=(1, 0, 0), workspace_high=(0, 1, 1))
    with pytest.raises(ValueError, match="exactly one"):
        PlanningCost(toy_cost())


def test_mppi_with_the_cloud_cost_pushes_particles_to_a_goal() -> None:
    torch.manual_seed(0)
    grid = torch.stack(torch.meshgrid(torch.arange(5) * 0.012, torch.arange(5) * 0.012, indexing="ij"), -1)
    pts = torch.cat([grid.reshape(-1, 2) - 0.024, torch.full((25, 1), 0.01)], 1)
    pusher = torch.stack([torch.full((7,), -0.06), torch.linspace(-0.036, 0.036, 7), torch.full((7,), 0.01)], 1)
    state = make_state(pts, material=2, ee=pusher.tolist())
    goal = pts + torch.tensor([0.06, 0.0, 0.0])  # a pose the model never "saw": any goal works
    model = PushModel(radius=0.02)
    cost = PlanningCost(toy_cost(), goal_points=goal, reference=state)

    def dynamics(s: PlanState, actions: torch.Tensor) -> torch.Tensor:
        b = actions.shape[0]
        return model.rollout(s.points.expand(b, -1, -1), s.material, s.ee_points.expand(b, -1, -1), s.ee_arm, actions)

    config = MPPIConfig(horizon=5, num_samples=48, action_dim=3, noise_sigma=(0.01, 0.01, 1e-4),
                        action_low=(-0.015, -0.015, 0.0), action_high=(0.015, 0.015, 0.0), iterations=2)
    planner = MPPI(dynamics, cost, config)
    start = cost.reached(state, 0.01, 1.0)[1]
    for _ in range(15):
        result = planner.command(state)
        new = dynamics(state, result.action[None, None])[0, 0]
        state = PlanState(new, state.material, state.object_id, state.ee_points + result.action, state.ee_arm)
    assert cost.reached(state, 0.01, 1.0)[1] < 0.5 * start


def test_contact_shaping_draws_the_tool_behind_the_object_and_fades_at_the_goal() -> None:
    # a 0.16 x 0.08 box at the origin, goal 0.1 m along +x: the push point is behind it on -x,
    # 0.08 (extent) + 0 (one tool point: radius 0) + contact_margin from the centre
    cfg = toy_cost()
    state = make_state(box_cloud(), ee=((-0.3, 0.0, 0.02),))
    cost = PlanningCost(cfg, goal_pose=(0, pose(0.1, 0.0, 0.0)))
    push_x = -0.08 - cfg.contact_margin
    steps = torch.zeros(4, 1, 3)
    steps[:, 0, 0] = torch.tensor([push_x + 0.3, 0.1, push_x + 0.3 - 0.05, 0.0])  # to the point, short, beside it
    steps[2, 0, 1] = 0.05
    still = state.points.expand(4, 1, -1, -1)
    contact = cost.terms(state, steps, still)["contact"]
    assert float(contact[0]) == pytest.approx(0.0, abs=1e-4)
    assert float(contact[1]) == pytest.approx((push_x + 0.2) / cfg.pos_scale, rel=1e-3)
    assert float(contact[3]) > float(contact[1]) > float(contact[0])  # further away costs more
    # pushing the box with the tool kept at its back costs nothing either
    pushed = box_cloud(0.02, 0.0)[None, None]
    assert float(cost.terms(state, torch.tensor([[[push_x + 0.3 + 0.02, 0.0, 0.0]]]), pushed)["contact"][0]) < 1e-4
    # the lateral offset is measured from the observed box: a model that has the box follow a
    # tool sliding past its side does not make that a push
    beside = torch.tensor([[[push_x + 0.3 + 0.02, 0.06, 0.0]]])
    lateral = float(cost.terms(state, beside, box_cloud(0.02, 0.06)[None, None])["contact"][0])
    assert lateral == pytest.approx(cfg.contact_lateral_gain * 0.06 / cfg.pos_scale, rel=1e-3)
    # at the goal the term fades out; cloud goals have none
    near = PlanningCost(cfg, goal_pose=(0, pose(0.01, 0.0, 0.0)))
    assert float(near.terms(state, steps, still)["contact"][3]) < 0.25 * float(contact[3])
    cloud = PlanningCost(cfg, goal_points=box_cloud(0.1), reference=state)
    assert float(cloud.terms(state, steps, still)["contact"].abs().max()) == 0.0
    total = cost(state, steps, still) - PlanningCost(toy_cost(contact_weight=0.0), goal_pose=(0, pose(0.1, 0, 0)))(
        state, steps, still)
    assert torch.allclose(total, cfg.contact_weight * contact, atol=1e-5)


def test_contact_shaping_fades_for_samples_that_already_bring_the_box_closer() -> None:
    # The tool ends 6 cm beside the box's back (lost contact, as after a push that turned the box);
    # the box was predicted to stay, to come 0.5 cm closer, or 1 cm closer to its goal (+x).
    state = make_state(box_cloud(), ee=((-0.3, 0.0, 0.02),))
    beside = torch.tensor([[[0.3 - 0.083, 0.06, 0.0]]]).expand(3, 1, 3)
    moved = torch.stack([box_cloud(dx, 0.0) for dx in (0.0, 0.005, 0.01)])[:, None]  # (3, 1, N, 3)

    def contact(progress: float) -> torch.Tensor:
        cost = PlanningCost(toy_cost(contact_progress=progress), goal_pose=(0, pose(0.1, 0.0, 0.0)))
        return cost.terms(state, beside, moved)["contact"]

    full, faded = contact(0.0), contact(0.2)  # a 1 cm gain is 0.2 of task (pos_scale 5 cm)
    assert float(full.amin()) > 1.0  # charged for where it leaves the tool, whatever the box did
    assert float(faded[0]) == pytest.approx(float(full[0]), rel=1e-5)  # no gain: shaped as before
    assert float(faded[1]) == pytest.approx(0.5 * float(full[1]), rel=1e-3)  # half the gain: half the charge
    assert float(faded[2]) == pytest.approx(0.0, abs=1e-5)  # the task alone judges a push that got there


def _min_clearance(path_xy: torch.Tensor, obj_xy: torch.Tensor) -> float:
    """Smallest distance of a polyline (P, 2) to any point of (N, 2)."""
    a, b = path_xy[:-1], path_xy[1:]
    ab = b - a
    t = (((obj_xy[None] - a[:, None]) * ab[:, None]).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)[:, None]).clamp(0, 1)
    closest = a[:, None] + t[..., None] * ab[:, None]
    return float((obj_xy[None] - closest).norm(dim=-1).min())


def test_reapproach_proposals_go_around_the_object_to_the_push_point() -> None:
    # The tool ended up past the box (goal behind the tool, on the box's far side): the push point
    # is on the other side; the ways around must not pass through the box and must end closer to it.
    box = box_cloud(0.0, 0.0)
    state = make_state(box, ee=((0.12, 0.0, 0.02), (0.12, 0.01, 0.02), (0.12, -0.01, 0.02)))
    cfg = toy_cost(reapproach=True, push_through=True)
    cost = PlanningCost(cfg, goal_pose=(0, pose(0.08, 0.0, 0.0)), reference=state)
    point = cost.goal.push.push_point(state)[0]
    assert float(point[0]) < -0.08  # behind the box as seen from the goal (+x): on the -x side
    horizon, step = 12, 0.02
    seqs = cost.proposals(state, horizon, step, clearance=0.02)
    assert seqs is not None and seqs.shape == (4, horizon, 3)  # left, right, straight, and the push
    assert float(seqs.abs().amax()) <= step + 1e-6 and float(seqs[..., 2].abs().amax()) == 0.0
    start = state.ee_points[:, :2].mean(0)
    around = []
    for seq in seqs[:2]:  # left and right of the box
        path = torch.cat([start[None], start + torch.cumsum(seq[:, :2], 0)])
        assert _min_clearance(path, box[:, :2]) > 0.015
        around.append(float((path[-1] - point).norm()))
    assert min(around) < float((start - point).norm()) - 0.1
    # with the tool already at the push point what is left to propose is the push: along +x, as far as the goal
    at = make_state(box, ee=((float(point[0]), float(point[1]), 0.02),))
    push = cost.proposals(at, horizon, step, clearance=0.02)
    assert push is not None and push.shape == (1, horizon, 3)
    assert float(push[..., 1].abs().amax()) < 1e-6 and float(push[..., 0].amin()) >= 0.0
    to_point = float(cost.goal.push.push_point(at)[0][0] - point[0])  # a one-point tool stands nearer
    assert float(push[0, :, 0].sum()) == pytest.approx(to_point + 0.08, abs=1e-5)
    plain = PlanningCost(toy_cost(reapproach=True), goal_pose=(0, pose(0.08, 0.0, 0.0)), reference=at)
    assert plain.proposals(at, horizon, step, clearance=0.02) is None  # without push_through: nothing
    assert plain.proposals(state, horizon, step, clearance=0.02).shape == (3, horizon, 3)


def test_the_push_point_meets_the_back_of_a_turned_box_in_its_own_lane() -> None:
    # A box turned 45 deg against the push (+x): its back reaches furthest at a corner on the push
    # line. The push point offset across the line (contact_turn, to turn the box towards its goal
    # yaw) must stand off the box's back in that lane, nearer the centre than the corner.
    box = box_cloud(0.0, 0.0, math.radians(45.0), n=(17, 9))
    state = make_state(box, ee=((-0.2, 0.0, 0.02), (-0.2, 0.01, 0.02), (-0.2, -0.01, 0.02)))
    cfg = toy_cost(contact_turn=0.5, contact_lane=True)
    cost = PlanningCost(cfg, goal_pose=(0, pose(0.15, 0.0, math.radians(75.0))), reference=state)
    point, d, centre, extent, half_width = cost.goal.push.push_point(state)
    assert d.tolist() == pytest.approx([1.0, 0.0], abs=1e-5)
    offset = float(point[1])
    assert abs(offset) > 0.02  # turned across the line
    radius = 0.01 * 2 / 3  # the tool's mean distance from its centre: its lane's half-width
    lane = box[(box[:, 1] - offset).abs() <= radius]
    back = -float(lane[:, 0].min())  # how far the box reaches behind its centre in that lane
    assert float(point[0]) == pytest.approx(-(back + radius + cfg.contact_margin), abs=2e-3)
    assert back < extent - 0.012  # the corner's depth would leave the tool over a centimetre short of the box
    unlaned = PlanningCost(toy_cost(contact_turn=0.5), goal_pose=(0, pose(0.15, 0.0, math.radians(75.0))),
                           reference=state).goal.push.push_point(state)[0]
    assert float(unlaned[0]) == pytest.approx(-(extent + radius + cfg.contact_margin), abs=1e-5)  # without the lane
    # and the shaping asks the tool in that lane to close that gap: at the corner's depth it costs more
    final = box[None]
    short = torch.tensor([[[-(extent + radius + cfg.contact_margin), offset, 0.02]]])
    touching = torch.tensor([[[float(point[0]), offset, 0.02]]])
    costs = [float(cost.goal.contact(state, tool[:, :, None].expand(1, 1, 3, 3) + state.ee_points[None, None]
                                      - state.ee_points.mean(0), final)[0]) for tool in (short, touching)]
    assert costs[1] < 0.05 * costs[0] + 1e-4


def test_mppi_evaluates_the_proposals_beside_its_samples() -> None:
    seen = []

    def dynamics(state, actions):
        seen.append(actions.clone())
        return torch.zeros(actions.shape[0])

    proposal = torch.full((1, 4, 3), 0.005)
    mppi = MPPI(dynamics, lambda s, a, p: (a - 0.005).abs().sum((1, 2)), MPPIConfig(horizon=4, num_samples=8,
                iterations=1, noise_sigma=1e-4), proposals=lambda state: proposal)
    result = mppi.command(None)
    assert torch.equal(seen[0][2], proposal[0])
    assert torch.allclose(result.actions, proposal[0], atol=1e-3)  # the proposal is by far the best sample


def test_footprint_yaw_follows_the_outline_not_where_the_points_are() -> None:
    from services.common.geometry import footprint_yaw

    for yaw in (-1.2, -0.3, 0.0, 0.4, 1.1):
        assert float(wrap_angle(footprint_yaw(box_cloud(0.1, -0.05, yaw)) - yaw, math.pi)) == pytest.approx(0.0, abs=1e-3)
    # a box seen from one side: its top plus many points along one long side (a camera's view). The
    # principal axis leans towards the denser side; the footprint does not.
    top = box_cloud(0.0, 0.0, 0.3, n=(9, 7))
    c, s_ = math.cos(0.3), math.sin(0.3)
    edge = torch.stack([torch.linspace(-0.08, 0.08, 40), torch.full((40,), -0.04)], 1)
    side = edge @ torch.tensor([[c, s_], [-s_, c]])
    side = torch.cat([side, torch.full((40, 1), 0.01)], 1)
    seen = torch.cat([top, side])
    seen = seen[seen[:, 0] < 0.06]  # and a corner hidden
    err_footprint = abs(float(wrap_angle(footprint_yaw(seen) - 0.3, math.pi)))
    err_pca = abs(float(wrap_angle(planar_yaw(seen) - 0.3, math.pi)))
    assert err_footprint < 0.01 < err_pca


def square_cloud(cx: float, cy: float, yaw: float, half: tuple[float, float] = (0.045, 0.0449)) -> torch.Tensor:
    """(N, 3) particles on the outline of a (nearly) square box's footprint, rotated by yaw."""
    t = torch.linspace(-1, 1, 9)
    hx, hy = half
    xy = torch.cat([torch.stack([t * hx, torch.full_like(t, s * hy)], 1) for s in (-1, 1)]
                   + [torch.stack([torch.full_like(t, s * hx), t * hy], 1) for s in (-1, 1)])
    c, s = math.cos(yaw), math.sin(yaw)
    xy = xy @ torch.tensor([[c, s], [-s, c]]) + torch.tensor([cx, cy])
    return torch.cat([xy, torch.full((xy.shape[0], 1), 0.02)], 1)


def test_a_square_box_has_a_quarter_turn_symmetry_a_rectangle_does_not() -> None:
    goal = pose(0.3, 0.0, 0.1)
    # the same square box, its "long" side read along x or along y (0.1 mm apart): one shape
    for yaw in (0.1, 0.1 + math.pi / 2):
        square = make_state(square_cloud(0.3, 0.0, yaw))
        cost = PlanningCost(toy_cost(), goal_pose=(0, goal), reference=square)
        assert cost.goal.yaw_symmetry == pytest.approx(math.pi / 2)
        reached, _ = cost.reached(square, tolerance=0.01, yaw_tolerance=math.radians(5))
        assert reached, yaw
    # a rectangle turned a quarter is not at its goal, and a strict tolerance makes the square one a rectangle
    rect = make_state(box_cloud(0.3, 0.0, 0.1 + math.pi / 2))
    cost = PlanningCost(toy_cost(), goal_pose=(0, goal), reference=rect)
    assert cost.goal.yaw_symmetry == pytest.approx(math.pi)
    assert not cost.reached(rect, tolerance=0.01, yaw_tolerance=math.radians(5))[0]
    strict = PlanningCost(toy_cost(square_tolerance=0.0), goal_pose=(0, goal),
                          reference=make_state(square_cloud(0.3, 0.0, 0.1)))
    assert strict.goal.yaw_symmetry == pytest.approx(math.pi)


def test_a_turn_is_what_is_left_once_the_yaw_error_outweighs_the_position_error() -> None:
    pts = box_cloud()  # 0.16 x 0.08 at the origin, long side along x
    state = make_state(pts, ee=((0.0, 0.1, 0.02),))  # the tool beside the +y long side
    cost = PlanningCost(toy_cost(), goal_pose=(0, pose(0.0, 0.0, math.radians(20.0))), reference=state)
    d, point, weight = cost.goal.push.turn_push(state)
    assert d.tolist() == pytest.approx([0.0, -1.0], abs=1e-5)  # into the +y side
    # at the end whose push turns the box by +20 deg: torque r x F of a push at (x, +W) along -y is x * -1 > 0
    assert float(point[0]) == pytest.approx(-0.7 * 0.08, abs=1e-3) and weight == pytest.approx(20.0 / 30.0)
    # position errors weigh turn_position_weight (0.3) while turning: 1 cm costs 0.3 x 0.01 / pos_scale
    shifted = (pts + torch.tensor([0.01, 0.0, 0.0]))[None]
    gap = float(cost.task(state, shifted)[0] - cost.task(state, pts[None])[0])
    assert gap == pytest.approx(0.3 * 0.01 / 0.05, rel=1e-3)
    # from beyond the +x end, the way to the -y side rounds that end; the last step pushes into the side
    paths = cost.goal.push.turn_paths(state, torch.tensor([0.2, 0.0]), radius=0.005, clearance=0.01)
    assert len(paths) == 2
    below = [p for p in paths if float(p[-1][1]) < 0][0]
    assert float(below[1][0]) > 0.08 and float(below[-2][1]) < -0.04 and float(below[-1][1]) > float(below[-2][1])
    # a box 6 cm from its goal position turned 20 deg: moving it is what is left, not a turn
    far = PlanningCost(toy_cost(), goal_pose=(0, pose(0.06, 0.0, math.radians(20.0))), reference=state)
    assert far.goal.push.turn_push(state) is None and far.goal.push.turn_paths(state, torch.tensor([0.2, 0.0]), 0.005, 0.01) == []
    full = float(far.task(state, shifted)[0] - far.task(state, pts[None])[0])
    assert full == pytest.approx(-0.01 / 0.05, rel=1e-2)


def test_area_task_counts_only_what_lies_outside_and_is_reached_by_the_share_inside() -> None:
    """An area goal (x, y, radius, share): 1 at the reference, 0 once every particle is well inside the disc,
    the same whether the particles inside are piled or spread, and reached by the share inside."""
    ring = torch.tensor([[0.3 * math.cos(a), 0.3 * math.sin(a), 0.01] for a in torch.linspace(0, 6.0, 40)])
    start = make_state(ring)  # every particle 30 cm from the centre
    area = torch.tensor([0.0, 0.0, 0.10, 0.8])
    cost = PlanningCost(toy_cost(), goal_area=area, reference=start)
    piled = torch.zeros_like(ring) + torch.tensor([0.0, 0.0, 0.01])
    spread = ring * torch.tensor([0.2, 0.2, 1.0])  # 6 cm out: inside, 4 cm from the rim, beyond the 2 cm margin
    halfway = ring * torch.tensor([0.5, 0.5, 1.0])
    zero = torch.zeros(4, 4, 3)
    task = cost.terms(start, zero, torch.stack([ring, piled, spread, halfway])[:, None])["task"]
    assert task[0] == pytest.approx(1.0, abs=1e-5)
    assert task[1] == pytest.approx(0.0, abs=1e-6) and task[2] == pytest.approx(0.0, abs=1e-6)
    assert task[3] == pytest.approx((0.15 - 0.08) / (0.3 - 0.08), abs=1e-4)
    assert cost.reached(make_state(spread), 0.005, 0.1) == (True, pytest.approx(0.0))
    some = ring.clone()
    some[:30] *= torch.tensor([0.2, 0.2, 1.0])  # 75 % inside: below the share
    reached, outside = cost.reached(make_state(some), 0.005, 0.1)
    assert not reached and outside == pytest.approx(0.25)
    assert cost.goal_cloud(start).shape == (40, 3)
    assert torch.linalg.norm(cost.goal_cloud(start)[:, :2], dim=1).max() <= 0.10 + 1e-6
    assert cost.remote_task() is None


def test_area_task_materials_restrict_the_counted_particles() -> None:
    pts = torch.cat([torch.full((10, 3), 0.4), torch.zeros(10, 3)])
    state = make_state(pts)
    state.material[10:] = 2
    cost = PlanningCost(toy_cost(task_materials=(2,)), goal_area=torch.tensor([0.0, 0.0, 0.1, 1.0]), reference=state)
    assert cost.reached(state, 0.005, 0.1)[0]  # the material-1 particles far away do not count
