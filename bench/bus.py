"""Bus benchmark: latency and throughput over real Zenoh sessions in two processes on loopback,
and the codec's cost against raw `tobytes` / `frombuffer`.

    python bench/bus.py [--rounds 200]

A `pf bus echo` subprocess echoes every message; this process measures round trips (there and
back) by query and by pub/sub, and streams for throughput. Prints one table; medians and p90.
"""

from __future__ import annotations

import argparse
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import messages as m  # noqa: E402
from services.common import samples  # noqa: E402
from services.common.bus import Bus  # noqa: E402
from services.common.buscheck import CHECK_ROOT, free_port, wait_for_echo  # noqa: E402
from services.common.settings import ServiceSettings  # noqa: E402


def pct(values, q):
    return float(np.percentile(values, q)) * 1e3


def timed(fn, rounds):
    out = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def codec_rows(big: np.ndarray, rounds: int):
    reply = m.RolloutReply(model="pf", states=big, compute_s=0.0)
    payload = reply.encode()
    raw = big.tobytes()
    enc = timed(reply.encode, rounds)
    dec = timed(lambda: m.RolloutReply.decode(payload), rounds)
    tob = timed(big.tobytes, rounds)
    frb = timed(lambda: np.frombuffer(raw, np.float32).reshape(big.shape).copy(), rounds)
    return [
        ("encode RolloutReply 9.2 MB", np.median(enc) * 1e3, np.median(enc) / np.median(tob), "x tobytes"),
        ("raw tobytes", np.median(tob) * 1e3, 1.0, ""),
        ("decode RolloutReply (validated)", np.median(dec) * 1e3, np.median(dec) / np.median(frb), "x frombuffer+copy"),
        ("raw frombuffer + copy", np.median(frb) * 1e3, 1.0, ""),
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=200, help="round trips per small-message figure")
    parser.add_argument("--big-rounds", type=int, default=30, help="round trips for the 9 MB array")
    args = parser.parse_args()

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    repo = Path(__file__).resolve().parents[1]
    echo = subprocess.Popen([sys.executable, "-m", "services.cli", "bus", "echo", "--listen", endpoint,
                             "--log-level", "WARNING"], cwd=repo, env=os.environ.copy())
    snap = samples.snapshot(n=300, m_ee=20)
    big = np.random.default_rng(0).normal(size=(256, 10, 300, 3)).astype(np.float32)
    big_msg = m.RolloutReply(model="pf", states=big, compute_s=0.0)
    rows = []
    try:
        with Bus.open(ServiceSettings(connect=[endpoint]), "bench") as client:
            if not wait_for_echo(client, 10.0):
                print("echo service did not come up", file=sys.stderr)
                return 1
            for label, msg, rounds in (("ParticleSnapshot 300x3", snap, args.rounds),
                                       ("RolloutReply 256x10x300x3 f4", big_msg, args.big_rounds)):
                cls = type(msg)
                key = f"{CHECK_ROOT}/{cls.NAME}"
                nbytes = len(msg.encode())
                # query round trip
                for _ in range(3):
                    client.query(f"{key}/echo", msg, cls, timeout=10)
                q = timed(lambda: client.query(f"{key}/echo", msg, cls, timeout=10), rounds)
                # pub/sub round trip
                back: queue.Queue = queue.Queue()
                client.subscribe(f"{key}/back", cls, lambda x, k: back.put(time.perf_counter()))
                pub = client.publisher(key, cls)
                time.sleep(0.2)
                ps = []
                for _ in range(rounds):
                    t0 = time.perf_counter()
                    pub.put(msg)
                    ps.append(back.get(timeout=10) - t0)
                # throughput: a stream of puts, counted as they come back
                n_stream = rounds
                t0 = time.perf_counter()
                for _ in range(n_stream):
                    pub.put(msg)
                for _ in range(n_stream):
                    back.get(timeout=30)
                dt = time.perf_counter() - t0
                rows.append((label, nbytes, pct(q, 50), pct(q, 90), pct(ps, 50), pct(ps, 90),
                             n_stream / dt, n_stream * nbytes / dt / 1e6))
    finally:
        echo.terminate()
        echo.wait(5)

    print(f"\nZenoh loopback, two processes (round trip = there and back), {os.cpu_count()} cores")
    print(f"{'message':<30} {'bytes':>9} {'query p50':>10} {'p90':>8} {'pubsub p50':>11} {'p90':>8} "
          f"{'msg/s':>8} {'MB/s':>8}")
    for label, nbytes, q50, q90, p50, p90, rate, mbs in rows:
        print(f"{label:<30} {nbytes:>9} {q50:>8.2f}ms {q90:>6.2f}ms {p50:>9.2f}ms {p90:>6.2f}ms "
              f"{rate:>8.1f} {mbs:>8.1f}")
    print("\ncodec (median of runs)")
    print(f"{'operation':<34} {'ms':>8} {'ratio':>8}")
    for name, ms, ratio, unit in codec_rows(big, args.big_rounds):
        print(f"{name:<34} {ms:>8.2f} {ratio:>7.2f}{'' if not unit else ' ' + unit}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
