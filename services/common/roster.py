"""The services of the system, one row each: the name in their keys (``pf/alive/<service>/...``,
``pf/stats/<service>/...``), their `pf` subcommand, and the identity they log in to the bus as.

The launcher (which process declares which liveliness token), the access control (who may publish
which stats) and the services themselves read this table; no service name is spelled elsewhere.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ServiceRow:
    """One service.

    Attributes:
        name: the ``<service>`` chunk of its liveliness and stats keys.
        command: its `pf` subcommand.
        identity: the bus identity it logs in as (``{arm}``: one per arm, ``bridge-left``).
    """

    name: str
    command: str
    identity: str

    def identity_for(self, arm: str | None = None) -> str:
        return self.identity.format(arm=arm) if "{arm}" in self.identity else self.identity


SERVICES: dict[str, ServiceRow] = {s.name: s for s in (
    ServiceRow("sim", "sim", "sim"),
    ServiceRow("perception", "perception", "perception"),
    ServiceRow("worldmodel", "worldmodel", "worldmodel"),
    ServiceRow("planner", "planner", "planner"),
    ServiceRow("robot_bridge", "robot-bridge", "bridge-{arm}"),
)}

#: the service each `pf` subcommand runs
SERVICE_OF_COMMAND = {s.command: s.name for s in SERVICES.values()}
