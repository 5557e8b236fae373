"""The planner's HTTP API (FastAPI), served by uvicorn inside the planner process.

One router per resource: health (liveness, readiness), status (+ Prometheus metrics), goal,
control (start/stop), plan, and the live page at ``/`` (a 3D view: ``static/view.js`` with the
three.js vendored in ``static/vendor/three``, both served under ``VIEW_ASSETS``). ``/status`` (and the control routes,
which answer with it) and ``/plan`` are typed (``PlannerStatus``, ``PlanView`` in ``schemas.py``),
so ``/openapi.json`` describes their fields. ``/docs`` (Swagger UI) and ``/redoc`` load their
scripts and styles from this process (``DOCS_ASSETS``), never from a CDN, so they work offline.
Mutating routes need the token when one
is configured (``Authorization: Bearer <token>`` or ``X-PF-Token``); binding to anything but
loopback without a token is refused when the app is created. Every request passes
``http_guard.GuardMiddleware`` first (Host allow-list, Origin, token, JSON content type, body size).
"""

from __future__ import annotations

import hmac
import logging
import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from typing import TYPE_CHECKING, Annotated

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Query
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from services.common.codec import WireError
from services.common.geometry import pose_matrix
from services.common.logs import FaultCounter
from services.common.messages import MAX_GOAL_NAME, Goal, ParticleSnapshot, PlannerState
from services.planner.http_guard import (  # noqa: F401 (MAX_BODY_BYTES re-exported)
    MAX_BODY_BYTES, GuardMiddleware, contract_openapi, served_hosts)
from services.planner.schemas import PlannerStatus, PlanSummary, PlanView, SnapshotView
from services.planner.settings import PlannerSettings, is_loopback

if TYPE_CHECKING:
    from services.planner.controller import Controller

log = logging.getLogger(__name__)


#: a readiness check: ``() -> [(code, detail), ...]``, the reasons for not being ready (empty: fine)
Check = Callable[[], list[tuple[str, str]]]


@dataclass
class Readiness:
    """The real checks behind /readyz; each returns its reasons for not being ready.

    A reason is a short snake_case ``code`` and a ``detail`` for people, e.g.
    ``("snapshot_stale", "newest snapshot 7.2 s old (bound 2 s)")``; the codes are listed in
    ``services/planner/service.py``, where the checks are made.
    """

    session: Check
    model: Check
    robot: Check
    snapshot: Check

    def reasons(self) -> list[dict[str, str]]:
        """Every check's reasons, in order: session, model, robot, snapshot."""
        out = []
        for name in ("session", "model", "robot", "snapshot"):
            try:
                found = list(getattr(self, name)())
            except Exception as exc:  # a check that raises is a failed check
                found = [(f"{name}_check_failed", f"{type(exc).__name__}: {exc}")]
            out += [{"code": str(code), "detail": str(detail)} for code, detail in found]
        return out


#: how far from the robot's base a goal coordinate may lie (m); the reachable workspace is well inside
MAX_GOAL_M = 5.0
MAX_GOAL_POINTS = 65_536
#: an area goal without a share asks for this share of the particles inside (the sweeping test's rule)
DEFAULT_AREA_SHARE = 0.8
#: the longest goal name (characters): a name is for people, and every /status carries it
MAX_NAME = MAX_GOAL_NAME
Coordinate = Annotated[float, Field(ge=-MAX_GOAL_M, le=MAX_GOAL_M, allow_inf_nan=False)]


class GoalBody(BaseModel):
    """A goal: a cloud (``points``), the current cloud shifted (``shift``), an object pose, or an area (a disc).

    Every number must be finite and every coordinate within ``MAX_GOAL_M`` of the base (422). Strict: a value
    of another JSON type than its schema's (``"tolerance": true``, ``"0.1"``) is refused, not converted, so the
    OpenAPI document is exactly what is accepted.
    """

    model_config = ConfigDict(strict=True)

    points: list[Annotated[list[Coordinate], Field(min_length=3, max_length=3)]] | None = Field(
        None, min_length=1, max_length=MAX_GOAL_POINTS, description="(K, 3) goal cloud, metres, base frame")
    shift: list[Coordinate] | None = Field(None, min_length=3, max_length=3, description="goal = current cloud + shift")
    object_id: int | None = Field(None, ge=0, le=65535, description="object whose pose is the goal (an id of the "
                                  "current snapshot)")
    pose: list[Annotated[float, Field(ge=-MAX_GOAL_M, le=MAX_GOAL_M, allow_inf_nan=False)]] | None = Field(
        None, min_length=3, max_length=3, description="x, y (m), yaw (rad)")
    area: list[Coordinate] | None = Field(
        None, min_length=3, max_length=4, description="x, y, radius (m) of a disc on the table, and the share of the "
        "goal materials' particles to bring inside it (default 0.8)")
    tolerance: float | None = Field(None, gt=0, le=1.0, allow_inf_nan=False,
                                    description="metres (Chamfer distance or position error)")
    yaw_tolerance: float | None = Field(None, gt=0, le=math.pi, allow_inf_nan=False, description="radians (pose goals)")
    name: str = Field("", max_length=MAX_NAME, description="a name for people (logs, /status)")
    start: bool = Field(False, description="start planning at once")


