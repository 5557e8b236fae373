"""`pf eval seeds`: mean and spread over training seeds, from the results of `pf eval`.

A seed check trains one recipe (model kind, architecture, training settings, data) several times
with only ``--seed`` changed, scores every run on the same test windows with ``pf eval``, and
reports each recipe's mean and sample standard deviation, and for two recipes the difference of
their means with its standard error (Welch: ``sqrt(sd_a²/n_a + sd_b²/n_b)``), so a reader sees
whether a gap between two models is larger than the seeds' own scatter.

Runs are grouped by recipe, read from each checkpoint's ``train_config`` and architecture config:
everything but the fields that say how a run was scheduled (``SCHEDULING``: seed, thread count,
time cap, device) must match, and the training data too. Two runs of one recipe with one seed are
refused (a rerun would count twice).

Legend: n = seeds of one recipe; sd = sample standard deviation (n - 1).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.worldmodel.evaluation.table import (KIND_LABELS, KIND_ORDER, combine_by_task, fmt, load_results,
                                                  task_order)

log = logging.getLogger(__name__)

SCHEDULING = ("seed", "threads", "max_minutes", "device")  # how a run was scheduled, not what it learns
_RESOLVED = ("net",)  # network overrides: the checkpoint's architecture config holds their resolved values
COLUMNS = (("rollout", "cd_hd", "5-step CD+HD (m)"), ("rollout", "cd", "5-step CD (m)"),
           ("rollout", "mse", "5-step MSE (m²)"), ("step1", "cd_hd", "1-step CD+HD (m)"))
HEADLINE = ("rollout", "cd_hd")  # the figure the comparisons and the plot are about


@dataclass
class SeedRun:
    """One trained model: its seed, checkpoint and test metrics (``metrics.summarize``)."""

    seed: int
    checkpoint: str
    metrics: dict


@dataclass
class SeedGroup:
    """The runs of one recipe on one task."""

    task: str
    kind: str
    recipe: dict
    runs: list[SeedRun] = field(default_factory=list)
    label: str = ""

    def values(self, summary: str, metric: str) -> np.ndarray:
        """(n,) the metric of every run, in seed order; runs without it are left out."""
        return np.array([r.metrics[summary][metric] for r in self.runs if metric in r.metrics.get(summary, {})])

    def stats(self, summary: str, metric: str) -> dict:
        """``{"n", "mean", "sd", "min", "max"}``; sd is None for a single run."""
        v = self.values(summary, metric)
        if not len(v):
            return {"n": 0, "mean": None, "sd": None, "min": None, "max": None}
        return {"n": int(len(v)), "mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else None,
                "min": float(v.min()), "max": float(v.max())}


def locate(checkpoint: str | Path) -> Path | None:
    """The checkpoint at its recorded path, else at the shortest tail of that path under the working
    directory (results written in another checkout), else None."""
    p = Path(checkpoint)
    if p.is_file():
        return p
    parts = p.parts[1:] if p.is_absolute() else p.parts
    for i in range(len(parts)):
        tail = Path(*parts[i:])
        if tail.is_file():
            return tail
    return None


def _train_meta(entry: dict) -> tuple[dict, dict, str | None]:
    """(train_config, arch config, trained-on manifest) of a results entry, from the entry itself
    (``pf eval`` records them) or else from its checkpoint."""
    if "train_config" in entry:
        return entry["train_config"], entry.get("config", {}), entry.get("trained_on_manifest_sha256")
    path = locate(entry.get("checkpoint", ""))
    if path is None:
        raise ValueError(f"{entry.get('name')}: its results carry no train_config and its checkpoint "
                         f"{entry.get('checkpoint')!r} is not found (run pf eval seeds where it is, or rerun pf eval)")
    from services.worldmodel.checkpoint import read_checkpoint

    ck = read_checkpoint(path)
    return ck.get("train_config", {}), ck.get("config", {}), (ck.get("dataset") or {}).get("manifest_sha256")


def _with_defaults(cls: type, values: dict) -> dict:
    """``values`` with every field of the dataclass ``cls`` it lacks set to the field's default: a field
    added after a checkpoint was written behaves, for that checkpoint, as its default does."""
    out = dict(values)
    for f in dataclasses.fields(cls):
        if f.name in out:
            continue
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def _recipe(kind: str, arch: str, train: dict, config: dict, trained_on: str | None) -> dict:
    from services.worldmodel.registry import get_arch
    from services.worldmodel.train import TrainConfig

    steps = {k: v for k, v in _with_defaults(TrainConfig, train).items() if k not in SCHEDULING + _RESOLVED}
    config = _with_defaults(get_arch(arch).config_cls, config)
    return json.loads(json.dumps({"kind": kind, "config": config, "train": steps, "data": trained_on}))


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _label(groups: list[SeedGroup]) -> None:
    """Each group's row label: the kind's, and where a task has several recipes of one kind, the
    settings that tell them apart (``ParticleFormer (net.rigid_points=32)``)."""
    for g in groups:
        same = [h for h in groups if h.kind == g.kind]
        base = KIND_LABELS.get(g.kind, g.kind)
        if len(same) == 1:
            g.label = base
            continue
        flats = [_flat(h.recipe) for h in same]
        mine = _flat(g.recipe)
        keys = sorted({k for f in flats for k in f if any(f.get(k) != mine.get(k) for f in flats)})
        tags = [f"{k.split('.', 1)[1] if k.startswith(('train.', 'config.')) else k}="
                f"{str(mine[k])[:12] if k == 'data' and mine.get(k) else mine.get(k, '-')}" for k in keys]
        g.label = f"{base} ({', '.join(tags)})"


def group_runs(by_task: dict[str, dict]) -> dict[str, list[SeedGroup]]:
    """Runs grouped by task and recipe, seeds ascending, groups in the table's kind order.

    Args:
        by_task: one results dict per task (``table.combine_by_task`` of the ``pf eval`` results).

    Raises:
        ValueError: runs of one task scored on different windows; two runs of one recipe with
            the same seed; a run whose recipe cannot be read.
    """
    out: dict[str, list[SeedGroup]] = {}
    for task, res in by_task.items():
        groups: list[SeedGroup] = []
        for m in res["models"]:
            train, config, trained_on = _train_meta(m)
            recipe = _recipe(m["kind"], m.get("arch", m["kind"]), train, config, trained_on)
            group = next((g for g in groups if g.recipe == recipe), None)
            if group is None:
                group = SeedGroup(task, m["kind"], recipe)
                groups.append(group)
            seed = int(train.get("seed", 0))
            twin = next((r for r in group.runs if r.seed == seed), None)
            if twin is not None:
                raise ValueError(f"{task}: {m.get('checkpoint')} and {twin.checkpoint} are one recipe with the same "
                                 f"seed {seed}; leave one out")
            group.runs.append(SeedRun(seed, m.get("checkpoint", ""), m["metrics"]))
        for g in groups:
            g.runs.sort(key=lambda r: r.seed)
        groups.sort(key=lambda g: KIND_ORDER.index(g.kind) if g.kind in KIND_ORDER else len(KIND_ORDER))
        _label(groups)
        out[task] = groups
    return out


def compare(a: SeedGroup, b: SeedGroup, summary: str = HEADLINE[0], metric: str = HEADLINE[1]) -> dict:
    """b against a: ``diff`` = mean_b - mean_a, ``se`` its standard error (None unless both have two
    or more seeds), ``z`` = diff / se, ``ratio`` = mean_b / mean_a."""
    sa, sb = a.stats(summary, metric), b.stats(summary, metric)
    if sa["mean"] is None or sb["mean"] is None:
        return {"a": a.label, "b": b.label, "diff": None, "se": None, "z": None, "ratio": None}
    diff = sb["mean"] - sa["mean"]
    se = math.sqrt(sa["sd"] ** 2 / sa["n"] + sb["sd"] ** 2 / sb["n"]) if sa["sd"] is not None and sb["sd"] is not None \
        else None
    return {"a": a.label, "b": b.label, "diff": diff, "se": se, "z": diff / se if se else None,
            "ratio": sb["mean"] / sa["mean"] if sa["mean"] else None}


def _num(v: float | None, digits: int) -> str:
    return "–" if v is None else f"{v:.{digits}g}"


def _mean_sd(s: dict) -> str:
    if s["mean"] is None:
        return "–"
    return fmt(s["mean"]) if s["sd"] is None else f"{fmt(s['mean'])} ± {_num(s['sd'], 2)}"


def seeds_markdown(groups: dict[str, list[SeedGroup]], references: dict[str, dict]) -> str:
    """Per task: every run, each recipe's mean ± sd, "nothing moves", and the recipes compared."""
    lines = []
    for task in task_order(groups):
        gs = groups[task]
        lines += [f"## {task}", "", "| model | seed | " + " | ".join(c[2] for c in COLUMNS) + " |",
                  "|---|---|" + "---|" * len(COLUMNS)]
        for g in gs:
            for r in g.runs:
                cells = [fmt(r.metrics.get(s, {}).get(m)) for s, m, _ in COLUMNS]
                lines.append(f"| {g.label} | {r.seed} | " + " | ".join(cells) + " |")
            if len(g.runs) > 1:
                cells = [_mean_sd(g.stats(s, m)) for s, m, _ in COLUMNS]
                lines.append(f"| {g.label} | **mean ± sd (n={len(g.runs)})** | " + " | ".join(cells) + " |")
        ref = references.get(task)
        if ref:
            cells = [fmt(ref.get(s, {}).get(m)) for s, m, _ in COLUMNS]
            lines.append("| _nothing moves_ |  | " + " | ".join(cells) + " |")
        lines.append("")
        if ref:
            base = ref[HEADLINE[0]][HEADLINE[1]]
            for g in gs:
                s = g.stats(*HEADLINE)
                if s["mean"] is not None:
                    low, high = 100 * (1 - s["max"] / base), 100 * (1 - s["min"] / base)
                    spread = "" if s["n"] < 2 else f" (seeds {low:.0f}-{high:.0f} %)"
                    lines.append(f"- {g.label}: {100 * (1 - s['mean'] / base):.0f} % below \"nothing moves\" in "
                                 f"5-step CD+HD{spread}, {s['n']} seed{'s' if s['n'] > 1 else ''}.")
            lines.append("")
        pairs = [(a, b) for i, a in enumerate(gs) for b in gs[i + 1:]]
        if pairs:
            lines += ["| 5-step CD+HD: B against A | B − A (m) | standard error (m) | (B − A) / se | B / A |",
                      "|---|---|---|---|---|"]
            for a, b in pairs:
                c = compare(a, b)
                z = "–" if c["z"] is None else f"{c['z']:+.1f}"
                ratio = "–" if c["ratio"] is None else f"{c['ratio']:.3f}"
                lines.append(f"| {b.label} vs {a.label} | {_num(c['diff'], 3)} | {_num(c['se'], 2)} | {z} | {ratio} |")
            lines.append("")
    lines.append("sd: sample standard deviation over seeds; standard error of a difference of means: "
                 "sqrt(sd_a²/n_a + sd_b²/n_b), only where both have two or more seeds; test split; every "
                 "model of a task on the same windows.")
    return "\n".join(lines) + "\n"


