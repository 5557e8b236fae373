"""The whole system's footprint: how long `pf up` takes to "system up" and the resident memory of
each of its processes, this tree against an earlier revision in the same run.

    python bench/system.py [--task box_pushing] [--before REV] [--runs 1] [--ready-timeout 600] [--settle 5]

Each run starts `pf up --task TASK` (its own credentials folder and a free planner port, so it does
not meet a system someone else runs), times it from the start of the process to its "system up"
line, waits ``--settle`` seconds (the services' first frames, snapshots and plans), then reads the
resident set (VmRSS) of every process under it from /proc, named by its `pf` command, and stops it
with SIGINT as Ctrl-C would. With ``--before REV`` (default ``HEAD~1``; ``none`` to skip) the same
is measured on REV, exported with `git archive` into a temporary folder (its ``models`` a link to
this tree's), the two alternated run by run, so that machine load hits both alike. Medians over
``--runs``.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children(pid: int) -> list[int]:
    """Every process below ``pid`` (its children, theirs, ...)."""
    parent: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue  # gone meanwhile
            parent.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in parent.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` (MB), 0 when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def process_name(pid: int) -> str:
    """The `pf` command a process runs (``sim``, ``planner``, ``bus router`` ...), or its argv[0]."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    args = [a.decode(errors="replace") for a in argv if a]
    if "services.cli" in args:
        rest = args[args.index("services.cli") + 1:]
        return " ".join(rest[:2]) if rest[:1] == ["bus"] else (rest[0] if rest else "pf")
    return Path(args[0]).name if args else "?"


def measure(tree: Path, task: str, ready_timeout: float, settle: float) -> dict:
    """One `pf up` of ``tree``: seconds to "system up" and RSS (MB) per process (the launcher too)."""
    with tempfile.TemporaryDirectory(prefix="pf-system-") as creds:
        env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONUNBUFFERED": "1"}
        cmd = [sys.executable, "-m", "services.cli", "up", "--task", task, "--api-port", str(free_port()),
               "--credentials", str(Path(creds) / "credentials"), "--ready-timeout", str(ready_timeout),
               "--log-level", "WARNING"]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        up_s, tail = None, []
        try:
            for line in proc.stdout:
                tail = (tail + [line.rstrip()])[-20:]
                if line.startswith("system up"):
                    up_s = time.monotonic() - t0
                    break
            if up_s is None:
                raise RuntimeError(f"pf up of {tree} did not come up (exit {proc.poll()}):\n" + "\n".join(tail))
            time.sleep(settle)
            rss = {"launcher": rss_mb(proc.pid)}
            for pid in children(proc.pid):
                name = process_name(pid)
                while name in rss:
                    name += "'"
                rss[name] = rss_mb(pid)
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
    return {"up_s": up_s, "rss": rss}


def export(rev: str, into: Path) -> Path:
    """``rev``'s services and bench in ``into`` (``models`` linked to this tree's)."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "services", "bench", "pyproject.toml"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    (into / "models").symlink_to(REPO / "models")
    return into


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="box_pushing")
    parser.add_argument("--before", default="HEAD~1", help="the revision to compare with (none: only this tree)")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--ready-timeout", type=float, default=600.0)
    parser.add_argument("--settle", type=float, default=5.0, help="seconds up before the memory is read")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="pf-before-") as tmp:
        trees = {"this tree": REPO}
        if args.before != "none":
            trees = {f"before ({args.before})": export(args.before, Path(tmp)), **trees}
        runs: dict[str, list[dict]] = {k: [] for k in trees}
        for _ in range(args.runs):
            for name, tree in trees.items():
                runs[name].append(measure(tree, args.task, args.ready_timeout, args.settle))
    load = os.getloadavg()[0]
    print(f"`pf up --task {args.task}`: time to \"system up\" and resident memory per process after "
          f"{args.settle:g} s up, median of {args.runs} run(s); load average {load:.1f} at the end "
          f"({os.cpu_count()} CPUs)")
    names = sorted({p for rs in runs.values() for r in rs for p in r["rss"]})
    print(f"{'':<22}{'up s':>7}{'total MB':>10}" + "".join(f"{n[:12]:>13}" for n in names))
    summary = {}
    for name, rs in runs.items():
        up = statistics.median(r["up_s"] for r in rs)
        per = {n: statistics.median(r["rss"].get(n, 0.0) for r in rs) for n in names}
        total = statistics.median(sum(r["rss"].values()) for r in rs)
        summary[name] = (up, total)
        print(f"{name:<22}{up:>7.1f}{total:>10.0f}" + "".join(f"{per[n]:>13.0f}" for n in names))
    up, total = summary["this tree"]
    line = f"system: up in {up:.1f} s, {total:.0f} MB resident in all"
    if len(summary) > 1:
        before_up, before_total = next(v for k, v in summary.items() if k != "this tree")
        line += f" (before: {before_up:.1f} s, {before_total:.0f} MB)"
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
