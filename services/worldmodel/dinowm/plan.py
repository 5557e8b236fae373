"""Planning in DINO-WM's latent space: CEM model-predictive control against a goal image.

As the DINO-WM paper plans (Zhou et al. 2024: model-predictive control with the cross-entropy
method, the goal given as an image): the current stereo frame is encoded, action sequences are
sampled from a Gaussian, the predictor rolls each out autoregressively from the current features,
and a sequence costs the distance of its predicted features to the goal image's features (the
objective of its planning code: the final step's feature MSE plus alpha times the proprioception
MSE, or every step weighted):

    C = MSE(z_pred[H], z_goal) + alpha * MSE(q_pred[H], q_goal)          (objective "last")
    C = sum_h w_h MSE(z_pred[h], z_goal) + alpha * ..., w_h ~ base**h     (objective "all")

with q the normalised end-effector positions (they advance by the action itself, the dataset
contract). The cross-entropy method (CEM) keeps the ``elites`` cheapest sequences and refits the
Gaussian's mean and std to them, ``iterations`` times; the first action of the mean is sent, and
the rest of the mean warm-starts the next control step (MPC, replanning after every action).

The action limits are the particle planner's (``services.planner.config.MPPISettings.config``): at most
``max_step`` per axis and period, z fixed when ``planar``; every sampled tool path is also kept
inside the table's tool workspace (``services.sim.world.WORKSPACE_LO/HI``) by projecting each step
onto it. Sampling is seeded: a planner built with the same seed gives the same plans.

The goal image of a box_pushing pose goal is rendered (``render_goal``) from a private copy of the
episode's world with the box set to the goal pose and the pusher just behind it.

Legend: B samples, H horizon, A action width (3 per arm), K arms, S tokens per frame (2 P), D
feature width, N box particles.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np
import torch

from services.common.checks import box, positive, whole_numbers
from services.common.geometry import rigid_pose
from services.common.messages import RIGID
from services.sim.world import WORKSPACE_HI, WORKSPACE_LO, World, quat_yaw
from services.worldmodel.dinowm.frames import FrameRenderer, FrameSpec
from services.worldmodel.dinowm.model import DinoWM
from services.worldmodel.dinowm.train import frame_spec

OBJECTIVES = ("last", "all")


@dataclasses.dataclass
class LatentPlanConfig:
    """CEM in DINO-WM's latent space.

    Attributes:
        horizon: H, steps per sampled sequence.
        samples: B, sequences per iteration (sample 0 is the current mean).
        iterations: CEM refits per control step.
        elites: cheapest samples the Gaussian is refitted to.
        noise_sigma: initial std per axis (m per step), reset at every control step as DINO-WM does.
        min_sigma: floor of the refitted std (m per step).
        max_step: largest end-effector step per axis (m per period).
        planar: z steps are 0.
        workspace_low, workspace_high: the box every tool path stays in (m, base frame); a tool
            already outside it may only move back in.
        objective: "last" (the predicted final step against the goal, the paper's default) or
            "all" (every step, weighted ``step_base**h`` and normalised).
        step_base: the weighting base of "all".
        proprio_weight: alpha, the weight of the end-effector term (a setting of DINO-WM's planner;
            0.1 chosen here so the image term leads).
        seed: seed of the sampling generator.
    """

    horizon: int = 5
    samples: int = 32
    iterations: int = 1
    elites: int = 4
    noise_sigma: float = 0.01
    min_sigma: float = 0.001
    max_step: float = 0.02
    planar: bool = True
    workspace_low: Sequence[float] = tuple(WORKSPACE_LO)
    workspace_high: Sequence[float] = tuple(WORKSPACE_HI)
    objective: str = "last"
    step_base: float = 2.0
    proprio_weight: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        whole_numbers(self, 1, "horizon", "samples", "iterations", "elites")
        if not 2 <= self.samples or self.elites > self.samples:
            raise ValueError(f"LatentPlanConfig.elites ({self.elites}) must not exceed samples ({self.samples}), "
                             "and samples must be >= 2")
        positive(self, "noise_sigma", "min_sigma", "max_step", "step_base")
        if self.proprio_weight < 0:
            raise ValueError(f"LatentPlanConfig.proprio_weight must be >= 0, got {self.proprio_weight!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"LatentPlanConfig.objective must be one of {OBJECTIVES}, got {self.objective!r}")
        self.workspace_low, self.workspace_high = box(self, "workspace_low", "workspace_high")


@dataclasses.dataclass
class LatentPlanResult:
    """One control step's plan.

    Attributes:
        action: (A,) the step to send now (metres).
        actions: (H, A) the plan (the refitted mean).
        costs: (B,) latent costs of the last iteration's samples.
        samples: (B, H, A) those samples (index 0: the mean they were drawn around).
        plan_cost: latent cost of the plan itself.
        iteration_costs: cheapest sample per iteration.
        compute_s: wall time from the frames to the plan (encoding included).
    """

    action: torch.Tensor
    actions: torch.Tensor
    costs: torch.Tensor
    samples: torch.Tensor
    plan_cost: float
    iteration_costs: list[float]
    compute_s: float


def dinowm_net(wm) -> DinoWM:
    """The DINO-WM network of a loaded ``WorldModel``; ValueError for any other kind."""
    if getattr(wm, "kind", None) != "dinowm" or not isinstance(getattr(wm, "net", None), DinoWM):
        raise ValueError(f"latent planning needs a dinowm checkpoint, got kind {getattr(wm, 'kind', None)!r} "
                         f"({getattr(wm, 'name', type(wm).__name__)}); particle models plan with services.planner")
    return wm.net


def load_dinowm(path: str | Path, device: str = "cpu"):
    """Load a checkpoint that must be a DINO-WM (``WorldModel``; ValueError otherwise)."""
    from services.worldmodel.checkpoint import load_world_model

    wm = load_world_model(path, device)
    dinowm_net(wm)
    return wm


class LatentPlanner:
    """CEM-MPC over DINO-WM's latent rollouts (see the module docstring).

    Args:
        net: the DINO-WM network (eval mode; its encoder frozen as trained).
        config: a ``LatentPlanConfig``.
    """

    def __init__(self, net: DinoWM, config: LatentPlanConfig):
        if not isinstance(net, DinoWM):
            raise ValueError(f"LatentPlanner needs a DinoWM network, got {type(net).__name__}")
        self.net = net.eval()
        self.config = c = config
        self.spec = frame_spec(net.cfg)
        A = net.cfg.action_dim
        self._device = next(net.parameters()).device
        kw = {"device": self._device, "dtype": torch.float32}
        z_step = 0.0 if c.planar else c.max_step
        self._step_hi = torch.tensor((c.max_step, c.max_step, z_step) * (A // 3), **kw)  # (A,)
        self._sigma0 = torch.tensor((c.noise_sigma, c.noise_sigma, 0.0 if c.planar else c.noise_sigma) * (A // 3), **kw)
        self._ws_lo = torch.tensor(c.workspace_low * (A // 3), **kw)  # (A,)
        self._ws_hi = torch.tensor(c.workspace_high * (A // 3), **kw)
        if c.objective == "last":
            w = torch.zeros(c.horizon)
            w[-1] = 1.0
        else:
            w = torch.tensor([c.step_base ** h for h in range(c.horizon)])
        self._step_weights = (w / w.sum()).to(**kw)  # (H,)
        self._generator = torch.Generator(device=self._device).manual_seed(c.seed)
        self._plan = torch.zeros(c.horizon, A, **kw)  # (H, A) warm start
        self._goal: tuple[torch.Tensor, torch.Tensor] | None = None

    def reset(self) -> None:
        """Forget the warm start (a new goal or episode); the sampling stream continues."""
        self._plan.zero_()

    # -- inputs ------------------------------------------------------------------------------------------------
    def _frames(self, left: np.ndarray, right: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        want = (self.spec.height, self.spec.width, 3)
        for eye, img in (("left", left), ("right", right)):
            arr = np.asarray(img)
            if arr.shape != want or arr.dtype != np.uint8:
                raise ValueError(f"{eye} frame must be {want} uint8 (the model's {self.spec.width}x"
                                 f"{self.spec.height} FrameSpec), got {arr.shape} {arr.dtype}")
        return (torch.from_numpy(np.ascontiguousarray(left))[None].to(self._device),
                torch.from_numpy(np.ascontiguousarray(right))[None].to(self._device))

    def _proprio(self, proprio: np.ndarray) -> torch.Tensor:
        p = torch.as_tensor(np.asarray(proprio, np.float32).reshape(-1), device=self._device)
        if p.shape != (self.net.cfg.action_dim,):
            raise ValueError(f"proprio must hold {self.net.cfg.action_dim} values (end-effector xyz per arm), "
                             f"got shape {np.shape(proprio)}")
        return p

    @torch.no_grad()
    def encode(self, left: np.ndarray, right: np.ndarray) -> torch.Tensor:
        """(S, D) normalised features of a stereo frame pair ((H, W, 3) uint8 each)."""
        return self.net.encode(*self._frames(left, right))[0]

    @torch.no_grad()
    def set_goal(self, left: np.ndarray, right: np.ndarray, proprio: np.ndarray) -> None:
        """The goal observation: its frames and its end-effector positions (A,) (m); resets the warm start."""
        self._goal = (self.encode(left, right), self._proprio(proprio))
        self.reset()

    # -- cost --------------------------------------------------------------------------------------------------
    def cost(self, z: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Latent cost of predicted steps.

        Args:
            z: (B, H', S, D) normalised features (H' = horizon, or 1 for a single frame).
            proprio: (B, H', A) end-effector positions (m).

        Returns:
            (B,) the weighted feature MSE to the goal plus ``proprio_weight`` x the normalised
            end-effector MSE.
        """
        if self._goal is None:
            raise RuntimeError("LatentPlanner: set_goal before planning")
        z_goal, p_goal = self._goal
        n = self.net.norm
        w = self._step_weights if z.shape[1] == self.config.horizon else torch.ones(1, device=z.device)
        visual = (z - z_goal).pow(2).mean((2, 3))  # (B, H')
        prop = ((proprio - p_goal) / n.proprio_scale).pow(2).mean(2)  # (B, H')
        return ((visual + self.config.proprio_weight * prop) * w).sum(1)

    @torch.no_grad()
    def frame_cost(self, left: np.ndarray, right: np.ndarray, proprio: np.ndarray) -> float:
        """The cost of an observed frame as if it were the plan's final step (the goal's own frames: 0)."""
        return float(self.cost(self.encode(left, right)[None, None], self._proprio(proprio)[None, None])[0])

    # -- planning ----------------------------------------------------------------------------------------------
    def feasible(self, actions: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """(B, H, A) actions within the step limits, each tool path (from ``start`` (A,)) inside the workspace.

        A step is clipped per axis, then shortened so the tool stays in the box (a tool already
        outside it may only move back in); shortening keeps every axis within its limit.
        """
        a = torch.maximum(torch.minimum(actions, self._step_hi), -self._step_hi)
        lo, hi = torch.minimum(self._ws_lo, start), torch.maximum(self._ws_hi, start)
        p = start.expand(a.shape[0], -1)
        out = []
        for h in range(a.shape[1]):
            q = torch.maximum(torch.minimum(p + a[:, h], hi), lo)
            out.append(q - p)
            p = q
        return torch.stack(out, 1)

    def _rollout_cost(self, z0: torch.Tensor, p0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        B = actions.shape[0]
        z = self.net.rollout_features(z0.expand(B, -1, -1), p0.expand(B, -1), actions)  # (B, H, S, D)
        return self.cost(z, p0 + actions.cumsum(1))

    @torch.no_grad()
    def command(self, left: np.ndarray, right: np.ndarray, proprio: np.ndarray) -> LatentPlanResult:
        """Plan from the current frames and end-effector positions (A,) (m); the warm start then shifts.

        Returns:
            A ``LatentPlanResult`` whose ``action`` (A,) is to be sent now.
        """
        c = self.config
        t0 = time.perf_counter()
        z0 = self.encode(left, right)[None]  # (1, S, D)
        p0 = self._proprio(proprio)
        mean, sigma = self._plan.clone(), self._sigma0.expand(c.horizon, -1)  # (H, A) each
        floor = torch.where(self._sigma0 > 0, c.min_sigma, 0.0)
        iteration_costs = []
        for _ in range(c.iterations):
            noise = torch.randn(c.samples, c.horizon, mean.shape[1], generator=self._generator, device=self._device)
            samples = mean + noise * sigma  # (B, H, A)
            samples[0] = mean
            samples = self.feasible(samples, p0)
            costs = self._rollout_cost(z0, p0, samples)  # (B,)
            elite = samples[costs.topk(c.elites, largest=False).indices]  # (E, H, A)
            mean = elite.mean(0)
            sigma = torch.maximum(elite.std(0, unbiased=False), floor) if c.elites > 1 else sigma
            iteration_costs.append(float(costs.min()))
        plan = self.feasible(mean[None], p0)[0]
        plan_cost = float(self._rollout_cost(z0, p0, plan[None])[0])
        self._plan = torch.cat([plan[1:], plan[-1:]])  # warm start: keep pushing
        return LatentPlanResult(action=plan[0].clone(), actions=plan, costs=costs, samples=samples,
                                plan_cost=plan_cost, iteration_costs=iteration_costs,
                                compute_s=time.perf_counter() - t0)


# -- the goal image ------------------------------------------------------------------------------------------------

@dataclasses.dataclass
class GoalObservation:
    """What the goal looks like.

    Attributes:
        left, right: (H, W, 3) uint8 frames of the goal world.
        proprio: (A,) its end-effector positions (m).
        box_points: (N, 3) the box's particles there (the world's own read-out).
        tool_xy: (K, 2) where each tool was placed.
    """

    left: np.ndarray
    right: np.ndarray
    proprio: np.ndarray
    box_points: np.ndarray
    tool_xy: np.ndarray


def box_body(world: World) -> tuple[str, np.ndarray]:
    """(body name, (N,) particle mask) of the world's rigid box (the object of material RIGID)."""
    tr = next((t for t in world.spec.trackers if t.material == RIGID and t.kind == "body"), None)
    if tr is None:
        raise ValueError(f"task {world.spec.task!r} has no rigid body to set a goal pose for")
    return tr.name, world.object_id == tr.object_id


def render_goal(world: World, spec: FrameSpec, reference: np.ndarray, target_xy: Sequence[float], yaw: float,
                gap: float = 0.005) -> GoalObservation:
    """Render the goal observation of a box pose goal from a private copy of ``world``.

    The copy (same scene, same state; ``world`` itself is not touched) gets the box moved by the
    planar rigid motion that puts its particles' centroid at ``target_xy`` with yaw ``yaw`` relative
    to ``reference`` (the judge's convention: ``rigid_pose(reference, particles)``), at rest; each
    tool is placed where a push that got it there would leave it: behind the box along the
    start-to-goal direction, ``gap`` clear of its particles, at its own height. Both eyes are then
    rendered with ``spec``.

    Args:
        world: the episode's world.
        spec: the frames' size (the model's ``frame_spec``).
        reference: (N, 3) the box's particles the goal was drawn from.
        target_xy: (2,) goal centroid (m); yaw: goal yaw relative to ``reference`` (rad).
        gap: clearance between the tool's surface and the box (m).
    """
    name, mask = box_body(world)
    reference = np.asarray(reference, np.float64)
    if reference.shape != (int(mask.sum()), 3):
        raise ValueError(f"reference must be the box's ({int(mask.sum())}, 3) particles, got {reference.shape}")
    goal = World(world.spec)
    goal.set_state(world.get_state())
    m, d = goal.model, goal.data
    now = goal.particles()[mask].astype(np.float64)
    centre = now[:, :2].mean(0)
    target = np.asarray(target_xy, np.float64)
    turn = yaw - rigid_pose(reference, now)[1]
    c, s = math.cos(turn), math.sin(turn)
    R = np.array([[c, -s], [s, c]])
    body = m.body(name)
    qa, va = m.jnt_qposadr[body.jntadr[0]], m.jnt_dofadr[body.jntadr[0]]
    if m.jnt_type[body.jntadr[0]] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {name!r} is not on a free joint")
    d.qpos[qa:qa + 2] = R @ (d.qpos[qa:qa + 2] - centre) + target
    quat = np.empty(4)
    mujoco.mju_mulQuat(quat, quat_yaw(turn), d.qpos[qa + 3:qa + 7].copy())
    d.qpos[qa + 3:qa + 7] = quat
    d.qvel[va:va + 6] = 0.0
    mujoco.mj_forward(m, d)
    box = goal.particles()[mask]
    start_centre = reference[:, :2].mean(0)
    heading = target - start_centre
    tool_pos = goal.tool_pos()
    tool_xy = np.empty((goal.n_arms, 2))
    for arm in range(goal.n_arms):
        u = heading if np.linalg.norm(heading) > 1e-6 else start_centre - tool_pos[arm, :2]
        u = u / max(np.linalg.norm(u), 1e-12)
        pts = goal.tool_points()[goal.tool_arm == arm]
        radius = float(np.linalg.norm(pts[:, :2] - tool_pos[arm, :2], axis=1).max())
        behind = float(((target - box[:, :2]) @ u).max())  # the box's extent behind its centroid along u
        tool_xy[arm] = target - u * (behind + radius + gap)
        goal.place_tool(arm, np.array([*tool_xy[arm], tool_pos[arm, 2]]))
    renderer = FrameRenderer(spec)
    try:
        left, right = renderer(goal)
    finally:
        renderer.close()
    return GoalObservation(left=left, right=right, proprio=goal.tool_pos().reshape(-1).astype(np.float32),
                           box_points=goal.particles()[mask], tool_xy=tool_xy)