def seeds_plot(path: str | Path, groups: dict[str, list[SeedGroup]], references: dict[str, dict]) -> Path:
    """One panel per task: each run's 5-step CD+HD as a dot, each recipe's mean ± sd as a bar."""
    from services.worldmodel.evaluation.plots import _plt, save_figure

    plt = _plt()
    tasks = task_order(groups)
    width = max(4.2, 1.7 * max(len(groups[t]) for t in tasks) + 1.2)  # inches per panel
    fig, axes = plt.subplots(1, len(tasks), figsize=(width * len(tasks), 3.8), dpi=100, squeeze=False)
    for ax, task in zip(axes[0], tasks):
        gs = groups[task]
        for x, g in enumerate(gs):
            v = g.values(*HEADLINE)
            if not len(v):
                continue
            xs = np.full(len(v), x) + np.linspace(-0.15, 0.15, len(v))
            ax.scatter(xs, v, s=22, zorder=3)
            seeds = [r.seed for r in g.runs if HEADLINE[1] in r.metrics.get(HEADLINE[0], {})]
            for xi, val, seed in zip(xs, v, seeds):
                ax.annotate(str(seed), (xi, val), xytext=(4, 0), textcoords="offset points", fontsize=7, va="center")
            s = g.stats(*HEADLINE)
            ax.errorbar([x], [s["mean"]], yerr=[s["sd"] or 0.0], fmt="_", markersize=22, capsize=6, color="k",
                        zorder=2)
        ax.set_xticks(range(len(gs)), [textwrap.fill(g.label, 18) for g in gs], fontsize=7)
        ax.set_xlim(-0.6, len(gs) - 0.4)
        ref = references.get(task, {}).get(HEADLINE[0], {}).get(HEADLINE[1])
        ax.set_title(f"{task}" + (f" (nothing moves {ref:.4g} m)" if ref is not None else ""), fontsize=9)
        ax.set_ylabel("5-step CD+HD (m), test")
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("seeds: each run (dot, seed beside it), mean ± sd (bar)")
    return save_figure(fig, path)


