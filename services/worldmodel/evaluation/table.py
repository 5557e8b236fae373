"""Markdown tables shaped like the paper's Table 1 / Table 2: metric blocks, rows method, columns task.

Input is one or more ``results.json`` dicts (written by ``runner.run_eval``; several runs of one task
that scored the same windows are joined into one column, ``combine_by_task``). A
method is a row label: the paper's name for the model kind (``ParticleFormer``, ``ParticleFormer
w/o Hybrid (CD only)``, ``GBND``), followed, when one task holds several models of one kind, by
the tail of the checkpoint path that tells them apart.
The best (lowest) value of each metric and task is bold. A last row per metric, in italics, is
the "nothing moves" reference (not ranked): a model above it has learned nothing useful. Values
are printed with 4 significant digits in SI units (MSE in m^2, CD and CD+HD in m).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from services.common.tasks import TASKS as TASK_SPECS

KIND_LABELS = {
    "particleformer": "ParticleFormer",
    "particleformer-cd": "ParticleFormer w/o Hybrid (CD only)",
    "gbnd": "GBND",
    "dinowm": "DINO-WM design, encoder trained here",
}
KIND_ORDER = ("particleformer", "particleformer-cd", "gbnd", "dinowm")
REFERENCE_LABEL = "_no motion (reference)_"
TABLE_METRICS = (("mse", "MSE (m²) ↓"), ("cd", "CD (m) ↓"), ("cd_hd", "CD+HD (m) ↓"))
#: the results table's columns: the task table's order (services/common/tasks.py), the multi-material ones marked
TASK_ORDER = tuple(TASK_SPECS)
MULTI_MATERIAL = tuple(name for name, spec in TASK_SPECS.items() if spec.multi_material)


def fmt(value: float | None) -> str:
    """A table cell: 4 significant digits, or an en dash when absent."""
    return "–" if value is None else f"{value:.4g}"


def task_order(tasks) -> list[str]:
    """Tasks in the paper's column order, any others after them by name."""
    return sorted(tasks, key=lambda t: (TASK_ORDER.index(t) if t in TASK_ORDER else len(TASK_ORDER), t))


def load_results(folders: list[str | Path]) -> list[dict]:
    """``results.json`` of each folder (or the file itself)."""
    out = []
    for f in folders:
        p = Path(f)
        p = p / "results.json" if p.is_dir() else p
        if not p.is_file():
            raise FileNotFoundError(f"no results.json at {p}")
        out.append(json.loads(p.read_text()))
    return out


def method_labels(models: list[dict], tagged: frozenset[str] | set[str] = frozenset()) -> list[str]:
    """Row label of each model entry of one task's results; never the same label twice.

    One model of a kind gets the kind's label. Several of one kind (two seeds, or a retrained model
    beside the earlier one), and any of a kind in ``tagged``, get the kind's label and the shortest
    tail of their checkpoint paths (at least folder and file) that tells them apart, e.g.
    ``ParticleFormer (seed1/particleformer/best.pt)``, ``GBND (gbnd-cpu/model.pt)``: the same on
    every task, so a table merged over tasks keeps one row per model folder.
    """
    kinds = [m["kind"] for m in models]
    labels = [KIND_LABELS.get(k, k) for k in kinds]
    for kind in {k for k in kinds if kinds.count(k) > 1 or k in tagged}:
        same = [i for i, k in enumerate(kinds) if k == kind]
        parts = [Path(models[i].get("checkpoint", "")).parts for i in same]
        if not all(parts):  # no checkpoint recorded
            if len(same) == 1:
                continue
            parts = [()] * len(same)
        for depth in range(2, max(max(map(len, parts)), 2) + 1):
            tails = ["/".join(p[-depth:]) for p in parts]
            if len(set(tails)) == len(tails):
                break
        else:  # the same checkpoint twice, or none recorded
            tails = [f"#{n + 1}" for n in range(len(same))]
        for i, tail in zip(same, tails):
            labels[i] = f"{labels[i]} ({tail})"
    return labels


def _sort_key(label: str) -> tuple[int, str]:
    """Rows in the kinds' order (a kind's several models together), then anything else by name."""
    for i, kind in enumerate(KIND_ORDER):
        kl = KIND_LABELS[kind]
        if label == kl or label.startswith(kl + " ("):
            return (i, label)
    return (len(KIND_ORDER), label)


def _same_windows(a: dict, b: dict) -> bool:
    return all(a.get(key) == b.get(key) for key in ("manifest_sha256", "split", "k", "stride"))


