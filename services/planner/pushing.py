"""The pushing heuristics of pose goals: where a single pusher should stand to move an object
towards its goal pose, as a cost term (``contact``) and as paths for MPPI to weigh
(``proposals``). The cost (``costs.PlanningCost``) adds the term; the pose goal
(``goal_kinds.PoseGoal``) owns one ``Pushing``.

Shaping (pose goals only), ``contact``: a pusher moves an object only while it touches it, so
when no sample of the horizon reaches the object every sample has the same task cost and MPPI
has nothing to choose by (the weights are uniform, the plan is the noise mean, the tool wanders).
The contact term gives those samples an order: the distance, in units of ``pos_scale``, from
the nearest arm's tool centre at the end of the horizon to the *push point* behind the object as
seen from the goal,

    d = (goal_xy - c_now) / |goal_xy - c_now|       (pushing direction, fixed for this step)
    n = d rotated by 90 deg
    lateral = (tool_final - c_now) . n              (off the line through the object, along d)
    gap = (c_final - tool_final) . d - (extent_final + tool_radius + contact_margin)
    contact = min_arm sqrt((g * lateral)^2 + gap^2) / pos_scale * min(1, |goal_xy - c_now| / pos_scale)

where ``c`` is the object's centroid (now, and as predicted at the end of the horizon),
``extent`` how far the object reaches behind its centroid along ``-d`` (max over its particles;
with ``contact_lane``, over those within ``tool_radius`` across ``d`` of the tool's centre, the
tool's own lane, ``reach_at``, its whole reach where the lane misses it) and ``tool_radius`` the
tool points' mean distance from their centre in xy. In its lane, not overall: a box turned
against ``d`` reaches furthest back at one corner, and a tool held at that corner's depth in
another lane stands short of the box (the far goals' turned boxes stalled so). A tool that pushes
the object straight along ``d`` keeps both at 0 while the task term falls; one that loses
contact is drawn back behind the object. The lateral offset is measured from the *observed*
object, not the predicted one: a learned model that wrongly has the object follow a tool
sliding past its side (as an undertrained one does) cannot then make that slide look like a
push, and the tool is kept where a push really goes along ``d``. The lateral offset weighs
``g = contact_lateral_gain`` times more than the gap because a push whose line misses the
centroid turns the object (in the box_pushing world a 1 cm offset turns the box by ~25 deg over
a 10 cm push), which a model may not predict (the shipped-size CPU ParticleFormer predicts no
rotation at all; ``g`` = 6 reached 5 of 10 bench goals with it, ``g`` = 3 two), so the planner keeps the push line through the centroid unless the task term
(with a model that does predict turning) pays for leaving it. The last factor fades the term
out as the object nears its goal position, where ``d`` loses its meaning (at the goal it points
anywhere) and what is left to do, turning the object, needs off-centre pushes.
With ``contact_turn`` > 0 the push point is not on the line through the centroid but offset across
it, by ``contact_turn`` x the object's half-width x ``clamp(dyaw / yaw_scale, -1, 1)`` to the side
whose push turns the object towards its goal yaw (a push along ``d`` at offset ``l`` across it
has torque ``-l`` about z), so a push that brings the object to its position also turns it there
instead of leaving the turning for the end, where ``d`` has lost its meaning.
The weight is small (``contact_weight`` 0.3: 1 cm of approach is worth 0.06, a 1 cm push 0.2 of
task cost) so it orders samples that the task term cannot and otherwise gives way to the task.
Cloud goals have no single push point (ropes, piles, grasped cloth) and get no shaping. The
planner's ``ContactGate`` (``dynamics.py``) is the other half: it makes the no-contact samples
really equal in task cost, whatever the model says about them.

Shape legend: B samples, H horizon, N object particles, M end-effector points, K arms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from services.common.geometry import footprint_yaw, wrap_angle
from services.planner.state import PlanState

if TYPE_CHECKING:
    from services.planner.config import CostConfig


def reach_at(behind: torch.Tensor, across: torch.Tensor, at: torch.Tensor, band: torch.Tensor | float) -> torch.Tensor:
    """How far an object reaches behind its centre in one lane across the push: the largest
    ``behind`` among its particles whose ``across`` lies within ``band`` of ``at``, or its whole
    reach (the largest ``behind``) where none does (a lane beside the object).

    A box turned against the push direction reaches furthest back at a corner; a push point
    offset across the push line (``contact_turn``) meets the box's back much nearer its centre
    than that corner, so a tool held at the corner's depth there stands centimetres short of the
    box, where a short horizon's samples do not reach it (the far goals stalled so).

    Args:
        behind: (..., n) each particle's distance behind the centre along the push direction.
        across: (..., n) its offset across the push direction.
        at: (..., 1) the lane's offset across; band: its half-width (broadcast as ``at``).

    Returns:
        (...) the reach in that lane.
    """
    lane = (across - at).abs() <= band
    local = torch.where(lane, behind, torch.full_like(behind, -math.inf)).amax(-1)
    return torch.where(lane.any(-1), local, behind.amax(-1))


@dataclass(frozen=True)
class PoseTarget:
    """Where a pose goal wants its object: what the heuristics need of the goal, settled when the
    goal is set (``goal_kinds.PoseGoal`` makes it).

    Attributes:
        goal_object: the object's id.
        goal_xy: (2,) its goal position (m).
        goal_yaw: () its goal yaw (rad).
        yaw_symmetry: the yaw period of its footprint (rad; pi for a box, pi/2 for a square one).
    """

    goal_object: int
    goal_xy: torch.Tensor
    goal_yaw: torch.Tensor
    yaw_symmetry: float


class Pushing:
    """The push point, the contact shaping and the re-approach and turning paths of one pose goal.

    Args:
        config: the cost's ``CostConfig`` (``contact_*``, ``reapproach*``, ``turn_*``, scales).
        goal: where the pose goal wants its object.
    """

    def __init__(self, config: CostConfig, goal: PoseTarget) -> None:
        self.config, self.goal = config, goal
        self._turn_memo: tuple[PlanState, tuple | None] | None = None  # (state, turn_geometry of it)

    def contact(self, state: PlanState, tool: torch.Tensor, final: torch.Tensor) -> torch.Tensor:
        """Push-point shaping (module docstring). tool (B, H, M, 3), final (B, N, 3) -> (B,)"""
        sel = state.object_id == self.goal.goal_object
        now = state.points[sel][:, :2]  # (n, 2)
        to_goal = self.goal.goal_xy.to(now.device) - now.mean(0)  # (2,)
        d = to_goal / to_goal.norm().clamp(min=1e-6)
        fade = float(torch.clamp(to_goal.norm() / self.config.pos_scale, max=1.0))
        turning = self.turn_push(state)
        line = now.mean(0)  # the push line passes through here, along d
        if turning is not None:  # what is left is a turn: push the long side near an end (turn_paths)
            d, line, fade = turning
        obj = final[:, sel][..., :2]  # (B, n, 2)
        centre = obj.mean(1)  # (B, 2)
        arm = state.ee_arm.long()
        n_arms = int(arm.max()) + 1
        ee = state.ee_points[:, :2]
        onehot = torch.nn.functional.one_hot(arm, n_arms).to(ee.dtype)  # (M, K)
        count = onehot.sum(0).clamp(min=1)
        tool_centre_now = (onehot.T @ ee) / count[:, None]  # (K, 2)
        radius = (((ee - tool_centre_now[arm]).norm(dim=-1)) @ onehot) / count  # (K,)
        final_tool = tool[:, -1, :, :2]  # (B, M, 2)
        tool_centre = torch.einsum("bmc,mk->bkc", final_tool, onehot) / count[:, None]  # (B, K, 2)
        normal = torch.stack([-d[1], d[0]])  # (2,)
        behind = (centre[:, None] - obj) @ d  # (B, n) how far each particle lies behind the centre
        across = (tool_centre - centre[:, None]) @ normal  # (B, K) where the tool is across d
        if self.config.contact_lane:  # (B, K) the object's back in the tool's lane
            extent = reach_at(behind[:, None], ((obj - centre[:, None]) @ normal)[:, None], across[..., None],
                              radius[None, :, None])
        else:  # (B, 1) its whole reach
            extent = behind.amax(1, keepdim=True)
        lateral = (tool_centre - line) @ normal  # (B, K)
        if self.config.contact_turn > 0 and turning is None:
            # A push along d at offset l across it turns the object by torque -l (z up): to turn by
            # +dyaw the push point moves to -l, in proportion to the yaw still to go.
            ref = state.points[sel]
            dyaw = wrap_angle(self.goal.goal_yaw.to(ref.device) - footprint_yaw(ref), self.goal.yaw_symmetry)
            half_width = ((now - now.mean(0)) @ normal).abs().amax()
            turn = torch.clamp(dyaw / self.config.yaw_scale, -1.0, 1.0)
            lateral = lateral + self.config.contact_turn * turn * half_width
        gap = (centre[:, None] - tool_centre) @ d - (extent + radius[None] + self.config.contact_margin)
        lateral = self.config.contact_lateral_gain * lateral
        dist = torch.sqrt(lateral**2 + gap**2)  # (B, K)
        if self.config.reapproach:
            dist = torch.where(*self._way_around(now, centre, d, normal, tool_centre, radius, dist))
        return dist.amin(1) * (fade / self.config.pos_scale)

    def _way_around(self, now, centre, d, normal, tool_centre, radius, dist):
        """Where a tool ends in front of the object's back (it overshot, or went past its side), the
        straight distance to the push point would go through the object: such samples are charged
        ``contact_lateral_gain`` x the length of the way around instead (beside the object at
        ``reapproach_clearance``, behind it, across to the push point), so a sample that makes
        progress along that way costs less than one that stands still.

        Returns:
            (where (B, K) the tool is in front of the back, the way around's cost, ``dist``): the
            arguments of ``torch.where``.
        """
        c = self.config
        rel = now - now.mean(0)
        extent_now = float((-(rel @ d)).amax())
        side = float((rel @ normal).abs().amax()) + radius[None] + c.reapproach_clearance  # (1, K)
        back = extent_now + radius[None] + c.reapproach_clearance  # (1, K)
        t = tool_centre - centre[:, None]  # (B, K, 2) relative to the object as predicted
        u, v = t @ d, t @ normal  # (B, K)
        s = torch.where(v >= 0, 1.0, -1.0)
        inside = v.abs() < side  # in the band the object occupies across d: go out sideways first
        out_then_back = (side - v.abs()) + (u + back)
        to_corner = torch.sqrt((u + back) ** 2 + (v - s * side) ** 2)
        length = torch.where(inside, out_then_back, to_corner) + side  # then across, behind the object
        ahead = u > -extent_now
        return ahead, c.contact_lateral_gain * length, dist

    def push_point(self, state: PlanState) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float, float]:
        """Where the tool should stand to push the goal object now (pose goals).

        Returns:
            (push point (2,), push direction d (2,), object centroid (2,), its whole reach behind
            the centroid along -d, its half-width across d), all from the observed particles; with
            ``contact_lane`` the point stands off the object's back in its own lane (``reach_at``).
        """
        sel = state.object_id == self.goal.goal_object
        now = state.points[sel][:, :2]
        centre = now.mean(0)
        to_goal = self.goal.goal_xy.to(now.device) - centre
        d = to_goal / to_goal.norm().clamp(min=1e-6)
        normal = torch.stack([-d[1], d[0]])
        rel = now - centre
        extent = float((-(rel @ d)).amax())
        half_width = float((rel @ normal).abs().amax())
        ee = state.ee_points[:, :2]
        radius = float((ee - ee.mean(0)).norm(dim=-1).mean())
        offset = 0.0
        if self.config.contact_turn > 0:
            dyaw = wrap_angle(self.goal.goal_yaw.to(now.device) - footprint_yaw(state.points[sel]),
                              self.goal.yaw_symmetry)
            offset = -self.config.contact_turn * float(torch.clamp(dyaw / self.config.yaw_scale, -1, 1)) * half_width
        back = float(reach_at(-(rel @ d), rel @ normal, torch.tensor(offset), radius)) if self.config.contact_lane \
            else extent  # the back in the push point's lane, or the whole reach
        point = centre - d * (back + radius + self.config.contact_margin) + normal * offset
        return point, d, centre, extent, half_width

    def proposals(self, state: PlanState, horizon: int, max_step: float, clearance: float) -> torch.Tensor | None:
        """Re-approach paths for MPPI to weigh beside its random samples (pose goals, one arm).

        A tool that has lost contact (pushed past the object, or beside it) cannot find its way
        back behind the object by random steps over a short horizon: every sample there has the
        same task cost, and the straight way goes through the object. These are the ways around:
        from the tool, sideways to ``clearance`` beyond the object's side (left, right), then back
        behind it, then to the push point, and the straight line to the push point; each at up to
        ``max_step`` per axis and period, cut to ``horizon`` steps. The cost decides between them
        and the samples (the penetration term rules out a way through the object).

        With ``push_through`` (and no turn left, ``turn_geometry``), one more: to the push point
        and on along the push direction as far as the goal, the push a short horizon's random
        samples seldom hold for long (their steps have mean zero); the model's prediction of it
        is what MPPI weighs, as for every sample.

        Returns:
            (E, H, 3) planar action sequences (E <= 5), or None (several arms, or the tool at the
            push point with nothing to propose).
        """
        if int(state.ee_arm.max()) > 0:
            return None
        point, d, centre, extent, half_width = self.push_point(state)
        tool = state.ee_points[:, :2].mean(0)
        radius = float((state.ee_points[:, :2] - tool).norm(dim=-1).mean())
        paths = self.turn_paths(state, tool, radius, clearance)
        if float((tool - point).norm()) >= max_step:
            normal = torch.stack([-d[1], d[0]])
            side = half_width + radius + clearance
            back = extent + radius + clearance
            depth = float((tool - centre) @ d)
            for sign in (1.0, -1.0):
                out = centre + d * depth + normal * sign * side  # beside the object, at the tool's depth
                behind = centre - d * back + normal * sign * side
                paths.append([tool, out, behind, point])
            paths.append([tool, point])
        if self.config.push_through and self.turn_geometry(state) is None:  # and the push itself
            paths.append([tool, point, point + d * float((self.goal.goal_xy.to(centre.device) - centre).norm())])
        if not paths:
            return None
        seqs = [self._steps(waypoints, horizon, max_step) for waypoints in paths]
        return torch.stack(seqs)

    def turn_geometry(self, state: PlanState):
        """(centre, long axis u, u turned by +90 deg v, half-length, half-width, dyaw) of the goal
        object now, or None when a turn is not what is left: the object is about at its goal
        position and its yaw error costs more than its position error
        (``|dyaw| / yaw_scale > |dp| / pos_scale``). Worked out once per state: the task term, the
        shaping and the proposals all ask for it on every MPPI round."""
        if self._turn_memo is not None and self._turn_memo[0] is state:
            return self._turn_memo[1]
        geometry = self._turn_geometry_of(state)
        self._turn_memo = (state, geometry)
        return geometry

    def _turn_geometry_of(self, state: PlanState):
        sel = state.object_id == self.goal.goal_object
        pts = state.points[sel]
        if pts.shape[0] < 3:
            return None
        now = pts[:, :2]
        centre = now.mean(0)
        yaw = footprint_yaw(pts)
        dyaw = float(wrap_angle(self.goal.goal_yaw.to(now.device) - yaw, self.goal.yaw_symmetry))
        dp = float((self.goal.goal_xy.to(now.device) - centre).norm())
        if abs(dyaw) / self.config.yaw_scale <= dp / self.config.pos_scale:
            return None
        u = torch.tensor([math.cos(float(yaw)), math.sin(float(yaw))], dtype=now.dtype, device=now.device)
        v = torch.stack([-u[1], u[0]])
        rel = now - centre
        return centre, u, v, float((rel @ u).abs().amax()), float((rel @ v).abs().amax()), dyaw

    def _lever(self, dyaw: float, face: float, half_length: float) -> float:
        """Where along the long axis u to push the side whose outward normal is ``face`` x v so that
        the object turns by the sign of ``dyaw``: r = a u + face W v, F = -face v, r x F = -face a."""
        return -face * (1.0 if dyaw > 0 else -1.0) * self.config.turn_lever * half_length

    def turn_push(self, state: PlanState) -> tuple[torch.Tensor, torch.Tensor, float] | None:
        """For the contact shaping once a turn is what is left (``_turn_geometry``): (push direction
        (2,), a point of the push line (2,), the shaping's weight ``min(1, |dyaw| / yaw_scale)``), on
        the long side the tool is on; None otherwise."""
        geometry = self.turn_geometry(state)
        if geometry is None:
            return None
        centre, u, v, half_length, _, dyaw = geometry
        tool = state.ee_points[:, :2].mean(0)
        face = 1.0 if float((tool - centre) @ v) >= 0 else -1.0
        point = centre + u * self._lever(dyaw, face, half_length)
        return -face * v, point, min(1.0, abs(dyaw) / self.config.yaw_scale)

    def turn_paths(self, state: PlanState, tool: torch.Tensor, radius: float, clearance: float,
                   depth: float = 0.03) -> list[list[torch.Tensor]]:
        """Ways to turn the goal object where it stands: planar waypoints for the tool (E <= 2 lists).

        Once a turn is what is left (``_turn_geometry``), the push point of ``push_point`` has lost
        its meaning (the direction to the goal points anywhere). A single pusher turns a box by
        pushing one of its long sides near an end: at ``turn_lever`` x the half-length from the
        centre, on the side and end whose push turns it towards the goal yaw (``_lever``). One way
        per long side: from the tool, around the object's nearer end if the tool is not already
        beyond that side, to ``clearance`` off the side at the lever point, then ``depth`` into it.
        The cost (the model's prediction) decides between them, the random samples and standing
        still; none when the turn is not what is left.
        """
        geometry = self.turn_geometry(state)
        if geometry is None:
            return []
        centre, u, v, half_length, half_width, dyaw = geometry
        off = half_width + radius + clearance
        t = tool - centre
        paths = []
        for face in (1.0, -1.0):  # the side whose outward normal is face * v
            contact = centre + u * self._lever(dyaw, face, half_length) + v * face * off
            waypoints = [tool]
            if float(t @ v) * face < half_width + radius:  # the tool is not already beyond that side: round the end
                end = 1.0 if float(t @ u) >= 0 else -1.0
                corner = half_length + radius + clearance
                waypoints.append(centre + u * end * corner + v * float(t @ v))  # past the end, at the tool's side
                waypoints.append(centre + u * end * corner + v * face * off)
            waypoints += [contact, contact - v * face * (off - half_width + depth)]
            paths.append(waypoints)
        return paths

    @staticmethod
    def _steps(waypoints: list[torch.Tensor], horizon: int, max_step: float) -> torch.Tensor:
        """The first ``horizon`` steps (H, 3) along a planar polyline, each at most ``max_step`` per axis."""
        steps: list[torch.Tensor] = []
        for a, b in zip(waypoints[:-1], waypoints[1:]):
            delta = b - a
            n = max(1, math.ceil(float(delta.abs().max()) / max_step - 1e-9))
            steps += [delta / n] * n
            if len(steps) >= horizon:
                break
        steps = (steps + [torch.zeros(2)] * horizon)[:horizon]
        out = torch.zeros(horizon, 3)
        out[:, :2] = torch.stack(steps)
        return out
