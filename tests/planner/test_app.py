"""The planner's HTTP API: FastAPI TestClient, then a real uvicorn server with the CLI clients."""

from __future__ import annotations

import argparse
import json

import httpx
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from services.planner.app import Readiness, create_app
from services.planner.client import send_goal, show_status
from services.planner.schemas import PlannerStatus, PlanView
from services.planner.service import serve_http
from services.planner.settings import PlannerSettings
from tests.conftest import free_port
from tests.planner.test_controller import FakeWorld, make


class Checks:
    def __init__(self) -> None:
        self.model_ok = True
        self.session_broken = False

    def readiness(self, world: FakeWorld) -> Readiness:
        def session():
            if self.session_broken:
                raise RuntimeError("no session object")
            return []

        return Readiness(session=session,
                         model=lambda: [] if self.model_ok else [("model_overloaded", "refused")],
                         robot=lambda: [] if world.bridge_up else [("robot_state_stale", "2.0 s old")],
                         snapshot=lambda: [] if world.age < 0.5 else [("snapshot_stale", f"{world.age} s old")])


def build(token: str = "", host: str = "127.0.0.1"):
    world = FakeWorld()
    ctl, _, _ = make(world)
    checks = Checks()
    settings = PlannerSettings(scene="test", model="push", http_host=host, api_token=token, http_port=8700)
    app = create_app(settings, ctl, checks.readiness(world), current_points=lambda: world.snap.points,
                     current_object_ids=lambda: sorted({int(i) for i in world.snap.object_id}))
    return TestClient(app, base_url="http://127.0.0.1"), ctl, world, checks


def test_health_and_readiness_are_separate_and_real() -> None:
    client, _, world, checks = build()
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"ready": True, "reasons": []}
    checks.model_ok, world.bridge_up, world.age = False, False, 2.0  # every reason at once, in order
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json() == {"ready": False, "reasons": [
        {"code": "model_overloaded", "detail": "refused"}, {"code": "robot_state_stale", "detail": "2.0 s old"},
        {"code": "snapshot_stale", "detail": "2.0 s old"}]}
    checks.model_ok, world.bridge_up = True, True
    assert client.get("/readyz").json()["reasons"] == [{"code": "snapshot_stale", "detail": "2.0 s old"}]
    checks.session_broken, world.age = True, 0.0  # a check that raises is a reason too
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json()["reasons"] == [
        {"code": "session_check_failed", "detail": "RuntimeError: no session object"}]
    assert client.get("/healthz").status_code == 200  # alive while not ready


def test_goal_start_plan_stop_and_metrics() -> None:
    client, ctl, world, _ = build()
    assert client.get("/plan").status_code == 404
    assert client.post("/start").status_code == 409  # no goal yet
    r = client.post("/goal", json={"shift": [0.03, 0.0, 0.0], "tolerance": 0.004})
    assert r.status_code == 200 and r.json()["goal"]["kind"] == "cloud" and r.json()["state"] == "idle"
    assert client.post("/goal", json={"shift": [0.1, 0, 0], "points": [[0, 0, 0]]}).status_code == 422
    assert client.post("/goal", json={"points": [[0, 0]]}).status_code == 422
    assert client.post("/start").json()["state"] == "planning"
    ctl.step()
    plan = client.get("/plan").json()
    assert len(plan["actions"]) == 5 and len(plan["predicted"]) == 25 and len(plan["goal"]) == 25
    status = client.get("/status").json()
    for key in ("state", "goal", "cost", "best_cost", "iteration", "step_latency_s", "control_rate_hz",
                "model", "arms", "snapshot_age_s"):
        assert key in status
    assert status["iteration"] == 1 and status["model"] == "push" and status["arms"] == ["arm0"]
    text = client.get("/metrics").text
    assert 'pf_planner_state{state="planning"} 1.0' in text
    assert 'pf_planner_events_total{event="commands_sent"} 1' in text
    assert "# TYPE pf_planner_iterations_total counter" in text
    assert client.post("/stop").json()["state"] == "stopped" and world.stops == 1
    pose = client.post("/goal", json={"object_id": 0, "pose": [0.1, 0.0, 0.3], "start": True})
    assert pose.status_code == 200 and pose.json()["goal"]["kind"] == "pose" and pose.json()["state"] == "planning"
    area = client.post("/goal", json={"area": [0.1, 0.0, 0.05], "start": True})
    assert area.status_code == 200 and area.json()["goal"]["kind"] == "area" and area.json()["state"] == "planning"
    assert ctl.goal.area.tolist() == [0.1, 0.0, 0.05, 0.8]  # the share defaults to the sweeping test's
    ctl.step()
    assert len(client.get("/plan").json()["goal"]) == 25  # the disc drawn with as many points as particles


