"""The layer map of `services/` (README, "How it fits together"), enforced on the import graph.

    common  <-  sim, perception, worldmodel, robot_bridge  <-  planner  <-  launcher, evaluation

A package may import its own modules and those of lower layers, never a higher layer. Inside the
middle layer the dataset layout (`services.sim.dataset`, written by `pf datagen`) is read by the
world model's training and by offline perception, and the DINO-WM baseline lifts its predicted
images to particles with perception's pipeline: those sideways imports are the named exceptions.
The package graph must have no cycle. Imports inside functions count as much as top-level ones.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "services"
LAYERS = {"common": 0, "sim": 1, "perception": 1, "worldmodel": 1, "robot_bridge": 1, "planner": 2, "launcher": 3,
          "interop": 1, "evaluation": 3}
SIDEWAYS = {("worldmodel", "sim"), ("perception", "sim"), ("worldmodel", "perception")}


def import_edges(root: Path) -> list[tuple[str, str, str]]:
    """(importing package, imported package, file:line) for every import of another `services` package."""
    edges = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).parts
        if len(parts) < 2:
            continue  # services/cli.py and services/__init__.py sit above every layer
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                bits = name.split(".")
                if bits[0] == "services" and len(bits) > 1 and bits[1] != parts[0]:
                    edges.append((parts[0], bits[1], f"{path.relative_to(root.parent)}:{node.lineno}"))
    return edges


def violations(root: Path) -> list[str]:
    """Every import against the layer map, and every cycle of the package graph."""
    found = []
    graph: dict[str, set[str]] = {}
    for src, dst, where in import_edges(root):
        graph.setdefault(src, set()).add(dst)
        if src not in LAYERS or dst not in LAYERS:
            found.append(f"{where}: package {src if src not in LAYERS else dst!r} is not on the layer map")
        elif LAYERS[dst] > LAYERS[src]:
            found.append(f"{where}: {src} (layer {LAYERS[src]}) imports {dst} (layer {LAYERS[dst]}), a higher layer")
        elif LAYERS[dst] == LAYERS[src] and (src, dst) not in SIDEWAYS:
            found.append(f"{where}: {src} imports {dst}, beside it on layer {LAYERS[src]}")
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                found.append("import cycle: " + " -> ".join(path[path.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    return found


def test_services_follow_the_layer_map() -> None:
    assert violations(ROOT) == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "services"
    for rel, text in files.items():
        f = root / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(text)
    return root


def test_a_planted_upward_import_is_caught(tmp_path: Path) -> None:
    root = _tree(tmp_path, {
        "common/geometry.py": "import numpy\n",
        "planner/costs.py": "from services.common import geometry\n",
        "sim/world.py": "def f():\n    from services.planner.costs import planar_yaw  # upward, inside a function\n",
    })
    found = violations(root)
    assert len(found) == 1 and "sim/world.py:2" in found[0] and "higher layer" in found[0], found


def test_a_cycle_and_a_sideways_import_are_caught(tmp_path: Path) -> None:
    root = _tree(tmp_path, {
        "robot_bridge/a.py": "import services.worldmodel.b\n",
        "worldmodel/b.py": "import services.robot_bridge.a\n",
    })
    found = violations(root)
    assert any(v.startswith("import cycle") for v in found), found
    assert sum("beside it" in v for v in found) == 2, found