def combine_by_task(results: list[dict]) -> dict[str, dict]:
    """One results dict per task, the models of several ``pf eval`` runs of one task side by side.

    Runs of one task join only when they scored the same windows (the same dataset manifest,
    split, k and stride), so that their rows compare; otherwise ``ValueError``. A checkpoint
    scored by two runs keeps the later run's entry; the reference row is the first run's (the
    same windows give the same "nothing moves" figures).
    """
    by_task: dict[str, dict] = {}
    for r in results:
        first = by_task.get(r["task"])
        if first is None:
            by_task[r["task"]] = {**r, "models": list(r["models"])}
            continue
        if not _same_windows(first, r):
            raise ValueError(
                f"two results of task {r['task']!r} scored different windows (manifest "
                f"{str(first.get('manifest_sha256'))[:12]} vs {str(r.get('manifest_sha256'))[:12]}, k "
                f"{first.get('k')} vs {r.get('k')}, stride {first.get('stride')} vs {r.get('stride')}): "
                "their rows would not compare")
        new = {str(Path(m.get("checkpoint", "")).resolve()) for m in r["models"] if m.get("checkpoint")}
        kept = [m for m in first["models"]
                if not m.get("checkpoint") or str(Path(m["checkpoint"]).resolve()) not in new]
        first["models"] = kept + list(r["models"])
    return by_task


def results_table(results: list[dict], summary: str = "step1", digits_note: bool = True) -> str:
    """One Markdown table over tasks for one summary (``step1`` or ``rollout``).

    Args:
        results: results dicts; several of one task are joined (``combine_by_task``).
        summary: which summary of ``metrics.summarize`` to show.

    Returns:
        Markdown text (ends with a newline).
    """
    by_task = combine_by_task(results)
    tasks = task_order(by_task)
    cells: dict[tuple[str, str], dict] = {}  # (label, task) -> metrics
    labels: list[str] = []
    # A kind that one task holds several of is labelled by folder on every task, so its rows line up.
    tagged = {k for r in by_task.values() for k, n in Counter(m["kind"] for m in r["models"]).items() if n > 1}
    for t in tasks:
        models = by_task[t]["models"]
        for label, m in zip(method_labels(models, tagged), models):
            cells[(label, t)] = m["metrics"][summary]
            if label not in labels:
                labels.append(label)
    labels.sort(key=_sort_key)
    ref = [t for t in tasks if "reference" in by_task[t]]
    for t in ref:
        cells[(REFERENCE_LABEL, t)] = by_task[t]["reference"]["metrics"][summary]
    heads = [t + (" *" if t in MULTI_MATERIAL else "") for t in tasks]
    lines = ["| Metric | Method | " + " | ".join(heads) + " |", "|---|---|" + "---|" * len(tasks)]
    for key, title in TABLE_METRICS:
        best = {t: min((cells[(lb, t)][key] for lb in labels if key in cells.get((lb, t), {})), default=None)
                for t in tasks}
        for j, lb in enumerate(labels):
            row = []
            for t in tasks:
                v = cells.get((lb, t), {}).get(key)
                s = fmt(v)
                row.append(f"**{s}**" if v is not None and v == best[t] and len(labels) > 1 else s)
            lines.append(f"| {title if j == 0 else ''} | {lb} | " + " | ".join(row) + " |")
        if ref:
            row = [fmt(cells.get((REFERENCE_LABEL, t), {}).get(key)) for t in tasks]
            lines.append(f"|  | {REFERENCE_LABEL} | " + " | ".join(row) + " |")
    text = "\n".join(lines) + "\n"
    if digits_note:
        ks = "/".join(str(k) for k in sorted({r.get("k") for r in results}))
        what = "one-step prediction" if summary == "step1" else f"mean over a {ks}-step rollout"
        windows = ", ".join(str(by_task[t]["models"][0]["metrics"]["windows"]) for t in tasks)
        image = KIND_LABELS["dinowm"]
        dash = ""
        if any(lb.startswith(image) for lb in labels):
            dash = ("; – = not measured: MSE needs a particle-to-particle match that an image model's lifted cloud "
                    "does not have, and DINO-WM is trained on the multi-material tasks only, as in the paper's Table 1")
        if any((lb, t) not in cells for lb in labels if not lb.startswith(image) for t in tasks):
            dash += "; – in another row: no such model was evaluated on that task" if dash else \
                "; – = no such model was evaluated on that task"
        text += (f"\n{what}; test split; * = multi-material task; best per task in bold; "
                 f"no motion = x_t+1 = x_t; windows per task: {windows}{dash}.\n")
    return text


