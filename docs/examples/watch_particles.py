"""Watch the particles of a running `pf up` as the read-only ``viewer``: print N snapshots, then exit.

In one terminal start the system, in another (from the repository root, in its environment) watch:

    pf up --task box_pushing
    python docs/examples/watch_particles.py --count 5

Where the bus is comes from the file that `pf up` keeps beside its credentials folder while it is up
(``.pf/endpoint``, what `pf bus endpoint` prints) unless ``--connect`` names the endpoint. The login
is the ``viewer`` identity of that folder: it may receive particles, camera frames, robot states,
plans and goals, and send nothing that moves anything.

Exit status: 0 after N snapshots; 1 when no `pf up` runs or no snapshot came within ``--timeout``.
"""

from __future__ import annotations

import argparse
import queue
import sys

import numpy as np

from services.common import keys
from services.common.bus import Bus
from services.common.messages import MATERIALS, ParticleSnapshot
from services.common.settings import ServiceSettings
from services.common.endpoint import credentials_path, running_endpoint


def describe(snap: ParticleSnapshot) -> str:
    """One line per snapshot: its sequence number and source, the points per object, the tool's."""
    ids, n = np.unique(np.asarray(snap.object_id), return_counts=True)
    counts = dict(zip(ids.tolist(), n.tolist()))
    objects = ", ".join(f"{o.name} ({MATERIALS.get(o.material, o.material)}) {counts.get(o.id, 0)}"
                        for o in snap.objects)
    return (f"seq {snap.seq:6d}  {snap.source:<10}  {len(snap.points):5d} points: {objects}; "
            f"tool {len(snap.ee_points)} points")


def watch(settings: ServiceSettings, scene: str, count: int, timeout: float) -> int:
    """Print ``count`` snapshots of ``pf/particles/<scene>``; 1 if one does not come in ``timeout`` s."""
    snapshots: queue.Queue[ParticleSnapshot] = queue.Queue()
    with Bus.open(settings, "watch_particles") as bus:
        bus.subscribe(keys.particles(scene), ParticleSnapshot, lambda snap, key: snapshots.put(snap))
        for _ in range(count):
            try:
                snap = snapshots.get(timeout=timeout)
            except queue.Empty:
                print(f"no particle snapshot on {keys.particles(scene)} for {timeout:.0f} s", file=sys.stderr)
                return 1
            print(describe(snap), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", "-n", type=int, default=5, help="snapshots to print (default 5)")
    parser.add_argument("--scene", default="demo", help="scene of `pf up` (default demo)")
    parser.add_argument("--credentials", default=".pf/credentials",
                        help="the credentials folder of that `pf up` (default .pf/credentials)")
    parser.add_argument("--connect", default=None, metavar="ENDPOINT",
                        help="the bus endpoint (default: the one `pf bus endpoint` prints)")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for each snapshot")
    args = parser.parse_args(argv)
    try:
        endpoint = args.connect or running_endpoint(args.credentials)
    except LookupError as exc:
        print(exc, file=sys.stderr)
        return 1
    settings = ServiceSettings(mode="client", connect=[endpoint], router_timeout=5.0,
                               credentials=str(credentials_path(args.credentials)), identity="viewer")
    return watch(settings, args.scene, args.count, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
