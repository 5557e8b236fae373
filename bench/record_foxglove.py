"""What the Foxglove channels cost `pf record` on a running system: MB/s written and CPU share, beside the
raw msgpack channels alone.

    pf up --task box_pushing --truth-particles --no-planner &     # or any running pf up
    python bench/record_foxglove.py [--seconds 20] [--rounds 2] [--credentials .pf/credentials]

Alternates `pf record --no-foxglove` and `pf record` (each finds the running `pf up` by itself and logs in
as viewer) for --seconds each, --rounds times; per run: the CPU seconds of the recorder process (user +
system, from wait4), the bytes of its raw and Foxglove channels and the messages per second. Then,
offline, the converter alone on the recorded snapshots (ms per message). Prints one table of medians.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.common.recording import message_type, read_messages  # noqa: E402


def record(out: Path, seconds: float, foxglove: bool, credentials: str) -> dict:
    """One `pf record` run: its CPU seconds, wall seconds and the bytes per channel kind in its file."""
    cmd = [sys.executable, "-m", "services.cli", "record", "--out", str(out), "--duration", str(seconds),
           "--credentials", credentials, *([] if foxglove else ["--no-foxglove"])]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.monotonic() - t0
    text = proc.stdout.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"pf record failed:\n{text}")
    raw = fox = n_raw = n_fox = 0
    for m in read_messages(out, foxglove=True):
        if m.key.startswith("/"):
            fox += len(m.payload)
            n_fox += 1
        else:
            raw += len(m.payload)
            n_raw += 1
    return {"cpu_s": usage.ru_utime + usage.ru_stime, "wall_s": wall, "raw_B": raw, "fox_B": fox,
            "n_raw": n_raw, "n_fox": n_fox, "file_B": out.stat().st_size, "seconds": seconds}


def convert_ms(path: Path) -> float:
    """Median ms to convert one recorded raw message into its Foxglove messages."""
    from services.common.foxglove_channels import FoxgloveConverter

    conv = FoxgloveConverter()
    times = []
    for m in read_messages(path):
        kind = message_type(m.key, m.zenoh_encoding)
        t0 = time.perf_counter()
        out = conv.convert(m.key, m.payload, kind)
        if out:
            times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3 if times else float("nan")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--credentials", default=".pf/credentials")
    args = p.parse_args()
    runs: dict[bool, list[dict]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for fox in (False, True):
                out = Path(tmp) / f"r{r}-{int(fox)}.mcap"
                runs[fox].append(record(out, args.seconds, fox, args.credentials))
                print(f"round {r + 1} {'with' if fox else 'without'} Foxglove: {runs[fox][-1]}", flush=True)
        conv = convert_ms(Path(tmp) / f"r{args.rounds - 1}-1.mcap")

    def med(fox: bool, key: str) -> float:
        return statistics.median(run[key] for run in runs[fox])

    secs = args.seconds
    rows = [
        ("raw channels, MB/s", med(False, "raw_B") / secs / 1e6, med(True, "raw_B") / secs / 1e6),
        ("Foxglove channels, MB/s", 0.0, med(True, "fox_B") / secs / 1e6),
        ("file, MB/s", med(False, "file_B") / secs / 1e6, med(True, "file_B") / secs / 1e6),
        ("raw messages/s", med(False, "n_raw") / secs, med(True, "n_raw") / secs),
        ("Foxglove messages/s", 0.0, med(True, "n_fox") / secs),
        ("recorder CPU s (whole run, incl. start)", med(False, "cpu_s"), med(True, "cpu_s")),
        ("recorder CPU, % of a core (incl. start)", 100 * med(False, "cpu_s") / med(False, "wall_s"),
         100 * med(True, "cpu_s") / med(True, "wall_s")),
    ]
    print(f"\n`pf record` for {secs:g} s on the running system, median of {args.rounds} runs each "
          f"(os.cpu_count()={os.cpu_count()}, load average {os.getloadavg()[0]:.1f})")
    print(f"| {'':<42} | {'--no-foxglove':>14} | {'with Foxglove':>14} |")
    print(f"|{'-' * 44}|{'-' * 16}|{'-' * 16}|")
    for name, a, b in rows:
        print(f"| {name:<42} | {a:>14.3f} | {b:>14.3f} |")
    extra = med(True, "cpu_s") - med(False, "cpu_s")
    print(f"\nFoxglove channels: +{extra:.2f} CPU s over {secs:g} s ({100 * extra / secs:.1f}% of one core); "
          f"the converter alone: {conv:.3f} ms per converted message (median, offline)")


if __name__ == "__main__":
    main()
