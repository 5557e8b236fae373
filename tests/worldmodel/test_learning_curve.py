"""bench/learning_curve.py on the logs of shipped runs: windows seen, the table and one panel per task."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
SPEC = importlib.util.spec_from_file_location("learning_curve", ROOT / "bench" / "learning_curve.py")
learning_curve = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(learning_curve)

RUNS = {"box_pushing GBND cpu": ROOT / "models" / "box_pushing" / "gbnd-cpu",
        "rope_sweeping GBND cpu": ROOT / "models" / "rope_sweeping" / "gbnd-cpu",
        "rope_sweeping GBND cpu-small": ROOT / "models" / "rope_sweeping" / "gbnd"}


def test_windows_seen_are_steps_times_batch_and_each_task_gets_its_panel(tmp_path, capsys):
    import matplotlib.pyplot as plt

    folder = RUNS["rope_sweeping GBND cpu"]
    points, batch, _ = learning_curve.read_run(folder)
    log = [json.loads(line) for line in (folder / "log.jsonl").read_text().splitlines() if line.strip()]
    last = [row for row in log if "val_cd" in row][-1]
    assert batch == 32
    assert points[-1] == (last["step"] * 32, pytest.approx(last["val_cd"] + last["val_hd"]))

    out = tmp_path / "curve.png"
    plt.close("all")
    assert learning_curve.main([f"--run={label}={d}" for label, d in RUNS.items()] + ["--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.stat().st_size > 10_000
    assert f"| rope_sweeping GBND cpu | 32 | {len(points)} | {points[-1][0]:,} |" in text
    (fig,) = [plt.figure(n) for n in plt.get_fignums()]
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == ["box_pushing", "rope_sweeping"]
    assert [len(ax.get_lines()) for ax in fig.axes] == [1, 2]
    plt.close("all")


def test_a_run_spec_without_a_folder_is_refused():
    with pytest.raises(SystemExit, match="LABEL=DIR"):
        learning_curve.main(["--run", "no folder here"])


def test_more_than_four_tasks_wrap_onto_rows_of_four(tmp_path, capsys):
    import matplotlib.pyplot as plt

    folder = RUNS["rope_sweeping GBND cpu"]
    tasks = ["t1", "t2", "t3", "t4", "t5"]
    plt.close("all")
    assert learning_curve.main([f"--run={t} GBND={folder}" for t in tasks] + ["--out", str(tmp_path / "c.png")]) == 0
    capsys.readouterr()
    (fig,) = [plt.figure(n) for n in plt.get_fignums()]
    shown = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in shown] == tasks
    assert len(fig.axes) == 8 and fig.get_size_inches()[1] > 2 * 4.5  # two rows of four, three left empty
    assert shown[4].get_position().y1 < shown[0].get_position().y0  # the fifth panel is on the second row
    plt.close("all")
