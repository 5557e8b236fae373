"""The planner's shape (issue 42's acceptance), enforced on its source: no class in `services/planner/`
over 250 lines and no function or method over 60, each counted from its first decorator to its last
line (docstring, comments and blank lines inside it included), nested ones on their own as well; and
no module of the planner that imports one which imports it back (type-only and function-local
imports included), so that following the settings down from ``service.build`` (settings -> config;
controller -> costs -> goal_kinds -> pushing) never has to climb back into a module above: the
pose goal hands the pushing heuristics a ``PoseTarget``, not itself.

A newcomer who changes the planner reads one small piece at a time: the controller is a chain of
guards, MPPI one ``command``; a class or function that grows past these bounds is split by reason to
change (/work/shared/STYLE.md), not allowed to grow.
"""

from __future__ import annotations

import ast
from pathlib import Path

PLANNER = Path(__file__).resolve().parents[1] / "services" / "planner"
MAX_CLASS_LINES = 250
MAX_FUNCTION_LINES = 60


def _lines(node: ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    first = min([node.lineno] + [d.lineno for d in node.decorator_list])
    return node.end_lineno - first + 1


def oversized(root: Path) -> list[str]:
    """``path:line kind name (lines)`` for every class and function of ``root`` past its bound."""
    found = []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                kind, bound = "class", MAX_CLASS_LINES
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                kind, bound = "function", MAX_FUNCTION_LINES
            else:
                continue
            if _lines(node) > bound:
                found.append(f"{path.relative_to(root.parents[1])}:{node.lineno} {kind} {node.name} ({_lines(node)} lines)")
    return found


def test_no_planner_class_over_250_lines_and_no_function_over_60():
    assert oversized(PLANNER) == []


def test_the_check_sees_a_class_and_a_function_past_their_bounds(tmp_path):
    """The check itself: a long function inside a long class is named twice, once each; at the bound
    is not past it."""
    pkg = tmp_path / "services" / "planner"
    pkg.mkdir(parents=True)
    body = "\n".join(f"        x{i} = {i}" for i in range(MAX_FUNCTION_LINES - 1))
    at_bound = "\n".join(f"        y{i} = {i}" for i in range(MAX_FUNCTION_LINES - 1))
    padding = "\n".join(f"    z{i} = {i}" for i in range(MAX_CLASS_LINES + 1 - 2 * MAX_FUNCTION_LINES - 3))
    (pkg / "big.py").write_text(f"class Big:\n    @staticmethod\n    def long():\n{body}\n\n    def fits():\n{at_bound}\n"
                                f"{padding}\n")
    found = oversized(pkg)
    assert [f.split(" ", 1)[1] for f in found] == [f"class Big ({MAX_CLASS_LINES + 1} lines)",
                                                    f"function long ({MAX_FUNCTION_LINES + 1} lines)"]


def module_cycles(package: Path) -> list[str]:
    """``a -> b -> a`` for every cycle of imports between the modules of ``package`` (one folder),
    counting every ``from services.<package>.<module> import`` wherever it stands."""
    dotted = ".".join(package.relative_to(package.parents[1]).parts)
    graph: dict[str, set[str]] = {}
    for path in sorted(package.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(dotted + "."):
                graph.setdefault(path.stem, set()).add(node.module[len(dotted) + 1:].split(".")[0])
    cycles: set[tuple[str, ...]] = set()

    def walk(module: str, path: list[str]) -> None:
        for nxt in sorted(graph.get(module, ())):
            if nxt in path:
                cycle = path[path.index(nxt):]
                first = cycle.index(min(cycle))
                cycles.add(tuple(cycle[first:] + cycle[:first]))
            else:
                walk(nxt, path + [nxt])

    for module in sorted(graph):
        walk(module, [module])
    return [" -> ".join(c + (c[0],)) for c in sorted(cycles)]


def test_no_planner_module_imports_one_that_imports_it_back():
    assert module_cycles(PLANNER) == []


def test_the_cycle_check_sees_a_type_only_cycle(tmp_path):
    pkg = tmp_path / "services" / "planner"
    pkg.mkdir(parents=True)
    (pkg / "goal.py").write_text("from services.planner.push import Push\n")
    (pkg / "push.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                 "    from services.planner.goal import Goal\n")
    (pkg / "alone.py").write_text("from services.planner.push import Push\n")
    assert module_cycles(pkg) == ["goal -> push -> goal"]