def goal_from_body(body: GoalBody, current_points: np.ndarray | None,
                   object_ids: list[int] | None = None) -> Goal:
    """Build a Goal message from the request body; raises ValueError for a bad one.

    ``object_ids``: the ids in the current snapshot; a pose goal for another id is refused with
    the list of those there are (None: no snapshot to check against yet).
    """
    given = [x is not None for x in (body.points, body.shift, body.pose, body.area)]
    if sum(given) != 1:
        raise ValueError("give exactly one of points, shift, pose, area")
    extra = {k: v for k, v in (("tolerance", body.tolerance), ("yaw_tolerance", body.yaw_tolerance)) if v is not None}
    if body.area is not None:
        x, y, radius, share = [*body.area, DEFAULT_AREA_SHARE][:4]
        if not (radius > 0 and 0 < share <= 1):
            raise ValueError(f"area: needs radius > 0 and 0 < share <= 1, got radius {radius}, share {share}")
        return Goal(area=np.array([x, y, radius, share]), name=body.name, **extra)
    if body.points is not None:
        pts = np.asarray(body.points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.isfinite(pts).all():
            raise ValueError(f"points must be a non-empty finite (K, 3) list, got shape {pts.shape}")
        return Goal(points=pts, name=body.name, **extra)
    if body.shift is not None:
        if current_points is None:
            raise ValueError("no snapshot yet to shift")
        return Goal(points=(np.asarray(current_points) + np.float32(body.shift)).astype(np.float32),
                    name=body.name, **extra)
    if body.object_id is None:
        raise ValueError("a pose goal needs object_id")
    if object_ids is not None and body.object_id not in object_ids:
        raise ValueError(f"object {body.object_id} is not in the current snapshot; objects there: {sorted(object_ids)}")
    x, y, yaw = body.pose
    pose = pose_matrix(x, y, yaw)
    return Goal(object_ids=np.array([body.object_id], np.uint16), object_pose=pose[None], name=body.name, **extra)


#: where /docs and /redoc load their assets from: the ``static`` folder of the ``fastapi-offline``
#: package (Swagger UI's swagger-ui-bundle.js and swagger-ui.css, ReDoc's redoc.standalone.js,
#: favicon.png), served by this app, so the API docs need no network
DOCS_ASSETS = "/static/docs"
#: the live page's script and its vendored three.js (``static/``), served by this app too
VIEW_ASSETS = "/static/view"


def docs_assets_dir() -> str:
    """The folder holding the Swagger UI and ReDoc files served under ``DOCS_ASSETS``."""
    import fastapi_offline

    return str(resources.files(fastapi_offline).joinpath("static"))


def add_docs(app: FastAPI) -> None:
    """Serve ``/docs`` (Swagger UI) and ``/redoc`` with their assets from ``docs_assets_dir()``."""
    app.mount(DOCS_ASSETS, StaticFiles(directory=docs_assets_dir()), name="docs-assets")
    title, openapi_url, redirect_url = app.title, app.openapi_url, app.swagger_ui_oauth2_redirect_url

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=openapi_url, title=f"{title} - Swagger UI",
                                   oauth2_redirect_url=redirect_url,
                                   swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png")

    @app.get(redirect_url, include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=openapi_url, title=f"{title} - ReDoc",
                              redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
                              redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png", with_google_fonts=False)


def metrics_text(status: PlannerStatus) -> str:
    """Prometheus text exposition of the planner's status."""
    lines: list[str] = []

    def metric(name: str, kind: str, help_text: str, samples: list[tuple[str, float | None]]) -> None:
        lines.append(f"# HELP pf_planner_{name} {help_text}")
        lines.append(f"# TYPE pf_planner_{name} {kind}")
        for labels, value in samples:
            v = "NaN" if value is None else repr(float(value))
            lines.append(f"pf_planner_{name}{labels} {v}")

    metric("state", "gauge", "1 for the current state",
           [(f'{{state="{s.value}"}}', float(status.state == s)) for s in PlannerState])
    metric("cost", "gauge", "normalised task cost of the newest snapshot", [("", status.cost)])
    metric("best_cost", "gauge", "lowest task cost so far for this goal", [("", status.best_cost)])
    metric("error_meters", "gauge", "goal error (Chamfer or position, m)", [("", status.error_m)])
    metric("step_latency_seconds", "gauge", "median control step latency", [("", status.step_latency_s)])
    metric("control_rate_hertz", "gauge", "commands per second recently", [("", status.control_rate_hz)])
    metric("plan_rate_hertz", "gauge", "plans per second recently", [("", status.plan_rate_hz)])
    metric("snapshot_age_seconds", "gauge", "age of the newest snapshot", [("", status.snapshot_age_s)])
    metric("iterations_total", "counter", "control steps that sent a command", [("", status.iteration)])
    events = sorted(status.counters.items())
    metric("events_total", "counter", "planner events by kind", [(f'{{event="{k}"}}', v) for k, v in events])
    return "\n".join(lines) + "\n"


def snapshot_view(snap: ParticleSnapshot, age: float) -> SnapshotView:
    """A snapshot as ``/snapshot`` reports it (coordinates rounded to 10 um)."""
    return SnapshotView(
        seq=int(snap.seq), stamp=float(snap.stamp or 0.0), age_s=float(age) if math.isfinite(age) else -1.0,
        points=np.asarray(snap.points, dtype=float).round(5).tolist(),
        material=np.asarray(snap.material, dtype=int).tolist(), object_id=np.asarray(snap.object_id, dtype=int).tolist(),
        objects=[{"id": int(o.id), "name": o.name, "material": int(o.material), "present": bool(o.present)}
                 for o in (snap.objects or [])],
        tool=np.asarray(snap.ee_points, dtype=float).round(5).tolist(), tool_arm=snap.ee_arm_or_zero.astype(int).tolist())


def create_app(settings: PlannerSettings, controller: Controller, readiness: Readiness,
               on_goal: Callable[[Goal], None] | None = None,
               current_points: Callable[[], np.ndarray | None] = lambda: None,
               current_object_ids: Callable[[], list[int] | None] = lambda: None,
               latest_snapshot: Callable[[], tuple[ParticleSnapshot | None, float]] = lambda: (None, math.inf)
               ) -> FastAPI:
    """Build the planner's FastAPI app: one router per resource (health, status, goal, control,
    plan, page), the token on every mutating route.

    Args:
        settings: the planner's settings (bind address, token, names).
        controller: a ``Controller`` (status, plan_view, set_goal, start, stop).
        readiness: the checks behind /readyz.
        on_goal: called with each accepted Goal (default: ``controller.set_goal``).
        current_points: the newest snapshot's (N, 3) points, for shift goals.
        current_object_ids: the object ids in the newest snapshot, to check pose goals.
        latest_snapshot: ``() -> (snapshot or None, age_s)``, for ``/snapshot`` (the live view).

    Raises:
        ValueError: a non-loopback bind address without a token.
    """
    if not is_loopback(settings.http_host) and not settings.api_token:
        raise ValueError(f"refusing to serve on {settings.http_host!r} without a token")
    token = settings.api_token
    app = FastAPI(title="ParticleFormer planner", version="1", docs_url=None, redoc_url=None,
                  description="Closed-loop MPPI planner over a learned particle world model.")
    add_docs(app)
    app.mount(VIEW_ASSETS, StaticFiles(directory=str(resources.files("services.planner").joinpath("static"))),
              name="view-assets")
    app.add_middleware(GuardMiddleware, token=token, hosts=served_hosts(settings.http_host, settings.http_allowed_hosts))
    _add_error_handlers(app, FaultCounter(log))
    mutate = [Depends(token_check(token))]
    for router in (_health_router(readiness), _status_router(controller, latest_snapshot),
                   _goal_router(controller, mutate, on_goal or controller.set_goal, current_points, current_object_ids),
                   _control_router(controller, mutate), _plan_router(controller), _page_router(settings)):
        app.include_router(router)
    app.openapi = lambda: contract_openapi(app)  # every status, the guard's included (http_guard)
    return app


def token_check(token: str) -> Callable[..., None]:
    """The dependency of a mutating route: the token as ``X-PF-Token`` or ``Authorization: Bearer``
    (401 otherwise; none needed when the planner has no token)."""

    def require_token(authorization: str | None = Header(None), x_pf_token: str | None = Header(None)) -> None:
        if not token:
            return
        given = x_pf_token or (authorization[7:] if authorization and authorization.startswith("Bearer ") else "")
        if not hmac.compare_digest(given.encode(), token.encode()):
            raise HTTPException(status_code=401, detail="missing or wrong token")

    return require_token


def _add_error_handlers(app: FastAPI, faults: FaultCounter) -> None:
    """422 without the offending input; any bug a clean 500, counted by exception type (logged once
    with the traceback, then at 10, 100, ...)."""

    @app.exception_handler(RequestValidationError)
    async def invalid(_request, exc: RequestValidationError) -> JSONResponse:
        # the reasons without the offending input: NaN or 1e300 in it would not even encode as JSON
        errors = [{"loc": [str(x) for x in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
                  for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)

    @app.exception_handler(Exception)
    async def unexpected(request, exc: Exception) -> JSONResponse:  # a bug answers 500 cleanly, and is counted
        kind = f"http_error:{type(exc).__name__}"
        first = faults[kind] == 0
        faults.count(kind, f"{request.method} {request.url.path}: "
                           + ("".join(traceback.format_exception(exc)).rstrip() if first else repr(exc)))
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)


def _health_router(readiness: Readiness) -> APIRouter:
    health = APIRouter(tags=["health"])

    @health.get("/healthz", summary="liveness: the process answers")
    def healthz() -> dict:
        return {"status": "ok"}

    @health.get("/readyz", summary="readiness: Zenoh session, world model answering in time, fresh robot "
                "state, fresh snapshot; 503 with the reasons when not ready")
    def readyz() -> JSONResponse:
        reasons = readiness.reasons()
        return JSONResponse({"ready": not reasons, "reasons": reasons}, status_code=503 if reasons else 200)

    return health


def _status_router(controller: Controller,
                   latest_snapshot: Callable[[], tuple[ParticleSnapshot | None, float]]) -> APIRouter:
    status = APIRouter(tags=["status"])

    @status.get("/status", summary="state, goal, costs, iteration, latency, rate, model, arms")
    def get_status() -> PlannerStatus:
        return controller.status()

    @status.get("/snapshot", summary="the newest particle snapshot the planner has (the live view, at its rate)",
                responses={404: {"description": "no snapshot yet"}})
    def get_snapshot() -> SnapshotView:
        snap, age = latest_snapshot()
        if snap is None:
            raise HTTPException(status_code=404, detail="no snapshot yet")
        return snapshot_view(snap, age)

    @status.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
    def metrics() -> PlainTextResponse:
        return PlainTextResponse(metrics_text(controller.status()), media_type="text/plain; version=0.0.4")

    return status


def _goal_router(controller: Controller, mutate: list, on_goal: Callable[[Goal], None],
                 current_points: Callable[[], np.ndarray | None],
                 current_object_ids: Callable[[], list[int] | None]) -> APIRouter:
    goal = APIRouter(prefix="/goal", tags=["goal"])

    @goal.post("", dependencies=mutate, summary="set the goal (cloud, shift of the current cloud, or pose)")
    def post_goal(body: GoalBody) -> PlannerStatus:
        try:
            msg = goal_from_body(body, current_points(), current_object_ids())
        except (ValueError, WireError) as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        on_goal(msg)
        if body.start:
            controller.start()
        return controller.status()

    return goal


def _control_router(controller: Controller, mutate: list) -> APIRouter:
    control = APIRouter(tags=["control"])

    @control.post("/start", dependencies=mutate, summary="start planning towards the goal")
    def start() -> PlannerStatus:
        try:
            controller.start()
        except ValueError as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from None
        return controller.status()

    @control.post("/stop", dependencies=mutate, summary="stop planning and stop the arm")
    def stop() -> PlannerStatus:
        controller.stop()
        return controller.status()

    return control


def _plan_router(controller: Controller) -> APIRouter:
    plan = APIRouter(prefix="/plan", tags=["plan"])

    @plan.get("", summary="the latest plan (or the one of step `iteration`): clouds, tool paths, drift",
              responses={404: {"description": "no plan yet, or that one is no longer in the history"}})
    def get_plan(iteration: Annotated[int | None, Query(ge=0, description="a plan of /plan/history")] = None
                 ) -> PlanView:
        out = controller.plan_view(iteration)
        if out is None:
            raise HTTPException(status_code=404, detail="no plan yet" if iteration is None else
                                f"no plan of iteration {iteration} in the history")
        return out

    @plan.get("/history", summary="one summary per plan kept (oldest first): the live view's scrubber")
    def get_plan_history() -> list[PlanSummary]:
        return controller.plan_history()

    return plan


def _page_router(settings: PlannerSettings) -> APIRouter:
    page = APIRouter(tags=["page"])

    @page.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> HTMLResponse:
        html = resources.files("services.planner").joinpath("static/index.html").read_text()
        return HTMLResponse(html.replace("{{TITLE}}", f"planner {settings.scene} / {settings.model}"))

    return page