def run_seeds(folders: list[str | Path], out: str | Path, figures: bool = True) -> dict:
    """Read the ``results.json`` of ``folders`` and write ``seeds.md``, ``seeds.json`` (and ``seeds.png``) to ``out``.

    Returns:
        The dict written to ``seeds.json``: per task, each recipe's label, recipe, runs and stats of
        every column, and the pairwise comparisons of the headline figure.
    """
    by_task = combine_by_task(load_results(folders))
    groups = group_runs(by_task)
    references = {t: r["reference"]["metrics"] for t, r in by_task.items() if "reference" in r}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"sources": [str(Path(f)) for f in folders], "tasks": {}}
    for task in task_order(groups):
        gs = groups[task]
        report["tasks"][task] = {
            "groups": [{"label": g.label, "kind": g.kind, "recipe": g.recipe,
                        "runs": [{"seed": r.seed, "checkpoint": r.checkpoint} for r in g.runs],
                        "stats": {f"{s}.{m}": g.stats(s, m) for s, m, _ in COLUMNS}} for g in gs],
            "reference": references.get(task),
            "comparisons": [compare(a, b) for i, a in enumerate(gs) for b in gs[i + 1:]],
        }
        log.info("%s: %s", task, "; ".join(f"{g.label} n={len(g.runs)}" for g in gs))
    (out / "seeds.md").write_text(seeds_markdown(groups, references))
    (out / "seeds.json").write_text(json.dumps(report, indent=1) + "\n")
    if figures:
        seeds_plot(out / "seeds.png", groups, references)
    return report
