"""A recorded closed loop replayed into a fresh perception: does it see what the live one saw?

Reads a `pf record` MCAP file that holds the camera frames (`pf/camera/<cam>/stereo`) and the live
perception's snapshots (`pf/particles/<scene>`). It starts a router and a fresh `pf perception` on a
bus of their own, replays the frames with `pf replay`, and matches the snapshots the fresh perception
publishes with the recorded ones by `seq`. It prints how many frames were matched and the Chamfer
distance between the two clouds of each frame (median, max). Perception is deterministic for a given
frame, so the distance should be 0 where both saw the same frame.

    python bench/replay_perception.py runs/rehearsal/loop.mcap [--scene demo] [--cam zed] [--task box_pushing]
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.common import keys  # noqa: E402
from services.common.bus import Bus  # noqa: E402
from services.common.geometry import chamfer_hausdorff  # noqa: E402
from services.common.messages import ParticleSnapshot  # noqa: E402
from services.common.recording import read_messages  # noqa: E402
from services.common.settings import ServiceSettings  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pf(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="a pf record MCAP file with camera frames and particle snapshots")
    p.add_argument("--scene", default="demo")
    p.add_argument("--cam", default="zed")
    p.add_argument("--task", default="box_pushing", help="the perception config of this task")
    args = p.parse_args(argv)
    recorded = {}
    frames = 0
    for m in read_messages(args.file):
        if m.key == keys.particles(args.scene):
            snap = ParticleSnapshot.decode(m.payload)
            recorded[int(snap.seq)] = snap
        elif m.key == keys.camera_stereo(args.cam):
            frames += 1
    print(f"{args.file}: {frames} camera frames, {len(recorded)} particle snapshots of the live perception")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    transport = ["--mode", "client", "--connect", endpoint]
    router = subprocess.Popen(pf("bus", "router", "--listen", endpoint), cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.STDOUT)
    perception = subprocess.Popen(pf("perception", "--scene", args.scene, "--source", "sim", "--cam", args.cam,
                                     "--objects", f"services/perception/configs/{args.task}.yaml", *transport),
                                  cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    fresh: dict[int, ParticleSnapshot] = {}
    lock = threading.Lock()

    def on_snapshot(snap: ParticleSnapshot, _key: str) -> None:
        with lock:
            fresh[int(snap.seq)] = snap

    try:
        with Bus.open(ServiceSettings(mode="client", connect=[endpoint]), "bench") as bus:
            bus.subscribe(keys.particles(args.scene), ParticleSnapshot, on_snapshot)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not any("perception" in k for k in bus.alive()):
                time.sleep(0.5)
            replay = subprocess.run(pf("replay", args.file, "--keys", keys.camera_stereo(args.cam), "--rate", "0.5",
                                       "--wait", "10", *transport), cwd=REPO, capture_output=True, text=True)
            if replay.returncode != 0:
                print(replay.stdout[-2000:], replay.stderr[-2000:])
                return 1
            time.sleep(3.0)  # the last frames' perception
    finally:
        for proc in (perception, router):
            proc.terminate()
            proc.wait(10)
    both = sorted(set(recorded) & set(fresh))
    distances = []
    for seq in both:
        a = torch.as_tensor(np.array(recorded[seq].points), dtype=torch.float32)[None]
        b = torch.as_tensor(np.array(fresh[seq].points), dtype=torch.float32)[None]
        distances.append(float(chamfer_hausdorff(a, b)[0][0]) if a.shape[1] and b.shape[1] else float("nan"))
    print(f"fresh perception: {len(fresh)} snapshots; {len(both)} frames matched by seq")
    if distances:
        d = np.array(distances) * 1000
        print(f"replay: Chamfer between the live and the fresh perception's clouds: median {np.nanmedian(d):.3f} mm, "
              f"max {np.nanmax(d):.3f} mm over {len(both)} frames")
    return 0 if both else 1


if __name__ == "__main__":
    raise SystemExit(main())
