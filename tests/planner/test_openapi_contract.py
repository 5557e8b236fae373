"""The planner API's OpenAPI document is its contract (issue 40): requests generated from /openapi.json
itself (valid ones from each operation's schemas, broken ones by mutating them, and each also tokenless,
from a foreign Origin, with a foreign Host, with a text/plain body, oversized), and every answer checked
against the document: its status is one the operation documents, its body has that status's shape, and
a request the schema refuses gets 422."""

from __future__ import annotations

import copy
import json
import random

import jsonschema
import pytest

from tests.planner.test_app import build

TOKEN = "contract-token"
SEED = 40
VALID_PER_OPERATION = 60
#: documented statuses no request of this test can reach, each with why
UNREACHED = {("get", "/snapshot", "200"): "build() has no snapshot source",
             ("get", "/readyz", "503"): "reached in test_readiness_503_is_documented"}


@pytest.fixture(scope="module")
def api():
    client, ctl, world, checks = build(token=TOKEN)
    spec = client.get("/openapi.json").json()
    return client, spec, ctl, checks


def resolve(spec: dict, schema: dict) -> dict:
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[1]
        schema = spec["components"]["schemas"][name]
    return schema


def validator(spec: dict, schema: dict) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator({**schema, "components": spec["components"]})


def generate(spec: dict, schema: dict, rng: random.Random, depth: int = 0):
    """A value that the (resolved) ``schema`` most likely accepts; the caller classifies it."""
    schema = resolve(spec, schema)
    for key in ("anyOf", "oneOf"):
        if key in schema and "properties" not in schema:
            return generate(spec, rng.choice(schema[key]), rng, depth)
    kind = schema.get("type")
    if kind == "object" or "properties" in schema:
        required = set(schema.get("required", []))
        if "oneOf" in schema:  # pick a branch: its keys, and the others' left out or null
            branch = rng.choice(schema["oneOf"])
            required |= set(branch.get("required", []))
        out = {}
        for name, sub in schema.get("properties", {}).items():
            if name in required or rng.random() < 0.3:
                out[name] = generate(spec, sub, rng, depth + 1)
        return out
    if kind == "array":
        low, high = schema.get("minItems", 0), min(schema.get("maxItems", 4), max(schema.get("minItems", 0), 4))
        return [generate(spec, schema.get("items", {}), rng, depth + 1) for _ in range(rng.randint(low, high))]
    if kind in ("number", "integer"):
        low = schema.get("minimum", schema.get("exclusiveMinimum", -10.0))
        high = schema.get("maximum", schema.get("exclusiveMaximum", 10.0))
        if kind == "integer":
            return rng.randint(int(low) + ("exclusiveMinimum" in schema), min(int(high), int(low) + 50))
        value = rng.uniform(low, high)
        return value if value != low else (low + high) / 2
    if kind == "string":
        return "g" * rng.randint(0, min(schema.get("maxLength", 12), 12))
    if kind == "boolean":
        return rng.random() < 0.5
    if kind == "null":
        return None
    return rng.choice([0, "x", None])


def mutate(value, rng: random.Random):
    """A broken copy of a JSON value: a key dropped or given a wrong type, a number far out of range,
    a list grown or emptied, or a wholly different document."""
    value = copy.deepcopy(value)
    if not isinstance(value, dict) or not value or rng.random() < 0.1:
        return rng.choice([[], "goal", 3, None, {"points": "x"}, {"shift": [1e9, 0, 0]}, {"pose": [0, 0, 0]}])
    key = rng.choice(sorted(value))
    choice = rng.randrange(5)
    if choice == 0:
        del value[key]
    elif choice == 1:
        value[key] = rng.choice(["x", {"a": 1}, True, -1])
    elif choice == 2:
        value[key] = rng.choice([1e9, -1e9, 6.0, -6.0])
    elif choice == 3:
        value[key] = [value[key]] * 5 if not isinstance(value[key], list) else value[key] + value[key] * 3 + [[9, 9, 9]]
    else:
        value[key] = "g" * 300
    return value


def check(spec: dict, method: str, path: str, response, seen: set) -> None:
    op = spec["paths"][path][method]
    status = str(response.status_code)
    assert status in op["responses"], f"{method.upper()} {path} answered {status}, not in its OpenAPI responses"
    seen.add((method, path, status))
    content = op["responses"][status].get("content", {})
    if "application/json" in content:
        schema = content["application/json"].get("schema", {})
        errors = sorted(validator(spec, schema).iter_errors(response.json()), key=str)
        assert not errors, f"{method.upper()} {path} {status}: {errors[0].message}"


def send(client, method: str, path: str, params=None, body=None, headers=None, raw: bytes | None = None):
    headers = {"Authorization": f"Bearer {TOKEN}", **(headers or {})}
    if raw is not None:
        return client.request(method, path, params=params, content=raw, headers=headers)
    if body is not None:
        return client.request(method, path, params=params, content=json.dumps(body),
                              headers={"Content-Type": "application/json", **headers})
    return client.request(method, path, params=params, headers=headers)