def test_openapi_and_the_live_page() -> None:
    client, _, _, _ = build()
    paths = client.get("/openapi.json").json()["paths"]
    for path in ("/healthz", "/readyz", "/status", "/goal", "/start", "/stop", "/plan", "/metrics"):
        assert path in paths


def _response_schema(spec: dict, path: str, method: str = "get") -> dict:
    ref = spec["paths"][path][method]["responses"]["200"]["content"]["application/json"]["schema"]["$ref"]
    return spec["components"]["schemas"][ref.rsplit("/", 1)[-1]]


def test_openapi_describes_the_status_and_the_plan_field_by_field() -> None:
    world = FakeWorld()
    ctl, _, _ = make(world)
    port = free_port()
    settings = PlannerSettings(scene="test", model="push", http_port=port)
    server = serve_http(create_app(settings, ctl, Checks().readiness(world)), "127.0.0.1", port)
    try:
        spec = httpx.get(f"http://127.0.0.1:{port}/openapi.json").json()
    finally:
        server.should_exit = True
    status = _response_schema(spec, "/status")
    # what the live page, `pf status` and `pf demo` read, among the rest
    for field in ("state", "reason", "cost", "best_cost", "error_m", "iteration", "step_latency_s",
                  "control_rate_hz", "cost_history", "goal", "counters", "faults", "snapshot_age_s"):
        assert field in status["properties"], field
    assert set(status["properties"]) == set(PlannerStatus.model_fields)
    assert set(status["properties"]["state"]["enum"]) == {"idle", "planning", "holding", "reached", "failed",
                                                           "stopped"}
    for path, method in (("/goal", "post"), ("/start", "post"), ("/stop", "post")):  # they answer the status
        assert _response_schema(spec, path, method) == status
    plan = _response_schema(spec, "/plan")
    assert set(plan["properties"]) == set(PlanView.model_fields)
    for field in ("current", "material", "object_id", "tool", "predicted", "goal", "candidates", "drift_m"):
        assert field in plan["properties"], field  # what the live view draws
    assert "(N, 3)" in plan["properties"]["current"]["description"]
    assert "404" in spec["paths"]["/plan"]["get"]["responses"]
    assert "iteration" in {p["name"] for p in spec["paths"]["/plan"]["get"]["parameters"]}
    history = spec["paths"]["/plan/history"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    assert history["type"] == "array" and history["items"]["$ref"].endswith("/PlanSummary")
    snapshot = _response_schema(spec, "/snapshot")
    assert {"points", "material", "object_id", "tool"} <= set(snapshot["properties"])


def test_the_routes_answer_what_their_schemas_say() -> None:
    client, ctl, _, _ = build()
    idle = client.get("/status").json()
    assert PlannerStatus.model_validate(idle).model_dump(mode="json") == idle
    assert idle["goal"] is None and idle["cost"] is None and idle["plan_cost"] is None  # nothing yet: null
    client.post("/goal", json={"shift": [0.03, 0.0, 0.0], "tolerance": 0.004, "start": True})
    ctl.step()
    status = client.get("/status").json()
    assert PlannerStatus.model_validate(status).model_dump(mode="json") == status
    assert status["goal"]["kind"] == "cloud" and status["goal"]["points"] == 25 and status["goal"]["tolerance"] == 0.004
    assert status["iteration"] == 1 and len(status["cost_history"]) == 1 and len(status["cost_history"][0]) == 2
    plan = client.get("/plan").json()
    assert PlanView.model_validate(plan).model_dump(mode="json") == plan
    assert plan["snapshot_seq"] == ctl.last_plan.snapshot_seq and plan["actions"] == ctl.last_plan.actions.tolist()
    html = client.get("/").text
    assert "planner test / push" in html and "static/view/view.js" in html and "three.module.min.js" in html
    script = client.get("/static/view/view.js")
    assert script.status_code == 200 and 'getJSON("status")' in script.text and 'getJSON("snapshot")' in script.text


def test_token_is_required_on_mutating_routes_only() -> None:
    client, _, _, _ = build(token="s3cret")
    assert client.post("/stop").status_code == 401
    assert client.post("/stop", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.post("/stop", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert client.post("/goal", json={"shift": [0, 0, 0]}, headers={"X-PF-Token": "s3cret"}).status_code == 200
    assert client.get("/status").status_code == 200


def test_refuses_to_bind_off_loopback_without_a_token() -> None:
    with pytest.raises(ValidationError, match="token"):
        PlannerSettings(http_host="0.0.0.0")
    PlannerSettings(http_host="0.0.0.0", api_token="t")  # fine with one
    settings = PlannerSettings.model_construct(http_host="0.0.0.0", api_token="", scene="s", model="m")
    with pytest.raises(ValueError, match="without a token"):
        create_app(settings, None, None)


def test_real_uvicorn_server_with_the_cli_clients(capsys, tmp_path, monkeypatch) -> None:
    world = FakeWorld()
    ctl, _, _ = make(world)
    port = free_port()
    from services.common.endpoint import ensure_api_token

    creds = tmp_path / "credentials"  # the token file `pf up` writes beside its credentials: the clients read it
    token, _ = ensure_api_token(creds)
    monkeypatch.delenv("PF_API_TOKEN", raising=False)
    settings = PlannerSettings(scene="test", model="push", http_port=port, api_token=token)
    app = create_app(settings, ctl, Checks().readiness(world), current_points=lambda: world.snap.points)
    server = serve_http(app, "127.0.0.1", port)
    url = f"http://127.0.0.1:{port}"
    try:
        assert httpx.get(f"{url}/healthz").status_code == 200
        args = argparse.Namespace(url=url, token=None, points=None, shift=[0.02, 0.0, 0.0], pose=None,
                                  tolerance=0.01, start=True, credentials=str(creds))
        assert send_goal(args) == 0
        assert json.loads(capsys.readouterr().out)["state"] == "planning"
        ctl.step()
        assert show_status(argparse.Namespace(url=url, watch=0.0, token=None, credentials=str(creds))) == 0
        status = json.loads(capsys.readouterr().out)
        assert status["iteration"] == 1 and status["goal"]["tolerance"] == 0.01
        assert "cost_history" not in status and "counters" in status
    finally:
        server.should_exit = True
    assert show_status(argparse.Namespace(url="http://127.0.0.1:1", watch=0.0, token=None, credentials=str(creds))) == 1


def test_bad_goals_get_422_with_a_reason_and_never_500() -> None:
    client, ctl, _, _ = build()
    bad = [
        {"object_id": 0, "pose": [float("nan"), 0.0, 0.0]},
        {"object_id": 0, "pose": [0.1, float("inf"), 0.0]},
        {"shift": [float("nan"), 0.0, 0.0]},
        {"object_id": -1, "pose": [0.4, 0.0, 0.0]},
        {"object_id": 1e20, "pose": [0.4, 0.0, 0.0]},
        {"points": [[50.0, 0.0, 0.0]]},  # 50 m from the robot
        {"points": []},
        {"shift": [0.01, 0, 0], "tolerance": float("inf")},
        {"area": [0.1, 0.0, -0.05]},  # a negative radius
        {"area": [0.1, 0.0, 0.05, 1.5]},  # a share over 1
        {"area": [0.1, 0.0]},
        {"area": [0.1, 0.0, 0.05], "shift": [0.01, 0, 0]},
    ]
    for body in bad:
        r = client.post("/goal", content=json.dumps(body), headers={"content-type": "application/json"})
        assert r.status_code == 422, (body, r.status_code, r.text)
    r = client.post("/goal", json={"object_id": 7, "pose": [0.4, 0.0, 0.0]})
    assert r.status_code == 422 and "objects there: [0]" in r.json()["detail"]
    assert ctl.goal is None  # nothing bad was taken
    assert client.post("/goal", json={"object_id": 0, "pose": [0.4, 0.0, 0.1]}).status_code == 200


def test_token_is_checked_before_the_body_and_bodies_are_bounded() -> None:
    from services.planner.app import MAX_BODY_BYTES

    client, ctl, _, _ = build(token="s3cret")
    huge = b"{" + b" " * (MAX_BODY_BYTES + 10) + b"}"
    r = client.post("/goal", content=huge, headers={"content-type": "application/json"})
    assert r.status_code == 401  # refused on its headers: the body was never parsed
    auth = {"Authorization": "Bearer s3cret", "content-type": "application/json"}
    assert client.post("/goal", content=huge, headers=auth).status_code == 413
    assert client.get("/healthz").status_code == 200  # the next request on the client is served
    assert client.post("/goal", json={"shift": [0.01, 0, 0]}, headers={"Authorization": "Bearer s3cret"}).status_code == 200


def test_a_handler_bug_answers_500_and_logs_its_traceback_once(caplog) -> None:
    import logging

    client, ctl, _, _ = build()
    client = TestClient(client.app, base_url="http://127.0.0.1", raise_server_exceptions=False)  # as a real client sees it: a 500 answer

    def broken() -> dict:
        return {}["state"]  # KeyError: a bug in a handler

    ctl.status = broken
    caplog.set_level(logging.INFO, logger="services.planner")
    for _ in range(12):
        r = client.get("/status")
        assert r.status_code == 500 and r.json() == {"detail": "internal error: KeyError"}
    lines = [rec.getMessage() for rec in caplog.records if rec.name == "services.planner.app"]
    assert len(lines) == 2, lines
    assert "GET /status" in lines[0] and "Traceback" in lines[0] and 'return {}["state"]' in lines[0]
    assert "10 so far" in lines[1] and "Traceback" not in lines[1]
    assert client.get("/healthz").status_code == 200