def parse_table(text: str) -> dict[tuple[str, str, str], float]:
    """Read a table written by ``results_table`` back: ``(metric key, method, task) -> value``.

    Reads up to the next ``## `` heading after the table, so a ``table.md`` section that ends in
    the interaction section reads as its metric table alone.
    """
    rows = []
    for ln in text.splitlines():
        if ln.startswith("## ") and rows:
            break
        if ln.startswith("|"):
            rows.append(ln)
    tasks = [h.strip().rstrip(" *") for h in rows[0].strip("|").split("|")[2:]]
    titles = {title: key for key, title in TABLE_METRICS}
    out: dict[tuple[str, str, str], float] = {}
    metric = None
    for ln in rows[2:]:
        cols = [c.strip() for c in ln.strip("|").split("|")]
        metric = titles.get(cols[0], metric)
        for t, c in zip(tasks, cols[2:]):
            c = c.strip("*")
            if c != "–":
                out[(metric, cols[1], t)] = float(c)
    return out


INTERACTION_METRICS = (("captured", "captured ↑"), ("captured_median", "median captured ↑"),
                       ("below_no_motion", "CD+HD below no motion ↑"))


def _interaction_cell(key: str, value: float | None) -> str:
    if value is None:
        return "–"
    return f"{100 * value:.1f} %" if key == "below_no_motion" else f"{value:.3f}"


def interaction_table(results: list[dict], tasks: tuple[str, ...] | None = None) -> str:
    """The interaction section (``interaction.summarize_interaction`` figures): one column per task
    and material, rows method; "" when no result of ``tasks`` (None = every task) holds them.

    Blocks: captured (ratio of sums), its per-window median, and the CD+HD on that material below
    "nothing moves" (a percentage); the best (highest) per column in bold; a last row gives the
    moving windows of each column out of all its windows. "Nothing moves" scores 0 on all three and
    has no row. A model scored without interaction figures (results written before them) gets dashes.
    """
    by_task = combine_by_task(results)
    chosen = [t for t in task_order(by_task) if tasks is None or t in tasks]
    tagged = {k for r in by_task.values() for k, n in Counter(m["kind"] for m in r["models"]).items() if n > 1}
    cols: list[tuple[str, str]] = []  # (task, material name)
    cells: dict[tuple[str, tuple[str, str]], dict] = {}  # (label, column) -> material figures
    counts: dict[tuple[str, str], dict] = {}
    labels: list[str] = []
    thresholds = set()
    for t in chosen:
        r = by_task[t]
        entries = [r["reference"]] if "interaction" in r.get("reference", {}) else []
        entries += [m for m in r["models"] if "interaction" in m]
        if not entries:
            continue
        for e in entries:
            thresholds.add(e["interaction"]["threshold_m"])
            for name, fig in e["interaction"]["materials"].items():
                if (t, name) not in cols:
                    cols.append((t, name))
                counts.setdefault((t, name), fig)
        for label, m in zip(method_labels(r["models"], tagged), r["models"]):
            if label not in labels:
                labels.append(label)
            for name, fig in m.get("interaction", {}).get("materials", {}).items():
                cells[(label, (t, name))] = fig
    if not cols:
        return ""
    labels.sort(key=_sort_key)
    cols.sort(key=lambda c: (chosen.index(c[0]), c[1]))
    lines = ["| Metric | Method | " + " | ".join(f"{t}: {name}" for t, name in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for key, title in INTERACTION_METRICS:
        best = {c: max((cells[(lb, c)][key] for lb in labels if cells.get((lb, c), {}).get(key) is not None),
                       default=None) for c in cols}
        for j, lb in enumerate(labels):
            row = []
            for c in cols:
                v = cells.get((lb, c), {}).get(key)
                s = _interaction_cell(key, v)
                row.append(f"**{s}**" if v is not None and v == best[c] and len(labels) > 1 else s)
            lines.append(f"| {title if j == 0 else ''} | {lb} | " + " | ".join(row) + " |")
    lines.append("|  | _moving windows_ | " + " | ".join(f"{counts[c]['windows']} of {counts[c]['total']}"
                                                      for c in cols) + " |")
    mm = "/".join(f"{1000 * th:g}" for th in sorted(thresholds))
    ks = "/".join(str(k) for k in sorted({by_task[t].get("k") for t in chosen}))
    return "\n".join(lines) + (
        f"\n\nPer material, over the {ks}-step test windows in which its true centroid moves more than {mm} mm "
        "from the window's first frame to its last (moving windows). captured = the predicted centroid shift "
        "projected on the true one, summed over those windows, over the sum of the true shifts' lengths "
        "(0 = no motion, 1 = the true motion); median = median of the per-window ratios; below no motion = "
        "1 − ΣCD+HD(prediction) / ΣCD+HD(nothing moves) on that material's particles (mean over the steps); "
        "\"nothing moves\" scores 0 on all three; best per column in bold; – = not measured.\n")