def operation_inputs(spec: dict, op: dict, rng: random.Random):
    """(params, body, valid) triples for an operation: generated from its schemas, classified by them."""
    params_spec = [p for p in op.get("parameters", []) if p["in"] == "query"]
    body_schema = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
    body_validator = validator(spec, body_schema) if body_schema else None
    for i in range(VALID_PER_OPERATION if (params_spec or body_schema) else 3):
        params = {}
        ok = True
        for p in params_spec:
            value = generate(spec, p["schema"], rng)
            if i % 3 == 2:
                value = rng.choice([-1, "abc", 1.5])
            if value is None:
                continue
            params[p["name"]] = value
            ok &= validator(spec, p["schema"]).is_valid(value)
        body = None
        if body_schema:
            body = generate(spec, body_schema, rng)
            if i % 2:
                body = mutate(body, rng)
            ok &= body_validator.is_valid(body)
        yield params, body, ok


def test_the_document_names_every_status_and_the_goal_rule(api):
    _, spec, _, _ = api
    ops = {(m, p): op for p, methods in spec["paths"].items() for m, op in methods.items()}
    assert "409" in ops["post", "/start"]["responses"] and "404" in ops["get", "/plan"]["responses"]
    for (method, path), op in ops.items():
        assert "400" in op["responses"] and "413" in op["responses"], (method, path)  # the guard's, everywhere
        if method == "post":
            assert {"401", "403", "415"} <= set(op["responses"]), path
    goal = spec["components"]["schemas"]["GoalBody"]
    assert [b["required"] for b in goal["oneOf"]] == [["points"], ["shift"], ["pose", "object_id"], ["area"]]
    one = validator(spec, {"$ref": "#/components/schemas/GoalBody"})
    assert one.is_valid({"shift": [0.01, 0, 0]}) and one.is_valid({"points": None, "shift": [0, 0, 0]})
    assert not one.is_valid({"shift": [0.01, 0, 0], "points": [[0, 0, 0]]}) and not one.is_valid({})
    assert not one.is_valid({"pose": [0, 0, 0]})  # a pose without its object
    detail = resolve(spec, ops["post", "/goal"]["responses"]["422"]["content"]["application/json"]["schema"])
    assert detail["required"] == ["detail"]


def test_generated_requests_get_documented_answers(api):
    client, spec, ctl, _ = api
    rng = random.Random(SEED)
    seen: set = set()
    counts = {"valid": 0, "valid_200": 0, "invalid": 0}
    check(spec, "post", "/start", send(client, "POST", "/start"), seen)  # no goal yet: 409
    check(spec, "get", "/plan", send(client, "GET", "/plan"), seen)  # no plan yet: 404
    check(spec, "post", "/goal", send(client, "POST", "/goal", body={"shift": [0.03, 0, 0], "start": True}), seen)
    ctl.step()  # a plan for /plan to answer
    for path, methods in spec["paths"].items():
        for method, op in methods.items():
            for params, body, valid in operation_inputs(spec, op, rng):
                r = send(client, method.upper(), path, params=params, body=body)
                check(spec, method, path, r, seen)
                if valid:
                    counts["valid"] += 1
                    counts["valid_200"] += r.status_code == 200
                    if r.status_code == 422:  # a well-formed goal the snapshot cannot take: one sentence
                        assert isinstance(r.json()["detail"], str), (path, body, r.json())
                else:
                    counts["invalid"] += 1
                    assert r.status_code == 422, (method, path, params, body, r.status_code, [e.message for e in validator(spec, op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema", {})).iter_errors(body)])
            # each attack of issue 40 on each operation, and an oversized body
            attacks = [({"Host": "evil.example"}, None),
                       ({"Content-Type": "application/json"}, b"[" + b"0," * (5 << 19) + b"0]")]
            if method == "post":
                attacks += [({"Authorization": "", "X-PF-Token": "wrong"}, None),
                            ({"Origin": "http://evil.example"}, None),
                            ({"Content-Type": "text/plain"}, b'{"shift": [0.01, 0, 0]}')]
            for headers, raw in attacks:
                r = send(client, method.upper(), path, headers=headers, raw=raw)
                check(spec, method, path, r, seen)
                assert r.status_code in (400, 401, 403, 413, 415), (method, path, headers, r.status_code)
    documented = {(m, p, s) for p, methods in spec["paths"].items() for m, op in methods.items() for s in op["responses"]}
    assert seen <= documented
    missing = documented - seen - set(UNREACHED)
    assert not missing, f"documented but never answered: {sorted(missing)}"
    assert counts["valid"] >= 50 and counts["invalid"] >= 50, counts
    assert counts["valid_200"] >= counts["valid"] // 3, counts  # the generator reaches the routes' work
    print(f"openapi contract: {len(seen)} (operation, status) pairs answered as documented; {counts}")


def test_readiness_503_is_documented(api):
    client, spec, _, checks = api
    checks.model_ok = False
    try:
        r = send(client, "GET", "/readyz")
        assert r.status_code == 503
        check(spec, "get", "/readyz", r, set())
    finally:
        checks.model_ok = True
